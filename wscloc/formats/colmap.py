"""COLMAP models (text or binary): reader, and the text writer the label stages use.

Where a model is looked for, given DIR: DIR itself (cameras + images .txt or .bin), then
DIR/sparse/0, DIR/sparse, then the first DIR/sparse/* in name order.  Images are looked for in
DIR/images (project layout), else beside the model (MODEL/../../images, MODEL/../images,
MODEL/images); ``images=`` overrides.  Reading goes through pycolmap; images are matched by
name, never by id.

Camera models: SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL (dist k, 0, 0, 0), RADIAL (k1, k2, 0, 0),
OPENCV (k1, k2, p1, p2) and FULL_OPENCV with k4 = k5 = k6 = 0 (k1, k2, p1, p2, k3).  COLMAP puts
the centre of the top-left pixel at (0.5, 0.5), we put it at (0, 0): cx_ours = cx_colmap - 0.5
(likewise cy), and the writer adds the 0.5 back.

A text model is checked line by line before pycolmap reads it (`validate_text_model`), so a
malformed one is refused naming the file, the line and what was expected; an image name that
climbs out of the images folder is refused.

Poses in a COLMAP model are ``input_c2w`` (weak labels the user brings) unless the model's
wscloc.json says "poses": "gt" or the caller passes ``poses_as``.  Every image in the model is
training data unless wscloc.json lists it under "test".  The sequence of a frame is the folder
of its name; frames of a sequence are in name order.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

import numpy as np

from .._pycolmap import import_pycolmap
from ..errors import WsclocError, where
from ..geometry.camera import Intrinsics
from ..io import atomic_directory, atomic_write_text, path_inside
from ..scene import Frame, Scene, assign_time_indices, natural_key
from . import common
from ..geometry.lie import pose_inverse
from ..geometry.rotations import matrix_to_quat_wxyz

PIXEL_OFFSET = 0.5  # COLMAP pixel coordinate of the centre of the top-left pixel


def _has_model(d: Path) -> bool:
    return any((d / f"cameras{s}").is_file() for s in (".txt", ".bin")) and any(
        (d / f"images{s}").is_file() for s in (".txt", ".bin")
    )


def find_model(path: Path) -> Path | None:
    path = Path(path)
    for cand in (path, path / "sparse" / "0", path / "sparse"):
        if cand.is_dir() and _has_model(cand):
            return cand
    sparse = path / "sparse"
    if sparse.is_dir():
        for cand in sorted((d for d in sparse.iterdir() if d.is_dir()), key=lambda d: natural_key(d.name)):
            if _has_model(cand):
                return cand
    return None


def looks_like(path: Path) -> bool:
    return path.is_dir() and find_model(path) is not None


def _find_images(path: Path, model_dir: Path) -> Path | None:
    for cand in (path / "images", model_dir.parent.parent / "images", model_dir.parent / "images", model_dir / "images"):
        if cand.is_dir():
            return cand
    return None


def _read_reconstruction(model_dir: Path):
    if (model_dir / "cameras.txt").is_file():
        validate_text_model(model_dir)
    pycolmap = import_pycolmap()

    try:
        return pycolmap.Reconstruction(str(model_dir))
    except (ValueError, RuntimeError, IndexError, KeyError) as e:  # binary models are not pre-checked
        raise WsclocError(f"{model_dir}: cannot read the COLMAP model ({e})") from None


# -- checks of a text model before pycolmap sees it: its own errors name neither file nor line --

# Parameter count of every camera model COLMAP defines; the first six are the ones we read.
SUPPORTED_MODELS = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 4, "RADIAL": 5, "OPENCV": 8, "FULL_OPENCV": 12}
OTHER_COLMAP_MODELS = {"OPENCV_FISHEYE": 8, "FOV": 5, "SIMPLE_RADIAL_FISHEYE": 4, "RADIAL_FISHEYE": 5,
                       "THIN_PRISM_FISHEYE": 12, "RAD_TAN_THIN_PRISM_FISHEYE": 16, "SIMPLE_DIVISION": 4,
                       "DIVISION": 5, "SIMPLE_FISHEYE": 3, "FISHEYE": 4}
_SUPPORTED_TEXT = ", ".join(SUPPORTED_MODELS) + " with k4 = k5 = k6 = 0"


def _data_lines(path: Path):
    """(line number, tokens) of the lines COLMAP reads: not blank, not a comment."""
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise WsclocError(f"{path}: cannot read ({e.strerror})") from None
    for lineno, line in enumerate(text.splitlines(), 1):
        tokens = line.split()
        if tokens and not tokens[0].startswith("#"):
            yield lineno, tokens


def _ints(tokens: list[str], loc: str, what: str) -> list[int]:
    out = []
    for tok in tokens:
        try:
            out.append(int(tok))
        except ValueError:
            raise WsclocError(f"{loc}: {what} must be an integer, got {tok!r}") from None
    return out


def _check_cameras_txt(path: Path) -> set[int]:
    ids: set[int] = set()
    for lineno, tokens in _data_lines(path):
        loc = where(path, lineno)
        if len(tokens) < 4:
            raise WsclocError(f"{loc}: expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS...', got {len(tokens)} fields")
        (cam_id,) = _ints(tokens[:1], loc, "CAMERA_ID")
        model = tokens[1]
        if model not in SUPPORTED_MODELS:
            kind = "a COLMAP camera model wscloc does not read" if model in OTHER_COLMAP_MODELS else "not a COLMAP camera model"
            raise WsclocError(f"{loc}: camera {cam_id} has model {model} ({kind}); supported: {_SUPPORTED_TEXT} "
                              "(undistort the images first, e.g. with COLMAP's image_undistorter)")
        width, height = _ints(tokens[2:4], loc, "WIDTH and HEIGHT")
        if width < 1 or height < 1:
            raise WsclocError(f"{loc}: camera {cam_id} is {width}x{height} pixels (expected positive WIDTH and HEIGHT)")
        n = SUPPORTED_MODELS[model]
        if len(tokens) - 4 != n:
            raise WsclocError(f"{loc}: camera model {model} takes {n} parameters, got {len(tokens) - 4}")
        common.parse_floats(tokens[4:], loc)
        if cam_id in ids:
            raise WsclocError(f"{loc}: camera {cam_id} is defined twice")
        ids.add(cam_id)
    return ids


def _check_points2d(tokens: list[str], loc: str) -> int:
    if len(tokens) % 3:
        raise WsclocError(f"{loc}: expected the 2-D points as triples 'X Y POINT3D_ID', got {len(tokens)} values")
    common.parse_floats([t for k, t in enumerate(tokens) if k % 3 != 2], loc)
    _ints(tokens[2::3], loc, "POINT3D_ID")
    return len(tokens) // 3


def _check_images_txt(path: Path, cameras: set[int], cameras_path: Path) -> dict[int, int]:
    """Image id -> number of its 2-D points.  Each image is two lines (the second, its 2-D
    points, may be blank), as COLMAP writes them."""
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError as e:
        raise WsclocError(f"{path}: cannot read ({e.strerror})") from None
    images: dict[int, int] = {}
    names: set[str] = set()
    k = 0
    while k < len(lines):
        tokens = lines[k].split()
        k += 1
        if not tokens or tokens[0].startswith("#"):
            continue
        loc = where(path, k)
        if len(tokens) != 10:
            raise WsclocError(f"{loc}: expected 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME' (10 fields, a NAME "
                              f"without spaces), got {len(tokens)}")
        image_id, cam_id = _ints([tokens[0], tokens[8]], loc, "IMAGE_ID and CAMERA_ID")
        q = common.parse_floats(tokens[1:5], loc)
        common.parse_floats(tokens[5:8], loc)
        if sum(v * v for v in q) < 1e-12:
            raise WsclocError(f"{loc}: image {image_id} has the zero quaternion (expected a unit QW QX QY QZ)")
        if cam_id not in cameras:
            raise WsclocError(f"{loc}: image {tokens[9]!r} uses CAMERA_ID {cam_id}, which {cameras_path} does not define")
        if image_id in images or tokens[9] in names:
            raise WsclocError(f"{loc}: image id {image_id} or name {tokens[9]!r} appears twice")
        names.add(tokens[9])
        points = lines[k].split() if k < len(lines) else []
        images[image_id] = _check_points2d(points, where(path, k + 1))
        k += 1
    return images


def _check_points3d_txt(path: Path, images: dict[int, int], images_path: Path) -> None:
    for lineno, tokens in _data_lines(path):
        loc = where(path, lineno)
        if len(tokens) < 8 or (len(tokens) - 8) % 2:
            raise WsclocError(f"{loc}: expected 'POINT3D_ID X Y Z R G B ERROR' and (IMAGE_ID POINT2D_IDX) pairs, "
                              f"got {len(tokens)} fields")
        _ints(tokens[:1], loc, "POINT3D_ID")
        common.parse_floats(tokens[1:4] + tokens[7:8], loc)
        if any(not 0 <= c <= 255 for c in _ints(tokens[4:7], loc, "R G B")):
            raise WsclocError(f"{loc}: colour {' '.join(tokens[4:7])} is outside 0-255")
        track = _ints(tokens[8:], loc, "a track entry")
        for image_id, idx in zip(track[::2], track[1::2]):
            if image_id not in images:
                raise WsclocError(f"{loc}: the track names image {image_id}, which {images_path} does not define")
            if not 0 <= idx < images[image_id]:
                raise WsclocError(f"{loc}: the track names 2-D point {idx} of image {image_id}, which has "
                                  f"{images[image_id]} 2-D points")


def validate_text_model(model_dir: Path) -> None:
    """Check cameras.txt, images.txt and points3D.txt of a text model; a WsclocError names the
    file, the line and what was expected."""
    cams, imgs, pts = (model_dir / f"{n}.txt" for n in ("cameras", "images", "points3D"))
    for path in (imgs, pts):
        if not path.is_file():
            raise WsclocError(f"{path}: missing; a COLMAP text model needs cameras.txt, images.txt and points3D.txt "
                              "(an empty points3D.txt will do)")
    images = _check_images_txt(imgs, _check_cameras_txt(cams), cams)
    _check_points3d_txt(pts, images, imgs)


def camera_to_intrinsics(camera, where: str) -> Intrinsics:
    """Intrinsics from a pycolmap Camera (see the module docstring for the models)."""
    model = camera.model.name
    p = [float(v) for v in camera.params]
    w, h = int(camera.width), int(camera.height)
    if model == "SIMPLE_PINHOLE":
        fx = fy = p[0]
        cx, cy, dist = p[1], p[2], ()
    elif model == "PINHOLE":
        fx, fy, cx, cy, dist = p[0], p[1], p[2], p[3], ()
    elif model == "SIMPLE_RADIAL":
        fx = fy = p[0]
        cx, cy, dist = p[1], p[2], (p[3], 0.0, 0.0, 0.0)
    elif model == "RADIAL":
        fx = fy = p[0]
        cx, cy, dist = p[1], p[2], (p[3], p[4], 0.0, 0.0)
    elif model == "OPENCV":
        fx, fy, cx, cy = p[:4]
        dist = tuple(p[4:8])
    elif model == "FULL_OPENCV" and not any(p[9:12]):
        fx, fy, cx, cy = p[:4]
        dist = tuple(p[4:9])
    else:
        raise WsclocError(
            f"{where}: camera {camera.camera_id} has model {model} with params {p}; supported: {_SUPPORTED_TEXT} "
            "(undistort the images first)"
        )
    if not any(dist):
        dist = ()
    try:
        return Intrinsics(w, h, fx, fy, cx - PIXEL_OFFSET, cy - PIXEL_OFFSET, dist)
    except ValueError as e:
        raise WsclocError(f"{where}: camera {camera.camera_id}: {e}") from None


def intrinsics_to_camera(intr: Intrinsics) -> tuple[str, list[float]]:
    """(COLMAP model name, params) for our Intrinsics: PINHOLE without distortion, OPENCV with
    4 coefficients, FULL_OPENCV with 5."""
    cx, cy = intr.cx + PIXEL_OFFSET, intr.cy + PIXEL_OFFSET
    dist = list(intr.dist)
    if not any(dist):
        return "PINHOLE", [intr.fx, intr.fy, cx, cy]
    if len(dist) == 4:
        return "OPENCV", [intr.fx, intr.fy, cx, cy, *dist]
    if len(dist) == 5:
        return "FULL_OPENCV", [intr.fx, intr.fy, cx, cy, *dist, 0.0, 0.0, 0.0]
    raise WsclocError(f"cannot write distortion {dist} as a COLMAP camera (expected k1 k2 p1 p2 [k3])")


def _num(v: float) -> str:
    return repr(float(v))


def write_colmap_text(
    directory: str | Path,
    entries: Iterable[tuple[str, Intrinsics, np.ndarray]],
    points: np.ndarray | None = None,
    *,
    colors: np.ndarray | None = None,
    flags: dict[str, Iterable[str]] | None = None,
    sidecar: dict | None = None,
) -> None:
    """Write a COLMAP text model (cameras.txt, images.txt, points3D.txt) into ``directory``.

    entries: (image name, Intrinsics, c2w (4, 4)) per image, in the order image ids are given
    (1, 2, ...).  Images with equal intrinsics share a camera.  images.txt holds the
    world-to-camera quaternion (qw qx qy qz, qw >= 0) and translation, and an empty line of 2-D
    points.  points: optional (N, 3) world points, colors: optional (N, 3) uint8; written with
    empty tracks.  flags (name -> strings, e.g. "interpolated") and ``sidecar`` (extra keys)
    go to wscloc.json beside the model, written only when given.

    Each file is written atomically; to make the whole model appear at once, call this on the
    temporary directory of ``wscloc.io.atomic_directory``.
    """
    directory = Path(directory)
    cameras: dict[Intrinsics, int] = {}
    image_lines = []
    names = set()
    for image_id, (name, intr, c2w) in enumerate(entries, 1):
        if not name or any(ch.isspace() for ch in name):
            raise WsclocError(f"COLMAP image names cannot be empty or contain whitespace: {name!r}")
        if name in names:
            raise WsclocError(f"two images named {name!r}")
        names.add(name)
        c2w = common.checked_c2w(c2w, f"pose of {name}")
        cam_id = cameras.setdefault(intr, len(cameras) + 1)
        cam_from_world = pose_inverse(c2w)
        q = matrix_to_quat_wxyz(cam_from_world[:3, :3])
        fields = [str(image_id), *map(_num, q), *map(_num, cam_from_world[:3, 3]), str(cam_id), name]
        image_lines.append(" ".join(fields) + "\n\n")

    cam_lines = []
    for intr, cam_id in cameras.items():
        model, params = intrinsics_to_camera(intr)
        cam_lines.append(" ".join([str(cam_id), model, str(intr.width), str(intr.height), *map(_num, params)]) + "\n")

    point_lines = []
    if points is not None:
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        rgb = np.full(pts.shape, 128, dtype=np.uint8) if colors is None else np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
        if len(rgb) != len(pts):
            raise ValueError(f"{len(pts)} points but {len(rgb)} colours")
        for i, (p, c) in enumerate(zip(pts, rgb), 1):
            point_lines.append(" ".join([str(i), *map(_num, p), *map(str, c.tolist()), "0"]) + "\n")

    directory.mkdir(parents=True, exist_ok=True)
    atomic_write_text(
        directory / "cameras.txt",
        "# Camera list with one line of data per camera:\n"
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
        f"# Number of cameras: {len(cam_lines)}\n" + "".join(cam_lines),
    )
    atomic_write_text(
        directory / "images.txt",
        "# Image list with two lines of data per image:\n"
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n"
        "#   POINTS2D[] as (X, Y, POINT3D_ID)\n"
        f"# Number of images: {len(image_lines)}\n" + "".join(image_lines),
    )
    atomic_write_text(
        directory / "points3D.txt",
        "# 3D point list with one line of data per point:\n"
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n"
        f"# Number of points: {len(point_lines)}\n" + "".join(point_lines),
    )
    extra = dict(sidecar or {})
    if flags:
        unknown = sorted(set(flags) - names)
        if unknown:
            raise WsclocError(f"flags given for images not in the model: {', '.join(unknown[:5])}")
        extra["flags"] = {name: list(v) for name, v in flags.items() if v}
    if extra:
        common.write_sidecar(directory, extra)


def _model_dir(directory: Path) -> Path:
    model_dir = find_model(Path(directory))
    if model_dir is None:
        raise WsclocError(
            f"{directory}: no COLMAP model (looked for cameras and images .txt or .bin in it, in sparse/0, "
            "sparse and sparse/*)"
        )
    return model_dir


def _poses_by_name(rec, model_dir: Path) -> dict[str, tuple[Intrinsics, np.ndarray]]:
    intrinsics = {cid: camera_to_intrinsics(cam, str(model_dir)) for cid, cam in rec.cameras.items()}
    out = {}
    for image in rec.images.values():
        if not image.has_pose:
            continue
        cam_from_world = np.vstack([image.cam_from_world().matrix(), [0.0, 0.0, 0.0, 1.0]])
        c2w = common.checked_c2w(np.linalg.inv(cam_from_world), f"{model_dir}: image {image.name}")
        out[image.name] = (intrinsics[image.camera_id], c2w)
    return dict(sorted(out.items(), key=lambda kv: natural_key(kv[0])))


def read_colmap_poses(directory: str | Path) -> dict[str, tuple[Intrinsics, np.ndarray]]:
    """Image name -> (Intrinsics, c2w (4, 4)) for every posed image of the COLMAP model (text or
    binary) in or under ``directory``, in natural name order."""
    model_dir = _model_dir(Path(directory))
    return _poses_by_name(_read_reconstruction(model_dir), model_dir)


def read_colmap_flags(directory: str | Path) -> dict[str, tuple[str, ...]]:
    """Image name -> flags (e.g. ("interpolated",)) from the model's wscloc.json; {} if none."""
    model_dir = _model_dir(Path(directory))
    flags = common.read_sidecar(model_dir).get("flags", {})
    if not isinstance(flags, dict):
        raise WsclocError(f"{model_dir / common.SIDECAR}: 'flags' must map image names to lists of strings")
    return {name: tuple(v) for name, v in flags.items()}


def read(path: str | Path, poses_as: str | None = None, images: str | Path | None = None) -> Scene:
    path = Path(path)
    model_dir = _model_dir(path)
    sidecar = common.read_sidecar(model_dir)
    kind = common.resolve_poses_as(poses_as, sidecar.get("poses"), "input", str(model_dir / common.SIDECAR))
    image_root = Path(images) if images is not None else _find_images(path, model_dir)
    if image_root is None:
        raise WsclocError(
            f"{path}: no images folder for the COLMAP model in {model_dir} (looked for {path / 'images'} and "
            "images/ beside the model); pass the images folder explicitly"
        )
    rec = _read_reconstruction(model_dir)
    poses = _poses_by_name(rec, model_dir)
    if not poses:
        raise WsclocError(f"{model_dir}: the COLMAP model has no registered images")
    test = set(sidecar.get("test", []))
    frames = []
    for name, (intr, c2w) in poses.items():
        image_path = path_inside(image_root, name, f"{model_dir}: image {name!r}")
        if not image_path.is_file():
            raise WsclocError(f"{model_dir}: image {name!r} of the model is not at {image_path}")
        frame = Frame(
            name=name,
            image_path=image_path,
            sequence=common.sequence_of(name, image_root.name),
            time_index=0,
            intrinsics=intr,
            split="test" if name in test else "train",
        )
        common.set_pose(frame, c2w, kind)
        frames.append(frame)
    assign_time_indices(frames)
    unposed = len(rec.images) - len(poses)
    return Scene(
        frames=frames,
        root=path,
        source_format="colmap",
        extra={"model": str(model_dir), "unposed_images": unposed, "poses": kind},
    )


def write(scene: Scene, out: str | Path) -> None:
    """Write ``scene`` as a COLMAP project: OUT/images/NAME (copies) and a text model in
    OUT/sparse/0 with wscloc.json (pose kind, test split)."""
    kind = common.scene_pose_kind(scene, "a COLMAP model")
    with atomic_directory(out) as tmp:
        entries = []
        test = []
        for f in scene.frames:
            rel = common.output_relpath(f)
            common.copy_file(Path(f.image_path), tmp / "images" / rel)
            entries.append((rel, f.intrinsics, common.frame_pose(f, kind)))
            if f.split == "test":
                test.append(rel)
        write_colmap_text(tmp / "sparse" / "0", entries, sidecar={"poses": kind, "test": test})
