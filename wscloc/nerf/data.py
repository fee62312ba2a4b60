"""What the trainer trains on, in memory: :class:`TrainingData` (the training frames with their
initial labels, matches and scene points) and :class:`TestView` (a test image with its ground
truth).  ``wscloc.nerf.stage.load_training_data`` builds them from a run directory; tests
build them directly.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import WsclocError
from ..geometry.camera import Intrinsics


@dataclass
class TestView:
    name: str
    image: np.ndarray  # (H, W, 3) uint8
    intrinsics: Intrinsics
    gt_c2w: np.ndarray  # (4, 4)
    histogram: np.ndarray  # (10,)


@dataclass
class TrainingData:
    """What the trainer needs, in the label frame (world units of the initial labels)."""

    names: list[str]
    images: list[np.ndarray]  # (H, W, 3) uint8
    intrinsics: list[Intrinsics]
    init_c2w: np.ndarray  # (F, 4, 4) rigid c2w, initial labels
    histograms: np.ndarray  # (F, 10) int percentages
    sequences: list[str]
    time_indices: list[int]
    keypoints: list[np.ndarray] | None = None  # (Ni, 2) matched SIFT keypoints per frame
    partners: list | None = None  # per frame (frame index (Ni,), pixel (Ni, 2)) of each keypoint's match
    # every verified pair of prepare (adjacent or not): (i, j, pixels in i (M, 2), pixels in j (M, 2))
    match_pairs: list | None = None
    points: np.ndarray | None = None  # (M, 3) scene points for the normalisation
    points_source: str = ""
    gt_c2w: np.ndarray | None = None  # (F, 4, 4) ground truth (evaluation only)
    flags: dict = field(default_factory=dict)  # name -> label flags (passed to the refined labels)
    test: list[TestView] = field(default_factory=list)

    def not_interpolated(self) -> np.ndarray:
        """(F,) bool: frames whose initial label did not come from interpolation, the frames
        every Sim(3) to ground truth is fitted to."""
        return np.array([self.flags.get(n, "given") != "interpolated" for n in self.names])

    def __post_init__(self) -> None:
        n = len(self.names)
        if n < 2:
            raise WsclocError(f"WFT-NeRF needs at least 2 training frames with labels, got {n}")
        for what, v in (("images", self.images), ("intrinsics", self.intrinsics), ("sequences", self.sequences),
                        ("time_indices", self.time_indices)):
            if len(v) != n:
                raise ValueError(f"{len(v)} {what} for {n} frames")
        self.init_c2w = np.asarray(self.init_c2w, dtype=np.float64).reshape(n, 4, 4)
        self.histograms = np.asarray(self.histograms, dtype=np.int64).reshape(n, 10)
        if not np.all(np.isfinite(self.init_c2w)):
            raise WsclocError("initial labels contain non-finite values")
        for name, im, K in zip(self.names, self.images, self.intrinsics):
            if im.shape[:2] != (K.height, K.width):
                raise WsclocError(f"frame {name}: image is {im.shape[1]}x{im.shape[0]} but its intrinsics are "
                                  f"{K.width}x{K.height}")
