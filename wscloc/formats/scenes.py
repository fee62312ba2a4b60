"""Loading and writing scenes in any supported format, with format detection.

Formats (name: what it reads; details in each module and in docs/FORMATS.md):

* ``transforms``: nerfstudio / instant-ngp transforms.json (or Blender transforms_*.json)
* ``cambridge``: Cambridge Landmarks (dataset_train.txt / dataset_test.txt + reconstruction.nvm)
* ``7scenes``: Microsoft 7-Scenes (seq-XX/frame-XXXXXX.{color,depth,pose}, split files)
* ``colmap``: a COLMAP model, text or binary (DIR/images + DIR/sparse/0, or a model folder)
* ``folder``: a plain folder of images, no poses
* ``video``: a video file (.mp4, .mov, ...), frames decoded at a chosen rate, no poses

`detect_format` tries them in that order.  Writers: ``colmap``, ``transforms``, ``7scenes``.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import WsclocError
from ..scene import Scene
from . import cambridge, colmap, folder, sevenscenes, transforms, video

# Detection order: the most specific marker files first, a bare folder of images last.
READERS = {
    "transforms": transforms,
    "cambridge": cambridge,
    "7scenes": sevenscenes,
    "colmap": colmap,
    "folder": folder,
    "video": video,
}
WRITERS = {"colmap": colmap.write, "transforms": transforms.write, "7scenes": sevenscenes.write}

_LOOKED_FOR = (
    "transforms.json or transforms_train.json (transforms), dataset_train.txt / dataset_test.txt (cambridge), "
    "TrainSplit.txt / TestSplit.txt or seq-XX/frame-*.pose.txt (7scenes), cameras and images .txt/.bin in the "
    "folder, sparse/0, sparse or sparse/* (colmap), image files (folder), a video file "
    f"({', '.join(video.VIDEO_SUFFIXES)}) (video)"
)


def detect_format(path: str | Path) -> str:
    """The name of the format of the dataset at ``path``; WsclocError if none matches."""
    path = Path(path)
    if not path.exists():
        raise WsclocError(f"{path}: not found")
    for name, module in READERS.items():
        if module.looks_like(path):
            return name
    raise WsclocError(f"{path}: cannot tell the dataset format; looked for {_LOOKED_FOR}. Choose one with --format")


def load_scene(
    path: str | Path,
    fmt: str | None = None,
    *,
    poses_as: str | None = None,
    intrinsics=None,
    fov_deg: float | None = None,
    focal_px: float | None = None,
    images: str | Path | None = None,
    fps: float | None = None,
    num_frames: int | None = None,
    max_frames: int | None = None,
) -> Scene:
    """Read the dataset at ``path`` as a Scene.

    fmt: one of READERS, or None to detect it.  poses_as: "gt" or "input" to say what the
    dataset's poses are (defaults: gt for 7scenes / cambridge, input for colmap / transforms,
    unless our writers' marker says otherwise).  intrinsics / fov_deg / focal_px: folder and
    video formats only (see `folder.choose_intrinsics`).  images: the images folder of a COLMAP
    model (colmap only; found automatically otherwise).  fps / num_frames / max_frames: video
    only (frames per second kept, or about this many over the clip; at most max_frames).
    """
    path = Path(path)
    if not path.exists():
        raise WsclocError(f"{path}: not found")
    if fmt is None:
        fmt = detect_format(path)
    if fmt not in READERS:
        raise WsclocError(f"unknown format {fmt!r}; expected one of {', '.join(READERS)}")
    if fmt not in ("transforms", "video") and not path.is_dir():
        raise WsclocError(f"{path}: expected a folder for format {fmt}")
    if fmt == "video":
        if not path.is_file():
            raise WsclocError(f"{path}: expected a video file for format video")
        return video.read(path, poses_as, intrinsics=intrinsics, fov_deg=fov_deg, focal_px=focal_px, fps=fps,
                          num_frames=num_frames, max_frames=max_frames)
    if fmt == "folder":
        return folder.read(path, poses_as, intrinsics=intrinsics, fov_deg=fov_deg, focal_px=focal_px)
    if fmt == "colmap":
        return colmap.read(path, poses_as, images=images)
    return READERS[fmt].read(path, poses_as)


def write_scene(scene: Scene, out: str | Path, to: str) -> None:
    """Write ``scene`` at ``out`` (which must not exist or be empty) in format ``to``;
    atomically: on any error nothing is left at ``out``."""
    if to not in WRITERS:
        raise WsclocError(f"cannot write format {to!r}; expected one of {', '.join(WRITERS)}")
    WRITERS[to](scene, out)

