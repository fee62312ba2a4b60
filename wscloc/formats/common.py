"""Pieces every format reader and writer shares: pose checks, the wscloc sidecar file, image
names and copies, and the choice between ground-truth and input poses.

The sidecar ``wscloc.json`` is written by our COLMAP and 7-Scenes writers beside the files the
format itself defines (other tools ignore it).  Keys, all optional::

    {"poses": "gt" | "input",          # what the poses in this dataset are (see poses_as)
     "test": [NAME, ...],              # COLMAP only: frames of the test split
     "flags": {NAME: [FLAG, ...]},     # COLMAP only: per-image flags, e.g. "interpolated"
     "source_names": {NAME: NAME}}     # 7-Scenes writer: new frame name -> name in the source
"""

from __future__ import annotations

import shutil
from pathlib import Path, PurePosixPath

import numpy as np

from ..errors import WsclocError
from ..io import atomic_write_json, read_json
from ..scene import Frame, Scene
from ..geometry.rotations import check_rotation

# every image suffix a reader or `wscloc localize` takes (PIL reads them all)
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".ppm", ".pgm", ".webp")
SIDECAR = "wscloc.json"
POSE_KINDS = ("gt", "input")

# Real 7-Scenes poses are orthonormal only to ~1e-4; anything much worse is not a rotation.
ROTATION_TOLERANCE = 1e-2


def is_image(path: Path) -> bool:
    return path.suffix.lower() in IMAGE_SUFFIXES


def checked_c2w(m, where: str) -> np.ndarray:
    """Validate a camera-to-world matrix and return it with its rotation projected onto SO(3).

    m: (4, 4) or (3, 4).  Raises WsclocError naming ``where`` when a value is not finite, the
    last row is not (0, 0, 0, 1), or the rotation part is further than ROTATION_TOLERANCE from
    orthonormal (max |R^T R - I|) or has a negative determinant.
    """
    m = np.asarray(m, dtype=np.float64)
    if m.shape == (3, 4):
        m = np.vstack([m, [0.0, 0.0, 0.0, 1.0]])
    if m.shape != (4, 4):
        raise WsclocError(f"{where}: expected a 4x4 camera-to-world matrix, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise WsclocError(f"{where}: pose has non-finite values (expected a finite 4x4 matrix)")
    if np.max(np.abs(m[3] - [0.0, 0.0, 0.0, 1.0])) > 1e-6:
        raise WsclocError(f"{where}: last row of the pose is {m[3].tolist()}, expected [0, 0, 0, 1]")
    out = m.copy()
    out[:3, :3] = check_rotation(m[:3, :3], tol=ROTATION_TOLERANCE, where=where)
    out[3] = [0.0, 0.0, 0.0, 1.0]
    return out


def parse_floats(tokens: list[str], where: str) -> list[float]:
    """Floats from text tokens; a bad or non-finite token is an error naming ``where``."""
    vals = []
    for tok in tokens:
        try:
            v = float(tok)
        except ValueError:
            raise WsclocError(f"{where}: {tok!r} is not a number") from None
        if not np.isfinite(v):
            raise WsclocError(f"{where}: non-finite value {tok!r} (expected a finite number)")
        vals.append(v)
    return vals


def resolve_poses_as(poses_as: str | None, sidecar_value, default: str, where: str) -> str:
    """The pose kind to load: an explicit request, else what the dataset says, else the
    format's default."""
    for value, origin in ((poses_as, "poses_as"), (sidecar_value, where)):
        if value is not None:
            if value not in POSE_KINDS:
                raise WsclocError(f"{origin}: poses must be one of {', '.join(POSE_KINDS)}, got {value!r}")
            return value
    return default


def set_pose(frame: Frame, c2w: np.ndarray, kind: str) -> None:
    if kind == "gt":
        frame.gt_c2w = c2w
    else:
        frame.input_c2w = c2w


def read_sidecar(directory: Path) -> dict:
    path = Path(directory) / SIDECAR
    if not path.is_file():
        return {}
    data = read_json(path)
    if not isinstance(data, dict):
        raise WsclocError(f"{path}: expected a JSON object")
    return data


def write_sidecar(directory: Path, data: dict) -> None:
    atomic_write_json(Path(directory) / SIDECAR, data)


def scene_pose_kind(scene: Scene, writer: str) -> str:
    """Which poses a writer stores: ground truth when every frame has it, else the input
    poses; a writer whose format needs a pose per frame refuses a scene without them."""
    if scene.has_gt:
        return "gt"
    if scene.has_input_poses:
        return "input"
    missing = [f.name for f in scene.frames if f.gt_c2w is None and f.input_c2w is None]
    raise WsclocError(
        f"cannot write {writer}: it needs a pose for every frame, but {len(missing)} of "
        f"{len(scene.frames)} frames have none (first: {missing[0] if missing else '?'})"
    )


def frame_pose(frame: Frame, kind: str) -> np.ndarray:
    return frame.gt_c2w if kind == "gt" else frame.input_c2w


def output_relpath(frame: Frame) -> str:
    """Relative path (posix) a writer gives a frame's image.

    The frame's name when it is a relative path in a folder named like its sequence, with the
    image's own suffix (readers then recover name and sequence); otherwise
    ``SEQUENCE/NAME`` with slashes in NAME replaced, so the sequence survives as the folder.
    """
    name = PurePosixPath(frame.name)
    suffix = Path(frame.image_path).suffix
    rel = str(name) if name.suffix.lower() == suffix.lower() else f"{name}{suffix}"
    if str(name.parent) != frame.sequence or name.is_absolute() or ".." in name.parts:
        rel = f"{frame.sequence}/{rel.replace('/', '_')}"
    return rel


def sequence_of(name: str, root_name: str) -> str:
    """A frame's sequence for formats without explicit sequences: its folder, or the dataset
    folder's own name for images at the top level."""
    parent = str(PurePosixPath(name).parent)
    return root_name if parent in ("", ".") else parent


def copy_file(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        shutil.copyfile(src, dst)
    except FileNotFoundError:
        raise WsclocError(f"{src}: file not found (while copying it to {dst})") from None
