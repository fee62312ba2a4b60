"""SfM settings and results: `SfmOptions` with its two presets, `SfmImage` (an input frame),
`SfmStep` and `SfmResult`.

Light on purpose (numpy and the intrinsics dataclass only, no pycolmap or OpenCV), so the
label stage's configuration can hold an `SfmOptions` without loading COLMAP.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from .. import presets
from ..errors import WsclocError
from ..geometry.camera import Intrinsics

FEATURE_SOURCES = ("colmap", "prepare")


@dataclass
class SfmImage:
    """One image given to SfM: ``image`` is its path relative to the image folder (and its
    name inside COLMAP); ``name`` is the frame name poses are returned under."""

    name: str
    image: str
    sequence: str
    time_index: int
    intrinsics: Intrinsics


@dataclass
class SfmOptions:
    """SfM settings.  Each of our steps beyond COLMAP's defaults is a switch, so that it can be
    measured on its own (benchmarks/labels.py); `from_preset` gives the two presets."""

    preset: str = "sparse"  # a label only: which preset these options started from
    features: str = "colmap"  # "colmap": COLMAP's SIFT; "prepare": import prepare's SIFT + matches
    max_num_features: int = 8192
    peak_threshold: float | None = None  # COLMAP SIFT's contrast threshold (None: its default, 1/150)
    # Pairs: all pairs when there are at most this many images, else capture-order pairs plus
    # all pairs among `keyframes` evenly spread frames.
    exhaustive_max_images: int = 80
    keyframes: int = 40
    sequence_pairs: bool = True  # add each frame's next `sequential_overlap` kept frames
    sequential_overlap: int = 5
    guided_matching: bool = False
    # Pairs far apart in capture order (loop closures, other sequences) are where repeated
    # texture produces wrong but "verified" geometry: keep them only if the essential matrix
    # explains them (COLMAP's CALIBRATED configuration) with enough inliers.
    loop_filter: bool = True
    near_window: int = 3  # kept frames apart in one sequence that count as near in time
    loop_min_inliers: int = 30
    loop_require_calibrated: bool = True  # strong = also an essential-matrix (not F / H) geometry
    loop_max_epipolar_px: float = 2.0  # a held-out pair must agree with the model's geometry:
    loop_min_agreement: float = 0.6  # this fraction of its matches within that distance
    loop_restore_untested: bool = False  # also put back held-out pairs with a frame outside the model
    prepare_matches: bool = True  # with features="prepare": import prepare's verified matches
    relaxed: bool = True  # relaxed two-view / initial-pair / registration thresholds (below)
    two_view_min_inliers: int = 12
    init_min_num_inliers: int = 40  # relaxed initial pair, used when COLMAP's thresholds register
    strict_init_min_fraction: float = 0.8  # fewer than this fraction of the frames
    init_min_tri_angle: float = 4.0
    abs_pose_min_num_inliers: int = 15
    abs_pose_min_inlier_ratio: float = 0.15
    min_model_size: int = 3
    two_view_tracks: bool = False  # triangulate points seen by two frames only (off: they add outliers)
    register_leftovers: bool = True
    leftover_abs_pose_min_num_inliers: int = 6  # low: the pose check catches wrong registrations
    leftover_abs_pose_min_inlier_ratio: float = 0.05
    leftover_rounds: int = 3
    merge_models: bool = True
    check_poses: bool = True  # drop registered poses that contradict their verified matches
    pose_min_agreement: float = 0.5  # match-weighted fraction that must fit a frame's pose
    pose_max_spread: float = 10.0  # camera centres farther from the median than this x median distance
    merge_min_inliers: int = 20  # 3D-3D correspondences consistent with one Sim(3)
    merge_max_error: float = 0.05  # inlier distance, relative to the main model's point spread
    # Where the 3D-3D merge fails: anchor on a frame both models registered, the scale from the
    # epipolar fit of the moved frames' matches with other main frames (`anchored_scale`), which
    # must beat any scale this factor away by `merge_min_inliers` matches.
    merge_anchored: bool = True
    merge_scale_band: float = 1.25
    # Frames still left out (or dropped by the pose check): a pose from relative poses
    # (`link.link_poses`).  The rotation comes from the registered frame with the most verified
    # matches (at least `link_rotation_min_inliers`, median parallax `link_min_parallax` deg);
    # the position is where the rays towards the frame from that one and from a second
    # registered frame meet, the second direction fitted under the known rotation to matches
    # of a denser SIFT pass (OpenCV, contrast `link_contrast_threshold`, ratio `link_ratio`)
    # with at least `link_min_inliers` inliers within `link_max_px`.  The rays must meet in
    # front of both frames, within `link_max_gap` of their length, and fix the position (given
    # their directions' uncertainties) to `link_max_uncertainty` of its distance.  Then COLMAP
    # triangulates the frame's matches and registers the frames that follow from them.
    link_leftovers: bool = True
    link_rotation_min_inliers: int = 30
    link_min_inliers: int = 20
    link_contrast_threshold: float = 0.01
    link_ratio: float = 0.9
    link_max_px: float = 1.5
    link_max_uncertainty: float = 0.1  # position uncertainty (1 sigma) / distance from the rotation's frame
    # The rotation's own error (0.3-1.2 deg on the degraded room), carried into each ray's
    # direction uncertainty (`direction_rotation_sensitivity`).
    link_rotation_std: float = 0.5
    link_min_parallax: float = 2.0  # median angle between a match's two viewing rays, degrees
    link_max_gap: float = 0.05
    # Frames whose rotation verified geometry fixes but not their position ("oriented" labels):
    # from a smaller model sharing frames with the main one whose scale nothing fixes, and from
    # the relative-pose step's rotation.  Where both (or several shared frames) give one, they
    # must agree within this many degrees, else the frame gets none.
    orient_unplaced: bool = True
    orient_max_disagreement_deg: float = 3.0
    refine_intrinsics: bool = False
    num_threads: int = -1
    seed: int = 0

    def __post_init__(self) -> None:
        if self.preset not in presets.names("sfm"):
            raise WsclocError(f"SfM preset must be one of {presets.names('sfm')}, got {self.preset!r}")
        if self.features not in FEATURE_SOURCES:
            raise WsclocError(f"SfM features must be one of {FEATURE_SOURCES}, got {self.features!r}")

    @classmethod
    def from_preset(cls, preset: str = "sparse", **overrides) -> "SfmOptions":
        """The options of an SfM preset (``wscloc.presets``, kind ``sfm``) with overrides:
        ``sparse``, every step on; ``colmap-defaults``, COLMAP's defaults (exhaustive matching,
        default thresholds, intrinsics refined, largest model only)."""
        return cls(**{**presets.preset("sfm", preset), **overrides})

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class SfmStep:
    """What one step did: how many images the best model held afterwards and its time."""

    name: str
    registered: int
    seconds: float
    detail: str = ""


@dataclass
class SfmResult:
    poses: dict[str, np.ndarray]  # frame name -> (4, 4) c2w float64, in the SfM frame
    intrinsics: dict[str, Intrinsics]  # frame name -> intrinsics used (refined if asked)
    points_xyz: np.ndarray  # (P, 3) float64
    points_rgb: np.ndarray  # (P, 3) uint8
    points_error: np.ndarray  # (P,) mean reprojection error in pixels
    unregistered: dict[str, str]  # frame name -> reason
    merged: list[str] = field(default_factory=list)  # names whose pose came from a merged model
    linked: list[str] = field(default_factory=list)  # names first posed from relative poses (`link.link_poses`)
    # names without a pose whose rotation is known -> ((3, 3) camera-to-world rotation in the SfM frame, how)
    oriented: dict[str, tuple[np.ndarray, str]] = field(default_factory=dict)
    steps: list[SfmStep] = field(default_factory=list)
    model_sizes: list[int] = field(default_factory=list)  # images per model of the first pass

    @property
    def seconds(self) -> float:
        return float(sum(s.seconds for s in self.steps))
