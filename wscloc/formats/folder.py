"""A plain folder of images (e.g. frames from a video): reader.

Images (.png, .jpg, .jpeg) anywhere under the folder (hidden folders skipped).  The images of
one folder form a sequence, in name order; a frame's name is its path relative to the folder.
Every frame is training data and none has a pose.

Intrinsics (`choose_intrinsics`, principal point at the image centre), the first that applies:
``intrinsics=`` (scaled to each image's size); ``focal_px`` (fx = fy, pixels at the image's
size); ``fov_deg``, a horizontal field of view: fx = fy = (w / 2) / tan(fov / 2); the photo's
EXIF focal length (`exif_focal_px`); else a guess from a DEFAULT_FOV_DEG = 60 degree field of
view (about a phone's main camera).  ``scene.extra["intrinsics"]`` says which, and
``scene.extra["intrinsics_guessed"]`` is True for the guess (the label stage then lets SfM
refine them).
"""

from __future__ import annotations

import math
from pathlib import Path

from PIL import Image, UnidentifiedImageError

from ..errors import WsclocError
from ..geometry.camera import Intrinsics
from ..io import image_size
from ..scene import Frame, Scene, assign_time_indices, natural_key
from . import common

DEFAULT_FOV_DEG = 60.0
# EXIF tags (the Exif sub-IFD): focal length in mm, its 35 mm film equivalent, the focal
# plane's resolution (pixels per unit) and that unit, the image width the camera wrote.
_EXIF_IFD = 0x8769
_FOCAL_LENGTH, _FOCAL_35MM = 0x920A, 0xA405
_FOCAL_PLANE_X_RES, _FOCAL_PLANE_UNIT, _EXIF_WIDTH = 0xA20E, 0xA210, 0xA002
_MM_PER_UNIT = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}  # EXIF FocalPlaneResolutionUnit: inch, cm, mm, um
_FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)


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


def exif_focal_px(path: Path) -> tuple[float, str] | None:
    """(fx in pixels at the image's stored size, where it came from) from a photo's EXIF, or
    None without a usable focal length.  The 35 mm equivalent is converted by the diagonal
    (f_px = f35 * image diagonal / 43.27 mm); else FocalLength (mm) times the focal plane
    resolution (pixels per mm at the width the camera wrote)."""
    try:
        with Image.open(path) as im:
            width, height = im.size
            exif = im.getexif().get_ifd(_EXIF_IFD)
    except (OSError, UnidentifiedImageError, SyntaxError):
        return None
    f35 = _positive(exif.get(_FOCAL_35MM))
    if f35:
        return f35 * math.hypot(width, height) / _FULL_FRAME_DIAGONAL_MM, f"EXIF 35 mm equivalent focal {f35:g} mm"
    f_mm, res = _positive(exif.get(_FOCAL_LENGTH)), _positive(exif.get(_FOCAL_PLANE_X_RES))
    mm_per_unit = _MM_PER_UNIT.get(int(exif.get(_FOCAL_PLANE_UNIT, 2) or 2))
    if f_mm and res and mm_per_unit:
        fx = f_mm * res / mm_per_unit
        written_width = _positive(exif.get(_EXIF_WIDTH))
        if written_width and written_width != width:  # the photo was resized after it was taken
            fx *= width / written_width
        return fx, f"EXIF focal {f_mm:g} mm and focal plane resolution"
    return None


def _positive(value) -> float | None:
    try:
        v = float(value)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return v if math.isfinite(v) and v > 0 else None


def choose_intrinsics(width: int, height: int, *, intrinsics: Intrinsics | None = None, fov_deg: float | None = None,
                      focal_px: float | None = None, photo: Path | None = None) -> tuple[Intrinsics, str]:
    """Intrinsics of a ``width`` x ``height`` image and how they were chosen (the module
    docstring gives the order)."""
    cx, cy = (width - 1) / 2, (height - 1) / 2
    if intrinsics is not None:
        same = (intrinsics.width, intrinsics.height) == (width, height)
        return (intrinsics if same else intrinsics.scaled(width, height)), "given"
    if focal_px is not None:
        if not (math.isfinite(focal_px) and focal_px > 0):
            raise WsclocError(f"--focal-px must be a positive number of pixels, got {focal_px!r}")
        return Intrinsics(width, height, focal_px, focal_px, cx, cy), f"from --focal-px {focal_px:g}"
    if fov_deg is not None:
        return guess_intrinsics(width, height, fov_deg), f"from --fov-deg {fov_deg:g}"
    exif = exif_focal_px(photo) if photo is not None else None
    if exif is not None:
        return Intrinsics(width, height, exif[0], exif[0], cx, cy), f"from the {exif[1]}"
    return guess_intrinsics(width, height), f"guessed from a {DEFAULT_FOV_DEG:g} degree field of view"


def read(path: str | Path, poses_as: str | None = None, intrinsics: Intrinsics | None = None,
         fov_deg: float | None = None, focal_px: float | None = None) -> Scene:
    root = Path(path)
    images = _images(root)
    if not images:
        raise WsclocError(f"{root}: no images (looked for {', '.join(common.IMAGE_SUFFIXES)} files under it)")
    frames, sources = [], []
    for p in images:
        name = p.relative_to(root).as_posix()
        w, h = image_size(p)
        intr, how = choose_intrinsics(w, h, intrinsics=intrinsics, fov_deg=fov_deg, focal_px=focal_px, photo=p)
        sources.append(how)
        frames.append(Frame(name=name, image_path=p, sequence=common.sequence_of(name, root.name), time_index=0, intrinsics=intr))
    assign_time_indices(frames)
    guessed = sum(s.startswith("guessed") for s in sources)
    how = max(set(sources), key=sources.count)
    if len(set(sources)) > 1:
        how = f"{how} ({sources.count(how)} of {len(sources)} images; the others otherwise)"
    extra = {"intrinsics": how, "intrinsics_guessed": guessed > 0}
    return Scene(frames=frames, root=root, source_format="folder", extra=extra)
