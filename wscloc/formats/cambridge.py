"""Cambridge Landmarks (PoseNet) layout: reader.

Layout::

    ROOT/dataset_train.txt, ROOT/dataset_test.txt   3 header lines, then one line per image:
        seq1/frame00001.png X Y Z QW QX QY QZ
    ROOT/reconstruction.nvm                         VisualSFM model: per-image focal lengths
    ROOT/seq1/frame00001.png ...

(X, Y, Z) is the camera centre in the world and (QW, QX, QY, QZ) the world-to-camera rotation,
so c2w = [[R_wc^T, centre], [0, 1]].  Camera axes are OpenCV's already.

Intrinsics: fx = fy = the image's focal length in reconstruction.nvm (in pixels of the image as
stored; VisualSFM's radial term is not used), principal point at the image centre
((w - 1) / 2, (h - 1) / 2 in our convention), size from the image header.  NVM names use
.jpg where the split files use .png, so images are matched by path without suffix.  An image
that the NVM model lacks (a few per scene) gets the median focal length of the model; their
count is in ``scene.extra["focal_from_median"]``.  A missing reconstruction.nvm is an error.

The sequence of a frame is its folder (seq1, ...); frames of a sequence are in name order.
"""

from __future__ import annotations

from pathlib import Path, PurePosixPath

import numpy as np

from ..errors import WsclocError, where
from ..geometry.camera import Intrinsics
from ..io import image_size, path_inside
from ..scene import Frame, Scene, assign_time_indices
from . import common
from ..geometry.rotations import quat_wxyz_to_matrix

SPLIT_FILES = {"train": "dataset_train.txt", "test": "dataset_test.txt"}
NVM_FILE = "reconstruction.nvm"
HEADER_LINES = 3


def looks_like(root: Path) -> bool:
    return root.is_dir() and any((root / f).is_file() for f in SPLIT_FILES.values())


def _stem(name: str) -> str:
    return str(PurePosixPath(name.replace("\\", "/")).with_suffix(""))


def read_nvm_focals(path: Path) -> dict[str, float]:
    """Focal length per image (keyed by path without suffix) from the first model of an NVM
    file: "NVM_V3" header, the camera count, then lines "name focal qw qx qy qz cx cy cz radial 0"."""
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except FileNotFoundError:
        raise WsclocError(
            f"{path}: not found; Cambridge Landmarks needs it for the focal length of each image"
        ) from None
    numbered = [(i, line.split()) for i, line in enumerate(lines, 1) if line.strip()]
    if not numbered or numbered[0][1][0] != "NVM_V3":
        raise WsclocError(f"{where(path, numbered[0][0] if numbered else 1)}: expected the header 'NVM_V3'")
    if len(numbered) < 2:
        raise WsclocError(f"{path}: ends after the header (expected the number of cameras)")
    lineno, tokens = numbered[1]
    try:
        count = int(tokens[0])
    except ValueError:
        raise WsclocError(f"{where(path, lineno)}: expected the number of cameras, got {tokens[0]!r}") from None
    if count < 0 or len(numbered) < 2 + count:
        raise WsclocError(f"{where(path, lineno)}: says {count} cameras but the file has only {len(numbered) - 2} more lines")
    focals = {}
    for lineno, tokens in numbered[2 : 2 + count]:
        if len(tokens) < 11:
            raise WsclocError(
                f"{where(path, lineno)}: expected 'name focal qw qx qy qz cx cy cz radial 0', got {len(tokens)} fields"
            )
        (focal,) = common.parse_floats(tokens[1:2], where(path, lineno))
        if focal <= 0:
            raise WsclocError(f"{where(path, lineno)}: focal length must be positive, got {focal}")
        focals[_stem(tokens[0])] = focal
    return focals


def read(root: str | Path, poses_as: str | None = None) -> Scene:
    root = Path(root)
    kind = common.resolve_poses_as(poses_as, None, "gt", str(root))
    focals = read_nvm_focals(root / NVM_FILE)
    median_focal = float(np.median(list(focals.values()))) if focals else None
    frames: list[Frame] = []
    listed_in: dict[str, str] = {}
    from_median = 0
    for split, fname in SPLIT_FILES.items():
        path = root / fname
        if not path.is_file():
            continue
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
        for lineno, line in enumerate(lines[HEADER_LINES:], HEADER_LINES + 1):
            tokens = line.split()
            if not tokens:
                continue
            loc = where(path, lineno)
            if len(tokens) != 8:
                raise WsclocError(f"{loc}: expected 'IMAGE X Y Z QW QX QY QZ' (8 fields), got {len(tokens)}")
            name = tokens[0].replace("\\", "/")
            vals = np.array(common.parse_floats(tokens[1:], loc))
            centre, q_wxyz = vals[:3], vals[3:]
            norm = float(np.linalg.norm(q_wxyz))
            if abs(norm - 1.0) > common.ROTATION_TOLERANCE:
                raise WsclocError(f"{loc}: quaternion (qw qx qy qz) has norm {norm:.6g}, expected 1")
            if name in listed_in:
                raise WsclocError(f"{loc}: {name} is already listed in {listed_in[name]}")
            listed_in[name] = str(path)
            c2w = np.eye(4)
            c2w[:3, :3] = quat_wxyz_to_matrix(q_wxyz / norm).T
            c2w[:3, 3] = centre
            image_path = path_inside(root, name, loc)
            if not image_path.is_file():
                raise WsclocError(f"{loc}: image {image_path} not found")
            w, h = image_size(image_path)
            focal = focals.get(_stem(name))
            if focal is None:
                if median_focal is None:
                    raise WsclocError(f"{root / NVM_FILE}: has no cameras, so there is no focal length for {name}")
                focal, from_median = median_focal, from_median + 1
            frame = Frame(
                name=name,
                image_path=image_path,
                sequence=common.sequence_of(name, root.name),
                time_index=0,
                intrinsics=Intrinsics(w, h, focal, focal, (w - 1) / 2, (h - 1) / 2),
                split=split,
            )
            common.set_pose(frame, common.checked_c2w(c2w, loc), kind)
            frames.append(frame)
    if not frames:
        raise WsclocError(f"{root}: no images listed in {' or '.join(SPLIT_FILES.values())}")
    assign_time_indices(frames)
    return Scene(frames=frames, root=root, source_format="cambridge", extra={"focal_from_median": from_median, "poses": kind})
