"""File I/O shared by every stage: atomic writes and image reading with clear errors.

Every output is written to a temporary name beside its destination and renamed into place,
so an interrupted command never leaves a half-written file (or directory) in its place; the
temporary names carry the writer's pid, so the next writer of the run removes what a killed
one left (`wscloc.lock.remove_leftovers`).
"""

from __future__ import annotations

import contextlib
import io as _io
import json
import os
import posixpath
import shutil
import tempfile
import warnings
from pathlib import Path
from typing import Any, Iterator

import numpy as np
from PIL import Image, UnidentifiedImageError

from .errors import WsclocError, os_error_text
from .lock import old_name, temporary_prefix


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


# mkstemp / mkdtemp create owner-only files; outputs get the permissions a plain open() would.
_FILE_MODE = 0o666 & ~_umask()
_DIR_MODE = 0o777 & ~_umask()


def _writable_folder(folder: Path, target: Path) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise WsclocError(f"{target}: cannot create its folder ({os_error_text(e)})") from None


def _temporary(target: Path, make):
    """``make(prefix=, suffix=, dir=)`` (mkstemp / mkdtemp) beside ``target``; an OS error
    (a read-only or full folder) names the target, not the temporary name."""
    try:
        return make(prefix=temporary_prefix(target.name), suffix=".tmp", dir=target.parent)
    except OSError as e:
        raise WsclocError(f"{target}: cannot write in {target.parent} ({e.strerror or e})") from None


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    path = Path(path)
    _writable_folder(path.parent, path)
    fd, tmp = _temporary(path, tempfile.mkstemp)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, _FILE_MODE)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


def atomic_save_npz(path: str | os.PathLike, **arrays: np.ndarray) -> None:
    buf = _io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def cache_root() -> Path:
    """The user's wscloc cache: ``$WSCLOC_CACHE`` if set, else ``$XDG_CACHE_HOME/wscloc``
    (default ``~/.cache/wscloc``)."""
    if os.environ.get("WSCLOC_CACHE"):
        return Path(os.environ["WSCLOC_CACHE"])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "wscloc"


def read_json(path: str | os.PathLike) -> Any:
    path = Path(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise WsclocError(f"{path}: file not found") from None
    except json.JSONDecodeError as e:
        raise WsclocError(f"{path}:{e.lineno}: invalid JSON ({e.msg})") from None


@contextlib.contextmanager
def atomic_directory(path: str | os.PathLike, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary directory that replaces ``path`` only if the block succeeds.

    With ``overwrite=False`` an existing non-empty ``path`` is an error.  On failure the
    temporary directory is removed and ``path`` is left exactly as it was.
    """
    path = Path(path)
    if path.exists() and not overwrite and (not path.is_dir() or any(path.iterdir())):
        raise WsclocError(f"{path}: already exists and is not empty (choose another output or remove it)")
    _writable_folder(path.parent, path)
    tmp = Path(_temporary(path, tempfile.mkdtemp))
    os.chmod(tmp, _DIR_MODE)
    try:
        yield tmp
        if path.exists() and not overwrite and (not path.is_dir() or any(path.iterdir())):
            # another process made it meanwhile: keep theirs, do not replace it unasked
            raise WsclocError(f"{path}: was created by another process while this one was writing it; left as it is")
        if path.exists():
            old = path.with_name(old_name(path.name))
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


# Larger images are refused from their header, before any pixel is decoded: a few bytes of
# PNG can claim gigapixels.  PIL's own limit (about 89 megapixels), above the video and phone
# frames these datasets hold; larger photos are downscaled first.
MAX_IMAGE_PIXELS = int(Image.MAX_IMAGE_PIXELS or 89_478_485)


@contextlib.contextmanager
def open_image(path: str | os.PathLike, what: str = "image") -> Iterator[Image.Image]:
    """``PIL.Image.open`` with errors naming the file: missing, unreadable, or larger than
    MAX_IMAGE_PIXELS (refused from the header, before decoding)."""
    path = Path(path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            im = Image.open(path)
    except FileNotFoundError:
        raise WsclocError(f"{path}: {what} not found") from None
    except Image.DecompressionBombError:
        raise WsclocError(f"{path}: {what} header claims more than {2 * MAX_IMAGE_PIXELS} pixels; refused") from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as e:
        raise WsclocError(f"{path}: cannot read {what} ({e})") from None
    with im:
        w, h = im.size
        if w * h > MAX_IMAGE_PIXELS:
            raise WsclocError(f"{path}: {what} is {w}x{h} pixels, more than the {MAX_IMAGE_PIXELS} wscloc decodes; "
                              "downscale it first")
        try:
            yield im
        except (OSError, SyntaxError, ValueError) as e:  # truncated or corrupt pixel data
            raise WsclocError(f"{path}: cannot read {what} ({e})") from None


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Read an image as uint8 RGB, shape (H, W, 3).  Grey images are expanded to 3 channels,
    alpha is dropped.  A missing, unreadable or oversized file is a WsclocError naming it."""
    with open_image(path) as im:
        return np.asarray(im.convert("RGB"), dtype=np.uint8).copy()


def image_size(path: str | os.PathLike) -> tuple[int, int]:
    """(width, height) of an image, read from its header only."""
    with open_image(path) as im:
        return int(im.size[0]), int(im.size[1])


def write_image(path: str | os.PathLike, rgb: np.ndarray) -> None:
    """Write a uint8 (H, W, 3) or (H, W) image atomically; the format follows the suffix."""

    path = Path(path)
    arr = np.asarray(rgb)
    if arr.dtype != np.uint8 and arr.dtype != np.uint16:
        raise ValueError(f"write_image expects uint8 or uint16, got {arr.dtype}")
    buf = _io.BytesIO()
    fmt = {".png": "PNG", ".jpg": "JPEG", ".jpeg": "JPEG"}.get(path.suffix.lower())
    if fmt is None:
        raise WsclocError(f"{path}: unsupported image suffix (expected .png, .jpg or .jpeg)")
    kwargs = {"quality": 95} if fmt == "JPEG" else {}
    Image.fromarray(arr).save(buf, format=fmt, **kwargs)
    atomic_write_bytes(path, buf.getvalue())


def read_depth_png(path: str | os.PathLike, scale: float = 1000.0) -> np.ndarray:
    """Read a 16-bit depth PNG (millimetres by default) as float64 metres; 0 and 65535 are
    invalid (7-Scenes convention) and become NaN."""

    with open_image(path, "depth image") as im:
        raw = np.asarray(im).astype(np.int64)
    depth = raw.astype(np.float64) / scale
    depth[(raw == 0) | (raw == 65535)] = np.nan
    return depth


def write_depth_png(path: str | os.PathLike, depth_m: np.ndarray, scale: float = 1000.0) -> None:
    """Write metres as a 16-bit PNG in millimetres; non-finite or out-of-range depth is 0."""
    d = np.asarray(depth_m, dtype=np.float64) * scale
    valid = np.isfinite(d) & (d > 0) & (d < 65535)
    out = np.zeros(d.shape, dtype=np.uint16)
    out[valid] = np.round(d[valid]).astype(np.uint16)
    write_image(path, out)


def path_inside(root: str | os.PathLike, relative: str, where: str) -> Path:
    """``root / relative`` for a path a dataset file names; refused (naming ``where``) when it
    is absolute or climbs out of ``root`` with "..", so a dataset cannot point wscloc at files
    outside itself."""
    rel = posixpath.normpath(str(relative).replace("\\", "/"))
    if rel.startswith("/") or rel == ".." or rel.startswith("../") or (len(rel) > 1 and rel[1] == ":"):
        raise WsclocError(f"{where}: path {relative!r} leaves the dataset folder {root} "
                          "(expected a path relative to it, without '..')")
    return Path(root) / rel
