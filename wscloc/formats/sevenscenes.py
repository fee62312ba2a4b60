"""Microsoft 7-Scenes layout: reader and writer.

Layout::

    ROOT/TrainSplit.txt, ROOT/TestSplit.txt   lines "sequenceN" -> folder seq-0N (N >= 1)
    ROOT/seq-01/frame-000000.color.png        colour image (.color.jpg also accepted)
    ROOT/seq-01/frame-000000.depth.png        optional, uint16 millimetres, 0 and 65535 invalid
    ROOT/seq-01/frame-000000.pose.txt         4x4 camera-to-world, 4 rows of 4 numbers
    ROOT/intrinsics.json                      optional, ours (see below)
    ROOT/wscloc.json                          optional, ours: {"poses": "gt"|"input", ...}

Frames are named ``seq-01/frame-000000.color.png``; the sequence is the folder and the time
index the frame number.  Without split files every sequence is training data; a sequence
folder listed in neither split file is left out (``scene.extra["unlisted_sequences"]``).  In a
listed sequence, a pose file without its colour image is an error naming the missing image.

Intrinsics are not in the original files: fx = fy = 585, cx = 320, cy = 240 at 640 x 480, taken
as published, scaled when the images have another size.  ``intrinsics.json`` overrides them::

    {"width": 640, "height": 480, "fx": 585.0, "fy": 585.0, "cx": 320.0, "cy": 240.0,
     "dist": [],                               # optional OpenCV k1 k2 p1 p2 [k3]
     "frames": {"seq-01/frame-000000.color.png": {...same keys...}}}   # optional per frame

in our pixel convention (pixel (0, 0) is the centre of the top-left pixel), scaled to each
image's real size when that differs from width x height.

Rotations in the real files are orthonormal only to about 1e-4: they are accepted within
common.ROTATION_TOLERANCE and projected onto SO(3).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..errors import WsclocError, where
from ..geometry.camera import Intrinsics
from ..io import atomic_directory, atomic_write_json, atomic_write_text, image_size, read_image, read_json, write_image
from ..scene import Frame, Scene, natural_key
from . import common

DEFAULT_INTRINSICS = Intrinsics(640, 480, 585.0, 585.0, 320.0, 240.0)
SPLIT_FILES = {"train": "TrainSplit.txt", "test": "TestSplit.txt"}
INTRINSICS_FILE = "intrinsics.json"

_SEQ_DIR = re.compile(r"^seq-(\d+)$")
_COLOR = re.compile(r"^frame-(\d+)\.color\.(png|jpg|jpeg)$", re.IGNORECASE)
_POSE = re.compile(r"^frame-(\d+)\.pose\.txt$")
_SPLIT_LINE = re.compile(r"^sequence\s*-?\s*(\d+)$", re.IGNORECASE)


def looks_like(root: Path) -> bool:
    if not root.is_dir():
        return False
    if any((root / f).is_file() for f in SPLIT_FILES.values()):
        return True
    return any(d.is_dir() and _SEQ_DIR.match(d.name) and any(d.glob("frame-*.pose.txt")) for d in root.iterdir())


def read_pose_file(path: Path) -> np.ndarray:
    """A 7-Scenes pose file: 4 rows of 4 numbers, camera-to-world.  Returns (4, 4) float64 with
    the rotation projected onto SO(3); errors name the file and line."""
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        raise WsclocError(f"{path}: pose file not found (expected a 4x4 camera-to-world matrix)") from None
    rows = []
    for lineno, line in enumerate(text.splitlines(), 1):
        tokens = line.split()
        if not tokens:
            continue
        if len(tokens) != 4:
            raise WsclocError(
                f"{where(path, lineno)}: expected 4 numbers per row of a 4x4 camera-to-world matrix, "
                f"got {len(tokens)}"
            )
        rows.append(common.parse_floats(tokens, where(path, lineno)))
    if len(rows) != 4:
        raise WsclocError(f"{path}: expected 4 rows of 4 numbers (a 4x4 camera-to-world matrix), got {len(rows)} rows")
    return common.checked_c2w(np.array(rows), str(path))


def _read_split_file(path: Path, root: Path) -> list[str]:
    seqs = []
    for lineno, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        m = _SPLIT_LINE.match(text)
        if not m:
            raise WsclocError(f"{where(path, lineno)}: expected a line 'sequenceN' (N >= 1), got {text!r}")
        seq = f"seq-{int(m.group(1)):02d}"
        if not (root / seq).is_dir():
            raise WsclocError(f"{where(path, lineno)}: names {text!r}, but {root / seq}/ does not exist")
        seqs.append(seq)
    return seqs


def _intrinsics_from(d, path: Path, key: str) -> Intrinsics:
    if not isinstance(d, dict):
        raise WsclocError(f"{path}: {key} must be an object with width, height, fx, fy, cx, cy")
    missing = [k for k in ("width", "height", "fx", "fy", "cx", "cy") if k not in d]
    if missing:
        raise WsclocError(f"{path}: {key} lacks {', '.join(missing)} (expected width, height, fx, fy, cx, cy)")
    try:
        return Intrinsics.from_dict(d)
    except (TypeError, ValueError) as e:
        raise WsclocError(f"{path}: {key}: {e}") from None


def read_intrinsics_file(path: Path) -> tuple[Intrinsics, dict[str, Intrinsics]]:
    """(intrinsics for every frame, per-frame overrides by name) from an intrinsics.json."""
    data = read_json(path)
    base = _intrinsics_from(data, path, "the root object")
    frames = data.get("frames", {})
    if not isinstance(frames, dict):
        raise WsclocError(f"{path}: 'frames' must map frame names to intrinsics objects")
    per_frame = {name: _intrinsics_from(d, path, f"frames[{name!r}]") for name, d in frames.items()}
    return base, per_frame


def _check_every_pose_has_an_image(folder: Path, colour: dict[int, Path]) -> None:
    """A frame of a listed sequence is its pose file; one without its colour image is a lost
    frame, refused rather than silently left out."""
    lost = sorted(p for p in folder.glob("frame-*.pose.txt")
                  if _POSE.match(p.name) and int(_POSE.match(p.name).group(1)) not in colour)
    if lost:
        stem = lost[0].name.split(".pose.")[0]
        raise WsclocError(
            f"{folder / (stem + '.color.png')}: image not found, but {lost[0].name} lists the frame "
            f"({len(lost)} frame{'s' if len(lost) > 1 else ''} of {folder.name} without an image); restore the "
            "images or remove their pose files"
        )


def read(root: str | Path, poses_as: str | None = None) -> Scene:
    root = Path(root)
    sidecar = common.read_sidecar(root)
    kind = common.resolve_poses_as(poses_as, sidecar.get("poses"), "gt", str(root / common.SIDECAR))
    seq_dirs = sorted((d.name for d in root.iterdir() if d.is_dir() and _SEQ_DIR.match(d.name)), key=natural_key)

    split_of: dict[str, str] = {}
    have_split_files = False
    for split, fname in SPLIT_FILES.items():
        path = root / fname
        if not path.is_file():
            continue
        have_split_files = True
        for seq in _read_split_file(path, root):
            if split_of.get(seq, split) != split:
                raise WsclocError(f"{path}: {seq} is listed in both {SPLIT_FILES['train']} and {SPLIT_FILES['test']}")
            split_of[seq] = split
    if not have_split_files:
        split_of = {seq: "train" for seq in seq_dirs}
    if not split_of:
        raise WsclocError(f"{root}: no sequences (expected seq-XX/ folders listed in {', '.join(SPLIT_FILES.values())})")

    base, per_frame = DEFAULT_INTRINSICS, {}
    if (root / INTRINSICS_FILE).is_file():
        base, per_frame = read_intrinsics_file(root / INTRINSICS_FILE)

    frames = []
    for seq in sorted(split_of, key=natural_key):
        colour: dict[int, Path] = {}
        for p in (root / seq).iterdir():
            m = _COLOR.match(p.name)
            # Prefer .png (the original layout) when a frame has both.
            if m and (int(m.group(1)) not in colour or p.suffix.lower() == ".png"):
                colour[int(m.group(1))] = p
        if not colour:
            raise WsclocError(f"{root / seq}: no frames (expected frame-XXXXXX.color.png or .color.jpg)")
        _check_every_pose_has_an_image(root / seq, colour)
        for idx in sorted(colour):
            img = colour[idx]
            stem = img.name.split(".color.")[0]
            name = f"{seq}/{img.name}"
            w, h = image_size(img)
            intr = per_frame.get(name, base)
            if (intr.width, intr.height) != (w, h):
                intr = intr.scaled(w, h)
            depth = img.with_name(f"{stem}.depth.png")
            frame = Frame(
                name=name,
                image_path=img,
                sequence=seq,
                time_index=idx,
                intrinsics=intr,
                split=split_of[seq],
                depth_path=depth if depth.is_file() else None,
            )
            common.set_pose(frame, read_pose_file(img.with_name(f"{stem}.pose.txt")), kind)
            frames.append(frame)
    unlisted = [s for s in seq_dirs if s not in split_of]
    return Scene(frames=frames, root=root, source_format="7scenes", extra={"unlisted_sequences": unlisted, "poses": kind})


def _format_pose(c2w: np.ndarray) -> str:
    return "".join(" ".join(f"{v:.17g}" for v in row) + "\n" for row in c2w)


def write(scene: Scene, out: str | Path) -> None:
    """Write ``scene`` in the 7-Scenes layout at ``out`` (which must not exist or be empty).

    Each (sequence, split) pair becomes one seq-NN folder (7-Scenes splits by sequence), in
    natural order of the sequence names, training before test; frames are numbered by their
    time index.  PNG and JPEG images are copied (``.color.png`` / ``.color.jpg``), others
    converted to PNG; depth PNGs are copied.  Writes TrainSplit.txt, TestSplit.txt,
    intrinsics.json and wscloc.json (pose kind and the source name of each frame).
    """
    kind = common.scene_pose_kind(scene, "a 7-Scenes layout")
    groups: dict[tuple[str, str], list[Frame]] = {}
    for f in scene.frames:
        groups.setdefault((f.sequence, f.split), []).append(f)
    order = sorted(groups, key=lambda k: (natural_key(k[0]), k[1] != "train"))
    with atomic_directory(out) as tmp:
        split_lines = {"train": [], "test": []}
        intrinsics: dict[str, Intrinsics] = {}
        source_names: dict[str, str] = {}
        for n, key in enumerate(order, 1):
            seq = f"seq-{n:02d}"
            split_lines[key[1]].append(f"sequence{n}")
            frames = sorted(groups[key], key=lambda f: f.time_index)
            numbers = [f.time_index for f in frames]
            if len(set(numbers)) != len(numbers) or min(numbers) < 0:
                numbers = list(range(len(frames)))
            for num, f in zip(numbers, frames):
                stem = f"frame-{num:06d}"
                suffix = Path(f.image_path).suffix.lower()
                if suffix in (".jpg", ".jpeg"):
                    name = f"{seq}/{stem}.color.jpg"
                    common.copy_file(Path(f.image_path), tmp / name)
                elif suffix == ".png":
                    name = f"{seq}/{stem}.color.png"
                    common.copy_file(Path(f.image_path), tmp / name)
                else:
                    name = f"{seq}/{stem}.color.png"
                    write_image(tmp / name, read_image(f.image_path))
                if f.depth_path is not None:
                    common.copy_file(Path(f.depth_path), tmp / seq / f"{stem}.depth.png")
                atomic_write_text(tmp / seq / f"{stem}.pose.txt", _format_pose(common.frame_pose(f, kind)))
                intrinsics[name] = f.intrinsics
                source_names[name] = f.name
        for split, fname in SPLIT_FILES.items():
            atomic_write_text(tmp / fname, "".join(line + "\n" for line in split_lines[split]))
        # The most common intrinsics at the root, the others as per-frame overrides.
        values = list(intrinsics.values())
        base = max(dict.fromkeys(values), key=values.count)
        doc = base.to_dict()
        overrides = {name: intr.to_dict() for name, intr in intrinsics.items() if intr != base}
        if overrides:
            doc["frames"] = overrides
        atomic_write_json(tmp / INTRINSICS_FILE, doc)
        common.write_sidecar(tmp, {"poses": kind, "source_names": source_names})
