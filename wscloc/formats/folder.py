"""A plain folder of images (e.g. frames from a video): reader.

Images (.png, .jpg, .jpeg) anywhere under the folder (hidden folders skipped).  The images of
one folder form a sequence, in name order; a frame's name is its path relative to the folder.
Every frame is training data and none has a pose.

Intrinsics: ``intrinsics=`` (scaled to each image's size) if given, else a pinhole guess with
a horizontal field of view of ``fov_deg`` (default DEFAULT_FOV_DEG = 60 degrees, about a
phone's main camera): fx = fy = (w / 2) / tan(fov / 2), principal point at the image centre.
"""

from __future__ import annotations

import math
from pathlib import Path

from ..errors import WsclocError
from ..geometry.camera import Intrinsics
from ..io import image_size
from ..scene import Frame, Scene, assign_time_indices, natural_key
from . import common

DEFAULT_FOV_DEG = 60.0


def _iter_images(root: Path):
    for p in root.rglob("*"):
        if any(part.startswith(".") for part in p.relative_to(root).parts):
            continue
        if common.is_image(p) and p.is_file():
            yield p


def _images(root: Path) -> list[Path]:
    return sorted(_iter_images(root), key=lambda p: natural_key(p.relative_to(root).as_posix()))


def looks_like(path: Path) -> bool:
    return path.is_dir() and next(_iter_images(path), None) is not None


def guess_intrinsics(width: int, height: int, fov_deg: float = DEFAULT_FOV_DEG) -> Intrinsics:
    """Pinhole intrinsics for a horizontal field of view of ``fov_deg`` degrees."""
    if not 0 < fov_deg < 180:
        raise WsclocError(f"field of view must be between 0 and 180 degrees, got {fov_deg}")
    f = 0.5 * width / math.tan(math.radians(fov_deg) / 2)
    return Intrinsics(width, height, f, f, (width - 1) / 2, (height - 1) / 2)


def read(path: str | Path, poses_as: str | None = None, intrinsics: Intrinsics | None = None, fov_deg: float | None = None) -> Scene:
    root = Path(path)
    images = _images(root)
    if not images:
        raise WsclocError(f"{root}: no images (looked for {', '.join(common.IMAGE_SUFFIXES)} files under it)")
    frames = []
    for p in images:
        name = p.relative_to(root).as_posix()
        w, h = image_size(p)
        if intrinsics is not None:
            intr = intrinsics if (intrinsics.width, intrinsics.height) == (w, h) else intrinsics.scaled(w, h)
        else:
            intr = guess_intrinsics(w, h, DEFAULT_FOV_DEG if fov_deg is None else fov_deg)
        frames.append(Frame(name=name, image_path=p, sequence=common.sequence_of(name, root.name), time_index=0, intrinsics=intr))
    assign_time_indices(frames)
    extra = {"intrinsics": "given" if intrinsics is not None else f"guessed from a {fov_deg or DEFAULT_FOV_DEG:g} degree field of view"}
    return Scene(frames=frames, root=root, source_format="folder", extra=extra)
