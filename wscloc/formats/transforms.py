"""nerfstudio / instant-ngp ``transforms.json``: reader and writer.

Input: a transforms.json file, a folder holding one, or a folder of Blender-style
transforms_train.json / transforms_val.json / transforms_test.json.

* Poses: ``transform_matrix`` is camera-to-world in OpenGL axes (x right, y up, z backward);
  ours = GL @ diag(1, -1, -1, 1).  nerfstudio's ``applied_transform`` / instant-ngp's
  ``scale`` / ``offset`` are not undone: they only change the world frame.
* Intrinsics: ``fl_x``, ``fl_y``, ``cx``, ``cy``, ``w``, ``h`` at the root or per frame (per frame
  wins); without ``fl_x``, ``camera_angle_x`` (and ``camera_angle_y``) in radians; ``fl_y``
  defaults to ``fl_x``; cx, cy default to the image centre; ``w``, ``h`` to the image's real
  size; intrinsics for another size than the image's are scaled to it.  Like COLMAP, these
  files put the centre of the top-left pixel at (0.5, 0.5): cx_ours = cx - 0.5.  Distortion
  ``k1 k2 p1 p2 [k3]`` (camera_model OPENCV); fisheye models (``k4``) are refused.
* Images: ``file_path`` relative to the JSON's folder (absolute paths and ones that climb out
  of it with ``..`` are refused); without a suffix (Blender scenes) .png
  then .jpg are tried.  A frame's name is that path, normalised.
* Splits: nerfstudio's ``train_filenames`` / ``val_filenames`` / ``test_filenames``.  Validation
  frames are held out, so they count as **test** (never trained on).  With ``train_filenames``
  present a frame in no list is an error; without it, unlisted frames are training frames.
  Blender-style files: val and test files are test.
* Pose kind: ``input_c2w`` by default; our writer records the kind in the root key
  ``wscloc_poses`` ("gt" | "input"), which the reader honours; ``poses_as`` overrides both.
"""

from __future__ import annotations

import math
import posixpath
from pathlib import Path

import numpy as np

from ..errors import WsclocError
from ..geometry.camera import Intrinsics
from ..io import atomic_directory, atomic_write_json, image_size, path_inside, read_json
from ..scene import Frame, Scene, assign_time_indices
from . import common

GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])  # c2w_cv = c2w_gl @ GL_TO_CV (and back: it is its own inverse)
PIXEL_OFFSET = 0.5
FILE = "transforms.json"
BLENDER_FILES = {"train": "transforms_train.json", "val": "transforms_val.json", "test": "transforms_test.json"}
POSES_KEY = "wscloc_poses"


def looks_like(path: Path) -> bool:
    if path.is_file():
        return path.suffix.lower() == ".json"
    return path.is_dir() and ((path / FILE).is_file() or (path / BLENDER_FILES["train"]).is_file())


def _norm(p: str) -> str:
    return posixpath.normpath(p.replace("\\", "/"))


def _number(d: dict, key: str, where: str):
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise WsclocError(f"{where}: {key} must be a finite number, got {v!r}")
    return float(v)


def _intrinsics(root: dict, frame: dict, size: tuple[int, int], where: str) -> Intrinsics:
    def get(key):
        for d in (frame, root):
            if key in d:
                return _number(d, key, where)
        return None

    if str(frame.get("camera_model", root.get("camera_model", "OPENCV"))).upper() not in ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE"):
        raise WsclocError(f"{where}: camera_model {frame.get('camera_model', root.get('camera_model'))!r} is not supported (expected OPENCV or PINHOLE)")
    w = get("w")
    h = get("h")
    w, h = (int(w), int(h)) if w and h else size
    fx, fy = get("fl_x"), get("fl_y")
    if fx is None:
        angle_x = get("camera_angle_x")
        if angle_x is None:
            raise WsclocError(f"{where}: no focal length (expected fl_x or camera_angle_x, per frame or at the root)")
        fx = 0.5 * w / math.tan(0.5 * angle_x)
        angle_y = get("camera_angle_y")
        fy = 0.5 * h / math.tan(0.5 * angle_y) if angle_y is not None else fx
    fy = fx if fy is None else fy
    cx, cy = get("cx"), get("cy")
    cx = w / 2 if cx is None else cx
    cy = h / 2 if cy is None else cy
    if get("k4"):
        raise WsclocError(f"{where}: fisheye distortion (k4) is not supported")
    k = [get(key) or 0.0 for key in ("k1", "k2", "p1", "p2", "k3")]
    dist = tuple(k[:4] if not k[4] else k) if any(k) else ()
    try:
        intr = Intrinsics(w, h, fx, fy, cx - PIXEL_OFFSET, cy - PIXEL_OFFSET, dist)
    except ValueError as e:
        raise WsclocError(f"{where}: {e}") from None
    return intr if (w, h) == size else intr.scaled(*size)


def _resolve_image(base: Path, file_path: str, where: str) -> tuple[str, Path]:
    path_inside(base, file_path, where)
    rel = _norm(file_path)
    cands = [rel] if Path(rel).suffix.lower() in common.IMAGE_SUFFIXES else [rel, rel + ".png", rel + ".jpg"]
    for cand in cands:
        if (base / cand).is_file():
            return cand, base / cand
    raise WsclocError(f"{where}: image {file_path!r} not found (looked for {', '.join(str(base / c) for c in cands)})")


def _read_file(path: Path, default_split: str | None):
    data = read_json(path)
    if not isinstance(data, dict) or not isinstance(data.get("frames"), list):
        raise WsclocError(f"{path}: expected a JSON object with a 'frames' list")
    base = path.parent
    lists = {}
    for split, key in (("train", "train_filenames"), ("test", "val_filenames"), ("test", "test_filenames")):
        if key in data:
            if not isinstance(data[key], list):
                raise WsclocError(f"{path}: {key} must be a list of file paths")
            for p in data[key]:
                lists[_norm(str(p))] = (split, key)
    frames = []
    used = set()
    for i, fr in enumerate(data["frames"]):
        loc = f"{path}: frames[{i}]"
        if not isinstance(fr, dict) or "file_path" not in fr or "transform_matrix" not in fr:
            raise WsclocError(f"{loc}: expected an object with file_path and transform_matrix")
        loc = f"{loc} ({fr['file_path']})"
        name, image_path = _resolve_image(base, str(fr["file_path"]), loc)
        try:
            gl = np.array(fr["transform_matrix"], dtype=np.float64)
        except (TypeError, ValueError):
            raise WsclocError(f"{loc}: transform_matrix must be a 4x4 array of numbers") from None
        if gl.shape not in ((4, 4), (3, 4)):
            raise WsclocError(f"{loc}: transform_matrix must be 4x4, got shape {gl.shape}")
        if gl.shape == (3, 4):
            gl = np.vstack([gl, [0.0, 0.0, 0.0, 1.0]])
        c2w = common.checked_c2w(gl @ GL_TO_CV, loc)
        if default_split is not None:
            split = default_split
        elif lists:
            key = next((k for k in (_norm(str(fr["file_path"])), name) if k in lists), None)
            if key is None:
                if "train_filenames" in data:
                    raise WsclocError(f"{loc}: listed in none of train_filenames, val_filenames, test_filenames")
                split = "train"
            else:
                split = lists[key][0]
                used.add(key)
        else:
            split = "train"
        frames.append(
            Frame(
                name=name,
                image_path=image_path,
                sequence=common.sequence_of(name, base.name),
                time_index=0,
                intrinsics=_intrinsics(data, fr, image_size(image_path), loc),
                split=split,
            )
        )
        frames[-1].input_c2w = c2w  # moved to gt_c2w by the caller if needed
    unknown = [(p, key) for p, (_, key) in lists.items() if p not in used]
    if default_split is None and unknown:
        p, key = unknown[0]
        raise WsclocError(f"{path}: {key} names {p!r}, which is not a frame of the file")
    return frames, data.get(POSES_KEY)


def read(path: str | Path, poses_as: str | None = None) -> Scene:
    path = Path(path)
    if path.is_dir() and not (path / FILE).is_file() and (path / BLENDER_FILES["train"]).is_file():
        frames, marker = [], None
        for split, fname in BLENDER_FILES.items():
            if (path / fname).is_file():
                got, m = _read_file(path / fname, "train" if split == "train" else "test")
                frames += got
                marker = marker or m
        where = str(path / BLENDER_FILES["train"])
        root = path
    else:
        file = path / FILE if path.is_dir() else path
        frames, marker = _read_file(file, None)
        where, root = str(file), file.parent
    kind = common.resolve_poses_as(poses_as, marker, "input", where)
    if kind == "gt":
        for f in frames:
            f.gt_c2w, f.input_c2w = f.input_c2w, None
    if not frames:
        raise WsclocError(f"{where}: no frames")
    assign_time_indices(frames)
    return Scene(frames=frames, root=root, source_format="transforms", extra={"poses": kind})


def _intrinsics_keys(intr: Intrinsics) -> dict:
    d = {
        "w": intr.width,
        "h": intr.height,
        "fl_x": intr.fx,
        "fl_y": intr.fy,
        "cx": intr.cx + PIXEL_OFFSET,
        "cy": intr.cy + PIXEL_OFFSET,
        "camera_model": "OPENCV",
    }
    dist = list(intr.dist) + [0.0] * (4 - len(intr.dist))
    d.update(k1=dist[0], k2=dist[1], p1=dist[2], p2=dist[3])
    if len(dist) > 4:
        d["k3"] = dist[4]
    return d


def write(scene: Scene, out: str | Path) -> None:
    """Write ``scene`` as OUT/transforms.json with the images copied to OUT/NAME.

    Shared intrinsics go at the root, differing ones per frame; the splits go to
    train_filenames / test_filenames, the pose kind to ``wscloc_poses``.
    """
    kind = common.scene_pose_kind(scene, "transforms.json")
    shared = len({f.intrinsics for f in scene.frames}) == 1
    with atomic_directory(out) as tmp:
        doc: dict = {}
        if shared:
            doc.update(_intrinsics_keys(scene.frames[0].intrinsics))
        frames, splits = [], {"train": [], "test": []}
        for f in scene.frames:
            rel = common.output_relpath(f)
            common.copy_file(Path(f.image_path), tmp / rel)
            entry = {"file_path": rel, "transform_matrix": (common.frame_pose(f, kind) @ GL_TO_CV).tolist()}
            if not shared:
                entry.update(_intrinsics_keys(f.intrinsics))
            frames.append(entry)
            splits[f.split].append(rel)
        doc[POSES_KEY] = kind
        doc["train_filenames"] = splits["train"]
        doc["test_filenames"] = splits["test"]
        doc["frames"] = frames
        atomic_write_json(tmp / FILE, doc)
