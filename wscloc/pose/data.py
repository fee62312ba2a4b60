"""Inputs of WFT-Pose: labels of the kept frames, images at the regressor's resolution.

Labels are the COLMAP text models of RUN/labels/initial (weak SfM labels) or
RUN/labels/refined (written by `wscloc nerf`), matched to the run's frames by name.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from PIL import Image

from ..errors import WsclocError
from ..formats.colmap import read_colmap_poses
from ..io import open_image
from ..run_dir import RunDir, RunFrame
from .config import LABEL_KINDS


def load_labels(run: RunDir, kind: str) -> dict[str, np.ndarray]:
    """Frame name -> camera-to-world (4, 4) float64 of the labels of ``kind``."""
    if kind not in LABEL_KINDS:
        raise WsclocError(f"--labels must be one of {', '.join(LABEL_KINDS)}, got {kind!r}")
    directory = run.labels_dir(kind)
    if not directory.is_dir() or not any(directory.iterdir()):
        hint = (
            f"run `wscloc nerf {run.path}` to refine the labels, or train on the weak labels with `--labels initial`"
            if kind == "refined" else f"run `wscloc label {run.path}` first"
        )
        raise WsclocError(f"{directory}: no {kind} labels; {hint}")

    poses = read_colmap_poses(directory)
    return {name: np.asarray(c2w, dtype=np.float64) for name, (_, c2w) in poses.items()}


def frame_label(labels: dict[str, np.ndarray], frame: RunFrame) -> np.ndarray | None:
    """The label of a run frame: label models name images by frame name (or by the working
    image's file name)."""
    for key in (frame.name, frame.image, Path(frame.image).name):
        if key in labels:
            return labels[key]
    return None


def resize_rgb(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """uint8 (H, W, 3) -> uint8 (height, width, 3), area-averaging when shrinking."""
    if image.shape[1] == width and image.shape[0] == height:
        return image

    return np.asarray(Image.fromarray(image).resize((width, height), Image.BILINEAR, reducing_gap=None))


def to_tensor(images: np.ndarray) -> torch.Tensor:
    """uint8 (N, H, W, 3) -> uint8 tensor (N, 3, H, W) (converted to float per batch)."""
    return torch.from_numpy(np.ascontiguousarray(np.asarray(images, dtype=np.uint8).transpose(0, 3, 1, 2)))


def to_float(batch: torch.Tensor, device) -> torch.Tensor:
    return batch.to(device=device, dtype=torch.float32) / 255.0


def read_query_image(path: str | Path, width: int, height: int,
                     expected_size: tuple[int, int] | None) -> tuple[np.ndarray, bool]:
    """A localization query as uint8 (height, width, 3), and whether it had another size than
    the training images (then it was resized).

    Accepted: 8-bit RGB, RGBA (alpha dropped) of the training image size or of the same aspect
    ratio (resized, with a warning).  Refused with a WsclocError naming the file: grey or other
    channel layouts (the regressor saw colour images), 16-bit images, another aspect ratio
    (the camera is not the one the regressor learned; resizing would distort it).
    ``expected_size``: (width, height) of the training images, the reference for the checks."""

    path = Path(path)
    with open_image(path) as im:
        mode, size = im.mode, im.size
        if mode not in ("RGB", "RGBA"):
            channels = len(im.getbands())
            raise WsclocError(
                f"{path}: image has mode {mode} ({channels} channel{'s' if channels != 1 else ''}); "
                f"expected an 8-bit RGB colour image like the training images"
            )
        rgb = np.asarray(im.convert("RGB"), dtype=np.uint8)
    ref_w, ref_h = expected_size if expected_size is not None else (width, height)
    if size != (ref_w, ref_h):
        if abs(size[0] * ref_h - size[1] * ref_w) > 0.01 * size[1] * ref_w:
            raise WsclocError(
                f"{path}: image is {size[0]}x{size[1]}, aspect ratio {size[0] / size[1]:.4f}; the regressor was "
                f"trained on {ref_w}x{ref_h} images (aspect {ref_w / ref_h:.4f}) and only same-aspect images can be resized"
            )
    return resize_rgb(rgb, width, height), size != (ref_w, ref_h)
