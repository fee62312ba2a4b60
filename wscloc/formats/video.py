"""A video file (a phone clip, .mp4 / .mov / ...): reader.

The frames are decoded with OpenCV (``cv2.VideoCapture``, which applies the clip's rotation
metadata) at a chosen rate: ``fps`` frames per second of video, or by default as many as
``num_frames`` (DEFAULT_NUM_FRAMES, like nerfstudio's ``ns-process-data video
--num-frames-target``) spread evenly over the clip.  Each kept frame is written once as a PNG
into a cache folder keyed by the video's path, size, modification time and the rate, so
`info`, `prepare` and `run` decode a clip once.  The cache is ``$WSCLOC_CACHE`` if set, else
``$XDG_CACHE_HOME/wscloc`` (default ``~/.cache/wscloc``), under ``video/``.

The clip is one training sequence named after the file; a frame's name is
``frame-NNNNNN.png`` with NNNNNN its frame number in the clip, and its time index is that
number computed from its timestamp (seconds x the clip's frame rate), so time codes keep the
real spacing of the kept frames.  ``scene.extra["timestamps_s"]`` holds every kept frame's
timestamp.  No poses.  Intrinsics as for a folder of photos (`wscloc.formats.folder`): given,
else from ``focal_px`` / ``fov_deg``, else guessed.
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import cv2
import numpy as np

from ..errors import WsclocError
from ..io import atomic_directory, atomic_write_json, cache_root, image_size, read_json
from ..scene import Frame, Scene
from . import folder

VIDEO_SUFFIXES = (".mp4", ".mov", ".m4v", ".avi", ".mkv", ".webm", ".mpg", ".mpeg", ".3gp")
DEFAULT_NUM_FRAMES = 100
INDEX_JSON = "frames.json"


def is_video(path: Path) -> bool:
    return Path(path).suffix.lower() in VIDEO_SUFFIXES


def looks_like(path: Path) -> bool:
    return path.is_file() and is_video(path)


def _open(path: Path) -> cv2.VideoCapture:
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise WsclocError(f"{path}: OpenCV cannot open this video (expected a video file such as .mp4 or .mov)")
    return cap


def frame_stride(total: int, native_fps: float, fps: float | None, num_frames: int | None) -> int:
    """Keep every stride-th decoded frame: ``fps`` frames per second of video, else about
    ``num_frames`` (default DEFAULT_NUM_FRAMES) over the whole clip."""
    if fps is not None:
        if not fps > 0:
            raise WsclocError(f"--fps must be positive, got {fps!r}")
        return max(1, round(native_fps / fps)) if native_fps > 0 else 1
    target = DEFAULT_NUM_FRAMES if num_frames is None else num_frames
    if target < 1:
        raise WsclocError(f"--num-frames must be a positive number of frames, got {target!r}")
    return max(1, math.ceil(total / target)) if total > 0 else 1


def extract_frames(path: Path, out: Path, stride: int, max_frames: int | None = None) -> list[dict]:
    """Decode ``path`` keeping every ``stride``-th frame (at most ``max_frames``) as PNG files in
    ``out``; returns one {"file", "number", "timestamp_s"} per kept frame, in time order."""
    cap = _open(path)
    native_fps = cap.get(cv2.CAP_PROP_FPS) or 0.0
    kept: list[dict] = []
    number = -1
    try:
        while max_frames is None or len(kept) < max_frames:
            if not cap.grab():
                break
            number += 1
            if number % stride:
                continue
            ok, bgr = cap.retrieve()
            if not ok or bgr is None:
                raise WsclocError(f"{path}: frame {number} could not be decoded")
            timestamp = cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
            if not timestamp and number and native_fps > 0:  # some backends give no timestamps
                timestamp = number / native_fps
            name = f"frame-{number:06d}.png"
            if not cv2.imwrite(str(out / name), bgr):
                raise WsclocError(f"{out / name}: OpenCV could not write the frame")
            kept.append({"file": name, "number": number, "timestamp_s": round(float(timestamp), 6)})
    finally:
        cap.release()
    if not kept:
        raise WsclocError(f"{path}: no frame could be decoded (an empty or unsupported video)")
    return kept


def cached_frames(path: Path, fps: float | None = None, num_frames: int | None = None,
                  max_frames: int | None = None) -> tuple[Path, dict]:
    """The folder of the clip's kept frames (decoded now unless cached) and its index
    ({"video", "native_fps", "stride", "frames": [...]})."""
    cap = _open(path)
    total, native_fps = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0), float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
    cap.release()
    stride = frame_stride(total, native_fps, fps, num_frames)
    st = path.stat()
    key = hashlib.sha1(f"{path.resolve()}|{st.st_size}|{st.st_mtime_ns}|{stride}|{max_frames}".encode()).hexdigest()
    folder_path = cache_root() / "video" / f"{path.stem[:40]}-{key[:16]}"
    if (folder_path / INDEX_JSON).is_file():
        return folder_path, read_json(folder_path / INDEX_JSON)
    with atomic_directory(folder_path, overwrite=True) as tmp:
        kept = extract_frames(path, tmp, stride, max_frames)
        index = {"video": str(path.resolve()), "native_fps": native_fps, "frames_in_video": total,
                 "stride": stride, "frames": kept}
        atomic_write_json(tmp / INDEX_JSON, index)
    return folder_path, index


def read(path: str | Path, poses_as: str | None = None, intrinsics=None, fov_deg: float | None = None,
         focal_px: float | None = None, fps: float | None = None, num_frames: int | None = None,
         max_frames: int | None = None) -> Scene:
    path = Path(path)
    if poses_as is not None:
        raise WsclocError(f"{path}: a video has no poses (--poses-as does not apply)")
    frames_dir, index = cached_frames(path, fps, num_frames, max_frames)
    native_fps = index["native_fps"]
    sequence = path.stem
    frames = []
    intr, how = None, ""
    for entry in index["frames"]:
        if intr is None:
            w0, h0 = image_size(frames_dir / entry["file"])
            intr, how = folder.choose_intrinsics(w0, h0, intrinsics=intrinsics, fov_deg=fov_deg, focal_px=focal_px)
        t = entry["timestamp_s"]
        time_index = int(round(t * native_fps)) if native_fps > 0 else int(entry["number"])
        frames.append(Frame(name=entry["file"], image_path=frames_dir / entry["file"], sequence=sequence,
                            time_index=time_index, intrinsics=intr))
    times = np.array([f.time_index for f in frames])
    if np.any(np.diff(times) <= 0):  # timestamps that do not increase: fall back to frame numbers
        for f, entry in zip(frames, index["frames"]):
            f.time_index = int(entry["number"])
    extra = {"intrinsics": how, "intrinsics_guessed": how.startswith("guessed"),
             "timestamps_s": [e["timestamp_s"] for e in index["frames"]],
             "video": {"fps": native_fps, "frames": index["frames_in_video"], "stride": index["stride"],
                       "frames_dir": str(frames_dir)}}
    return Scene(frames=frames, root=path, source_format="video", extra=extra)

