"""The scene model every stage shares.

A scene is a list of frames.  Each frame has an image, its sequence and its time index
within that sequence (its position in capture order), its intrinsics, its split (train or
test) and, when the dataset has them, poses:

* ``gt_c2w``: ground truth (7-Scenes, Cambridge, the synthetic scene), used for evaluation
  only;
* ``input_c2w``: poses that came with the data as weak labels (a COLMAP model, a
  transforms.json from ARKit or odometry).  ``wscloc label --init input`` uses them.

Poses are camera-to-world 4x4 float64 in OpenCV axes (docs/CONVENTIONS.md).
"""

from __future__ import annotations

import re
from collections import OrderedDict
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Iterable

import numpy as np

from .errors import WsclocError
from .geometry.camera import Intrinsics

SPLITS = ("train", "test")


@dataclass
class Frame:
    name: str  # unique within the scene; a relative path such as "seq-01/frame-000000.color.png"
    image_path: Path
    sequence: str
    time_index: int
    intrinsics: Intrinsics
    split: str = "train"
    gt_c2w: np.ndarray | None = None
    input_c2w: np.ndarray | None = None
    depth_path: Path | None = None

    def __post_init__(self) -> None:
        if self.split not in SPLITS:
            raise ValueError(f"frame {self.name}: split must be one of {SPLITS}, got {self.split!r}")
        for attr in ("gt_c2w", "input_c2w"):
            m = getattr(self, attr)
            if m is not None:
                m = np.asarray(m, dtype=np.float64)
                if m.shape != (4, 4):
                    raise ValueError(f"frame {self.name}: {attr} must be 4x4, got {m.shape}")
                setattr(self, attr, m)


@dataclass
class Scene:
    frames: list[Frame]
    root: Path | None = None
    source_format: str = ""
    # Scale of ground-truth units in metres (1.0 for every format we read; kept explicit so
    # reports can say "m" honestly).
    metres_per_unit: float = 1.0
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        seen: set[str] = set()
        for f in self.frames:
            if f.name in seen:
                raise WsclocError(f"scene has two frames named {f.name!r}")
            seen.add(f.name)

    def split(self, name: str) -> list[Frame]:
        return [f for f in self.frames if f.split == name]

    @property
    def train(self) -> list[Frame]:
        return self.split("train")

    @property
    def test(self) -> list[Frame]:
        return self.split("test")

    def sequences(self, split: str | None = None) -> "OrderedDict[str, list[Frame]]":
        """Frames grouped by sequence, each group sorted by time index."""
        groups: OrderedDict[str, list[Frame]] = OrderedDict()
        for f in self.frames:
            if split is None or f.split == split:
                groups.setdefault(f.sequence, []).append(f)
        for seq in groups.values():
            seq.sort(key=lambda fr: fr.time_index)
        return groups

    @property
    def has_gt(self) -> bool:
        return bool(self.frames) and all(f.gt_c2w is not None for f in self.frames)

    @property
    def has_input_poses(self) -> bool:
        return bool(self.frames) and all(f.input_c2w is not None for f in self.frames)

    def frame(self, name: str) -> Frame:
        for f in self.frames:
            if f.name == name:
                return f
        raise WsclocError(f"no frame named {name!r} in the scene")


def assign_time_indices(frames: Iterable[Frame]) -> None:
    """Set each frame's time index to its position in its sequence, in name order.

    Used by formats without explicit capture order: the frames sharing a folder form a
    sequence, in name order.
    """
    groups: dict[str, list[Frame]] = {}
    for f in frames:
        groups.setdefault(f.sequence, []).append(f)
    for seq in groups.values():
        seq.sort(key=lambda fr: natural_key(fr.name))
        for i, f in enumerate(seq):
            f.time_index = i


def natural_key(s: str):
    """Sort key that orders 'frame2' before 'frame10'."""
    return [int(p) if p.isdigit() else p for p in re.split(r"(\d+)", s)]


def subsample(scene: Scene, every: int) -> Scene:
    """Keep every ``every``-th training frame of each training sequence (the first, then every
    k-th in time order); test frames are never subsampled.

    k = 1, 5, 10 gives the paper's 100 / 20 / 10 % settings.  Kept frames keep their
    original time index, so time codes stay comparable across settings.
    """
    if not isinstance(every, (int, np.integer)) or every < 1:
        raise WsclocError(f"--every must be a positive integer, got {every!r}")
    train_seqs = scene.sequences("train")
    if not train_seqs:
        raise WsclocError("the dataset has no training frames")
    longest = max(len(s) for s in train_seqs.values())
    if every > longest:
        raise WsclocError(
            f"--every {every} is larger than the longest training sequence ({longest} frames); "
            f"choose K <= {longest}"
        )
    kept = {f.name for seq in train_seqs.values() for f in seq[::every]}
    frames = [f for f in scene.frames if f.split == "test" or f.name in kept]
    return replace(scene, frames=frames)
