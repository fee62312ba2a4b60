"""Structure-from-motion on sparse views, through pycolmap (COLMAP 4.x).

`run_sfm` reconstructs the kept training frames of a run and returns their camera-to-world
poses, the sparse points and, for each frame it could not register, the reason as far as
COLMAP's database and model expose it.

Two presets (`SfmOptions.from_preset`), the second a switch per step so each can be measured:

* ``colmap-defaults``: what a user gets from COLMAP out of the box (SIFT extraction,
  exhaustive matching, incremental mapping with default thresholds, intrinsics refined,
  largest model), given our known intrinsics as the camera prior.  The baseline.
* ``sparse`` (default): the same tools set up for few, wide-baseline, degraded views:

  1. pairs: all pairs when the set is small (``exhaustive_max_images``), always each kept
     frame with its next ``sequential_overlap`` kept frames of its sequence;
  2. loop filter: repeated texture produces wrong but "verified" two-view geometry between
     frames far apart in capture order.  Such pairs are held out of the first mapping pass
     unless strong (an essential-matrix geometry with ``loop_min_inliers``); after it, a
     held-out pair goes back only if the model's poses of its two frames fit its matches
     (epipolar check);
  3. relaxed two-view, initial-pair and registration thresholds, intrinsics fixed;
  4. leftovers: a second mapping pass continues from the largest model with more relaxed
     registration thresholds, so frames left out or put in other models are registered;
  5. merging: a smaller model is aligned to the largest with one Sim(3) (LO-RANSAC on 3D-3D
     correspondences from shared frames and verified matches) or, where they share too few
     3D points, anchored on a frame both registered with the scale from a 1-D search over the
     epipolar fit of its frames' matches with other main frames; accepted only if its moved
     frames then fit their verified matches with the main model's frames;
  6. pose check: a registered frame whose verified matches with the other registered
     frames mostly contradict its pose (epipolar check), or whose centre lies far outside
     all others, is a wrong registration and is dropped (reported with the reason);
  7. relative poses: a frame still without a pose (or dropped by the pose check) gets the
     rotation of its essential matrix with its best-matched registered frame and the position
     where the rays towards it from that frame and from a second one meet (the second
     direction fitted under the known rotation to a denser SIFT pass), if those rays fix it
     well enough given their uncertainties; COLMAP then triangulates its matches, registers
     what follows from them and bundle-adjusts, and the pose check runs again on them;
  8. optional (``features="prepare"``): import prepare's own SIFT features and its verified
     adjacent-frame matches instead of extracting COLMAP's.

Frames left without a pose are reported with the reason as far as COLMAP's database and
model show it (`explain_unregistered`).

COLMAP conventions handled here: its pixel centres are at +0.5 (ours at integers, OpenCV),
poses are ``cam_from_world`` (world-to-camera), images are looked up by name, never by id.
"""

from __future__ import annotations

import math
import os
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ._pycolmap import import_pycolmap
from .errors import WsclocError
from .geometry.camera import Intrinsics

PRESETS = ("sparse", "colmap-defaults")
FEATURE_SOURCES = ("colmap", "prepare")

# COLMAP places pixel centres at half-integers; we (OpenCV) at integers.
COLMAP_PIXEL_OFFSET = 0.5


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
    # (`_link_poses`).  The rotation comes from the registered frame with the most verified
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
    refine_intrinsics: bool = False
    num_threads: int = -1
    seed: int = 0

    def __post_init__(self) -> None:
        if self.preset not in PRESETS:
            raise WsclocError(f"SfM preset must be one of {PRESETS}, got {self.preset!r}")
        if self.features not in FEATURE_SOURCES:
            raise WsclocError(f"SfM features must be one of {FEATURE_SOURCES}, got {self.features!r}")

    @classmethod
    def from_preset(cls, preset: str = "sparse", **overrides) -> "SfmOptions":
        """``sparse``: every step on; ``colmap-defaults``: COLMAP's defaults (exhaustive
        matching, default thresholds, intrinsics refined, largest model only)."""
        if preset == "colmap-defaults":
            base = dict(preset=preset, exhaustive_max_images=10**9, sequence_pairs=False, guided_matching=False,
                        loop_filter=False,
                        relaxed=False, two_view_tracks=False, register_leftovers=False, merge_models=False,
                        link_leftovers=False, check_poses=False,
                        refine_intrinsics=True)
        elif preset == "sparse":
            base = dict(preset=preset)
        else:
            raise WsclocError(f"SfM preset must be one of {PRESETS}, got {preset!r}")
        base.update(overrides)
        return cls(**base)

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
    linked: list[str] = field(default_factory=list)  # names first posed from relative poses (`_link_poses`)
    steps: list[SfmStep] = field(default_factory=list)
    model_sizes: list[int] = field(default_factory=list)  # images per model of the first pass

    @property
    def seconds(self) -> float:
        return float(sum(s.seconds for s in self.steps))


# -- small conversions ----------------------------------------------------------------------

def colmap_camera_params(K: Intrinsics) -> tuple[str, list[float]]:
    """COLMAP camera model name and parameters for our intrinsics (pixel offset applied)."""
    fx, fy = K.fx, K.fy
    cx, cy = K.cx + COLMAP_PIXEL_OFFSET, K.cy + COLMAP_PIXEL_OFFSET
    dist = list(K.dist)
    if not dist or not any(abs(d) > 0 for d in dist):
        return "PINHOLE", [fx, fy, cx, cy]
    if len(dist) == 4:
        return "OPENCV", [fx, fy, cx, cy, *dist]
    if len(dist) == 5:
        return "FULL_OPENCV", [fx, fy, cx, cy, *dist[:4], dist[4], 0.0, 0.0, 0.0]
    raise WsclocError(f"distortion with {len(dist)} coefficients is not supported (expected 4 or 5)")


def intrinsics_from_colmap(camera, template: Intrinsics) -> Intrinsics:
    """Our intrinsics from a COLMAP camera that was made from ``template``."""
    p = np.asarray(camera.params, dtype=np.float64)
    fx, fy, cx, cy = p[0], p[1], p[2] - COLMAP_PIXEL_OFFSET, p[3] - COLMAP_PIXEL_OFFSET
    dist = template.dist
    if len(p) > 4:
        dist = tuple(float(x) for x in p[4:4 + len(template.dist)])
    return Intrinsics(int(camera.width), int(camera.height), float(fx), float(fy), float(cx), float(cy), dist)


def c2w_from_cam_from_world(cam_from_world) -> np.ndarray:
    """(4, 4) camera-to-world from a pycolmap Rigid3d (world-to-camera)."""
    m = np.asarray(cam_from_world.matrix(), dtype=np.float64)  # (3, 4)
    R, t = m[:, :3], m[:, 3]
    c2w = np.eye(4)
    c2w[:3, :3] = R.T
    c2w[:3, 3] = -R.T @ t
    return c2w


def sift_descriptors_to_colmap(desc: np.ndarray) -> np.ndarray:
    """OpenCV SIFT float descriptors (N, 128) -> COLMAP's uint8 L1-root normalised form."""
    d = np.abs(np.asarray(desc, dtype=np.float64))
    d = d / np.maximum(d.sum(axis=1, keepdims=True), 1e-12)
    d = np.sqrt(d)  # L1-root: rows now have unit L2 norm
    return np.clip(np.round(512.0 * d), 0, 255).astype(np.uint8)


# -- options -------------------------------------------------------------------------------

def _quiet_colmap() -> None:
    pycolmap = import_pycolmap()

    # COLMAP logs every step at INFO through glog; keep warnings and errors only.
    pycolmap.logging.minloglevel = 1


def _matching_options(opt: SfmOptions):
    pycolmap = import_pycolmap()

    mo = pycolmap.FeatureMatchingOptions()
    mo.num_threads = opt.num_threads
    mo.use_gpu = False
    mo.guided_matching = opt.guided_matching
    return mo


def _verification_options(opt: SfmOptions):
    pycolmap = import_pycolmap()

    vo = pycolmap.TwoViewGeometryOptions()
    vo.ransac.random_seed = opt.seed
    if opt.relaxed:
        vo.min_num_inliers = opt.two_view_min_inliers
    return vo


def _pipeline_options(opt: SfmOptions, leftovers: bool = False, relaxed_init: bool = True):
    """COLMAP's incremental-mapping options for our settings.  ``relaxed_init`` False keeps
    COLMAP's initial-pair thresholds (a wide, well-matched first pair gives a better model;
    the relaxed ones are the fallback when that finds no pair or a small model)."""
    pycolmap = import_pycolmap()

    po = pycolmap.IncrementalPipelineOptions()
    po.num_threads = opt.num_threads
    po.random_seed = opt.seed
    po.mapper.random_seed = opt.seed
    po.triangulation.random_seed = opt.seed
    po.extract_colors = True
    refine = opt.refine_intrinsics
    po.ba_refine_focal_length = refine
    po.ba_refine_principal_point = False
    po.ba_refine_extra_params = refine
    po.mapper.abs_pose_refine_focal_length = refine
    po.mapper.abs_pose_refine_extra_params = refine
    po.triangulation.ignore_two_view_tracks = not opt.two_view_tracks
    if leftovers:
        po.multiple_models = False
        po.mapper.max_reg_trials = 10
    if not opt.relaxed:
        return po
    po.min_num_matches = min(po.min_num_matches, opt.two_view_min_inliers)
    po.min_model_size = opt.min_model_size
    if relaxed_init:
        po.mapper.init_min_num_inliers = opt.init_min_num_inliers
        po.mapper.init_min_tri_angle = opt.init_min_tri_angle
        po.mapper.init_max_forward_motion = 0.99  # walking sequences move mostly forward
        po.mapper.init_max_reg_trials = 4
    po.mapper.abs_pose_min_num_inliers = opt.abs_pose_min_num_inliers
    po.mapper.abs_pose_min_inlier_ratio = opt.abs_pose_min_inlier_ratio
    po.mapper.max_reg_trials = 10 if leftovers else 5
    if leftovers:
        po.mapper.abs_pose_min_num_inliers = opt.leftover_abs_pose_min_num_inliers
        po.mapper.abs_pose_min_inlier_ratio = opt.leftover_abs_pose_min_inlier_ratio
    return po


# -- database ------------------------------------------------------------------------------

def _group_by_camera(images: list[SfmImage]) -> list[tuple[Intrinsics, list[SfmImage]]]:
    groups: dict[Intrinsics, list[SfmImage]] = {}
    for im in images:
        groups.setdefault(im.intrinsics, []).append(im)
    return list(groups.items())


def _check_images(images: list[SfmImage], image_dir: Path) -> None:
    from .io import image_size

    seen: set[str] = set()
    for im in images:
        if im.name in seen:
            raise WsclocError(f"two SfM images named {im.name!r}")
        seen.add(im.name)
        w, h = image_size(image_dir / im.image)
        if (w, h) != (im.intrinsics.width, im.intrinsics.height):
            raise WsclocError(
                f"{image_dir / im.image}: image is {w} x {h} but its intrinsics say "
                f"{im.intrinsics.width} x {im.intrinsics.height}"
            )


def _create_database(db_path: Path, images: list[SfmImage], image_dir: Path, opt: SfmOptions,
                     features: dict | None) -> None:
    """Cameras (one per distinct intrinsics), images, and their features."""
    pycolmap = import_pycolmap()

    pycolmap.Database.open(str(db_path)).close()
    for K, group in _group_by_camera(images):
        model, params = colmap_camera_params(K)
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = model
        reader.camera_params = ",".join(f"{p:.12g}" for p in params)
        names = [im.image for im in group]
        if opt.features == "colmap":
            eo = pycolmap.FeatureExtractionOptions()
            eo.num_threads = opt.num_threads
            eo.use_gpu = False
            eo.sift.max_num_features = opt.max_num_features
            if opt.peak_threshold is not None:
                eo.sift.peak_threshold = opt.peak_threshold
            pycolmap.extract_features(
                str(db_path), str(image_dir), image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                reader_options=reader, extraction_options=eo, device=pycolmap.Device.cpu,
            )
        else:
            pycolmap.import_images(str(db_path), str(image_dir), camera_mode=pycolmap.CameraMode.SINGLE,
                                   image_names=names, options=reader)
    if opt.features == "prepare":
        _import_features(db_path, images, features)
    db = pycolmap.Database.open(str(db_path))
    try:
        missing = [im.image for im in images if db.read_image_with_name(im.image) is None]
    finally:
        db.close()
    if missing:
        raise WsclocError(f"COLMAP could not read {len(missing)} image(s): {', '.join(missing[:5])}")


def _import_features(db_path: Path, images: list[SfmImage], features: dict | None) -> None:
    """Write prepare's keypoints (N, 2) and SIFT descriptors (N, 128) into the database."""
    pycolmap = import_pycolmap()

    if features is None:
        raise WsclocError("features='prepare' needs prepare's features (RUN/prepare/features.npz)")
    db = pycolmap.Database.open(str(db_path))
    try:
        for im in images:
            if im.name not in features:
                raise WsclocError(f"prepare's features have no entry for frame {im.name!r}; rerun `wscloc prepare`")
            kp, desc = features[im.name]
            kp = np.asarray(kp, dtype=np.float32).reshape(-1, 2) + COLMAP_PIXEL_OFFSET
            # COLMAP keypoints (x, y, a11, a12, a21, a22): an isotropic unit-scale frame.
            kp6 = np.zeros((len(kp), 6), dtype=np.float32)
            kp6[:, :2] = kp
            kp6[:, 2] = 1.0
            kp6[:, 5] = 1.0
            image_id = db.read_image_with_name(im.image).image_id
            db.write_keypoints(image_id, kp6)
            db.write_descriptors(
                image_id,
                pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.SIFT, sift_descriptors_to_colmap(desc)),
            )
    finally:
        db.close()


def _pairs(images: list[SfmImage], opt: SfmOptions) -> list[tuple[str, str]]:
    """Image pairs to match (COLMAP names).

    At most ``exhaustive_max_images`` images: all pairs.  More: each frame with its next
    ``sequential_overlap`` kept frames of its sequence, plus all pairs among keyframes (every
    k-th frame of each sequence, about ``keyframes`` in all), which link the sequences and
    close loops without matching every pair."""
    by_seq: dict[str, list[SfmImage]] = {}
    for im in images:
        by_seq.setdefault(im.sequence, []).append(im)
    seqs = [sorted(seq, key=lambda im: im.time_index) for seq in by_seq.values()]
    pairs: set[tuple[str, str]] = set()

    def add_all(names: list[str]) -> None:
        pairs.update((a, b) for i, a in enumerate(names) for b in names[i + 1:])

    if len(images) <= opt.exhaustive_max_images or not opt.sequence_pairs:
        add_all([im.image for im in images])
    else:
        stride = math.ceil(len(images) / max(opt.keyframes, 1))
        add_all([im.image for seq in seqs for im in seq[::stride]])
    if opt.sequence_pairs:
        for seq in seqs:
            for i, a in enumerate(seq):
                for b in seq[i + 1:i + 1 + opt.sequential_overlap]:
                    pairs.add((a.image, b.image))
    # One order per pair, whichever came first.
    unique: dict[frozenset, tuple[str, str]] = {}
    for a, b in sorted(pairs):
        unique.setdefault(frozenset((a, b)), (a, b))
    return sorted(unique.values())


def _match(db_path: Path, work: Path, pairs: list[tuple[str, str]], opt: SfmOptions) -> None:
    pycolmap = import_pycolmap()

    pairs_txt = work / "pairs.txt"
    pairs_txt.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    po = pycolmap.ImportedPairingOptions()
    po.match_list_path = str(pairs_txt)
    pycolmap.match_image_pairs(
        str(db_path), matching_options=_matching_options(opt), pairing_options=po,
        verification_options=_verification_options(opt), device=pycolmap.Device.cpu,
    )


def _capture_order(images: list[SfmImage]) -> dict[str, tuple[str, int]]:
    """COLMAP image name -> (sequence, position among the kept frames of that sequence)."""
    by_seq: dict[str, list[SfmImage]] = {}
    for im in images:
        by_seq.setdefault(im.sequence, []).append(im)
    order: dict[str, tuple[str, int]] = {}
    for seq, ims in by_seq.items():
        for k, im in enumerate(sorted(ims, key=lambda im: im.time_index)):
            order[im.image] = (seq, k)
    return order


def _hold_out_far_pairs(db_path: Path, images: list[SfmImage], opt: SfmOptions) -> dict:
    """Take the verified geometry of pairs far apart in capture order out of the database,
    unless it is a calibrated (essential-matrix) geometry with at least ``loop_min_inliers``
    inliers.  Returns {(name_a, name_b): TwoViewGeometry} of the pairs held out, for
    `_restore_far_pairs` to check against the model and put back."""
    pycolmap = import_pycolmap()

    order = _capture_order(images)
    calibrated = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
    held: dict[tuple[str, str], object] = {}
    db = pycolmap.Database.open(str(db_path))
    try:
        names = {img.image_id: img.name for img in db.read_all_images()}
        pair_ids, geoms = db.read_two_view_geometries()
        for pid, g in zip(pair_ids, geoms):
            a, b = pycolmap.pair_id_to_image_pair(pid)
            (sa, ka), (sb, kb) = order[names[a]], order[names[b]]
            if not len(g.inlier_matches):
                continue
            if sa == sb and abs(ka - kb) <= opt.near_window:
                continue
            if len(g.inlier_matches) >= opt.loop_min_inliers and (
                    g.config == calibrated or not opt.loop_require_calibrated):
                continue
            held[(names[a], names[b])] = g
            db.delete_inlier_matches(a, b)
    finally:
        db.close()
    return held


def _restore_far_pairs(db_path: Path, held: dict, rec, opt: SfmOptions) -> tuple[int, int]:
    """Put held-out pairs back where the model does not contradict them.

    A pair of two frames registered in ``rec`` goes back only if at least
    ``loop_min_agreement`` of its inlier matches lie within ``loop_max_epipolar_px`` (Sampson
    distance) of the epipolar geometry of the model's two poses; a pair with a frame outside
    the model stays out unless ``loop_restore_untested`` (weak far-apart pairs are what
    repeated texture fakes).  Returns (restored, rejected)."""
    pycolmap = import_pycolmap()

    from .features import fundamental_from_poses, sampson_distances

    posed = {img.name: img for img in rec.images.values() if img.has_pose}
    restored = rejected = 0
    db = pycolmap.Database.open(str(db_path))
    try:
        for (na, nb), g in held.items():
            ia, ib = db.read_image_with_name(na).image_id, db.read_image_with_name(nb).image_id
            if na not in posed or nb not in posed:
                if opt.loop_restore_untested:
                    db.update_two_view_geometry(ia, ib, g)
                    restored += 1
                continue
            inl = np.asarray(g.inlier_matches, dtype=np.int64).reshape(-1, 2)
            # Everything in COLMAP's pixel convention: its keypoints with its calibration.
            ka = db.read_keypoints(ia)[inl[:, 0], :2].astype(np.float64)
            kb = db.read_keypoints(ib)[inl[:, 1], :2].astype(np.float64)
            img_a, img_b = posed[na], posed[nb]
            F = fundamental_from_poses(
                np.asarray(img_a.camera.calibration_matrix()), c2w_from_cam_from_world(img_a.cam_from_world()),
                np.asarray(img_b.camera.calibration_matrix()), c2w_from_cam_from_world(img_b.cam_from_world()),
            )
            agree = float(np.mean(sampson_distances(F, ka, kb) < opt.loop_max_epipolar_px))
            if agree < opt.loop_min_agreement:
                rejected += 1
                continue
            if db.exists_two_view_geometry(ia, ib):  # held out = emptied, not deleted
                db.update_two_view_geometry(ia, ib, g)
            else:
                db.write_two_view_geometry(ia, ib, g)
            restored += 1
    finally:
        db.close()
    return restored, rejected


def _import_prepare_matches(db_path: Path, images: list[SfmImage], matches: dict | None,
                            opt: SfmOptions) -> int:
    """Add prepare's verified adjacent-frame matches to the pairs COLMAP found too weak or
    missed: a pair whose COLMAP verification has fewer inliers than prepare's gets
    prepare's matches as its inliers (re-verified by COLMAP's two-view estimator).
    Returns how many pairs were replaced."""
    pycolmap = import_pycolmap()

    if not matches:
        return 0
    by_name = {im.name: im for im in images}
    db = pycolmap.Database.open(str(db_path))
    replaced = 0
    try:
        ids = {im.name: db.read_image_with_name(im.image).image_id for im in images}
        cams = {c.camera_id: c for c in db.read_all_cameras()}
        for (na, nb), m in matches.items():
            if na not in by_name or nb not in by_name or len(m) < opt.two_view_min_inliers:
                continue
            ia, ib = ids[na], ids[nb]
            existing = db.read_two_view_geometry(ia, ib) if db.exists_two_view_geometry(ia, ib) else None
            n_existing = 0 if existing is None else len(existing.inlier_matches)
            if n_existing >= len(m):
                continue
            kpa = db.read_keypoints(ia)[:, :2].astype(np.float64)
            kpb = db.read_keypoints(ib)[:, :2].astype(np.float64)
            m = np.asarray(m, dtype=np.int64)
            cam_a = cams[db.read_image_with_name(by_name[na].image).camera_id]
            cam_b = cams[db.read_image_with_name(by_name[nb].image).camera_id]
            vo = _verification_options(opt)
            geom = pycolmap.estimate_calibrated_two_view_geometry(
                cam_a, kpa, cam_b, kpb, matches=m.astype(np.uint32), options=vo
            )
            if len(geom.inlier_matches) <= n_existing:
                continue
            if db.exists_matches(ia, ib):
                db.delete_matches(ia, ib)
            if existing is not None:
                db.delete_two_view_geometry(ia, ib)
            db.write_matches(ia, ib, m.astype(np.uint32))
            db.write_two_view_geometry(ia, ib, geom)
            replaced += 1
    finally:
        db.close()
    return replaced


# -- mapping -------------------------------------------------------------------------------

def _map(db_path: Path, image_dir: Path, out: Path, po, input_path: Path | None = None) -> list:
    """Run incremental mapping; models sorted by registered images, largest first."""
    pycolmap = import_pycolmap()

    out.mkdir(parents=True, exist_ok=True)
    recs = pycolmap.incremental_mapping(
        str(db_path), str(image_dir), str(out), options=po,
        input_path=str(input_path) if input_path is not None else "",
    )
    return sorted(recs.values(), key=lambda r: r.num_reg_images(), reverse=True)


def _registered_names(rec) -> set[str]:
    return {img.name for img in rec.images.values() if img.has_pose}


def _c2w_by_image_name(rec) -> dict[str, np.ndarray]:
    return {img.name: c2w_from_cam_from_world(img.cam_from_world()) for img in rec.images.values() if img.has_pose}


def _point_lookup(rec) -> dict[str, dict[int, tuple[int, np.ndarray]]]:
    """image name -> {keypoint index: (point3D id, xyz)} for the registered images of rec."""
    pts = rec.points3D
    out: dict[str, dict[int, tuple[int, np.ndarray]]] = {}
    for img in rec.images.values():
        if not img.has_pose:
            continue
        table = {}
        for k, p2 in enumerate(img.points2D):
            if p2.has_point3D():
                table[k] = (int(p2.point3D_id), np.asarray(pts[p2.point3D_id].xyz, dtype=np.float64))
        out[img.name] = table
    return out


def _verified_matches(db_path: Path) -> dict[tuple[str, str], np.ndarray]:
    """(image name a, image name b) -> (M, 2) inlier keypoint pairs, both orders present."""
    pycolmap = import_pycolmap()

    db = pycolmap.Database.open(str(db_path))
    try:
        names = {img.image_id: img.name for img in db.read_all_images()}
        pair_ids, geoms = db.read_two_view_geometries()
    finally:
        db.close()
    out: dict[tuple[str, str], np.ndarray] = {}
    for pid, g in zip(pair_ids, geoms):
        a, b = pycolmap.pair_id_to_image_pair(pid)
        inl = np.asarray(g.inlier_matches, dtype=np.int64).reshape(-1, 2)
        if len(inl):
            out[(names[a], names[b])] = inl
            out[(names[b], names[a])] = inl[:, ::-1]
    return out


def _merge(main_rec, others: list, verified: dict[tuple[str, str], np.ndarray], opt: SfmOptions,
           display: dict[str, str] | None = None) -> tuple[dict[str, np.ndarray], np.ndarray, list[str], dict[str, str]]:
    """Bring smaller models into the main model's frame and take their extra poses.

    First one Sim(3) from 3D-3D correspondences (frames both registered: same keypoint, a 3D
    point in each; verified matches between a frame of one and a frame of the other), fitted
    with LO-RANSAC and accepted only with enough inliers.  Where the models share too few 3D
    points, a merge anchored on a frame both registered (`_merge_anchored`).  Either way the
    moved frames must then fit their verified matches with the main model's frames.
    Returns (image name -> c2w in the main frame, points (Q, 3), one note per smaller model
    with new frames, {image name: why its model was not merged}); ``display`` maps image names
    to the names used in those messages."""
    pycolmap = import_pycolmap()

    target = _point_lookup(main_rec)
    main_xyz = np.array([p.xyz for p in main_rec.points3D.values()], dtype=np.float64).reshape(-1, 3)
    if len(main_xyz) < 4:
        return {}, np.zeros((0, 3)), [], {}
    # Inlier threshold relative to the scene's size in the main model's units.
    spread = float(np.median(np.linalg.norm(main_xyz - np.median(main_xyz, 0), axis=1)))
    max_error = opt.merge_max_error * spread
    known = set(target)
    added: dict[str, np.ndarray] = {}
    merged_pts: list[np.ndarray] = []
    notes: list[str] = []
    not_merged: dict[str, str] = {}
    for rec in others:
        source = _point_lookup(rec)
        new = sorted(set(source) - known)
        if not new:
            continue
        pairs: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        for name_src, table_src in source.items():
            for name_tgt, table_tgt in target.items():
                if name_src == name_tgt:
                    kk = [(k, k) for k in table_src if k in table_tgt]
                else:
                    m = verified.get((name_src, name_tgt))
                    if m is None:
                        continue
                    kk = [(int(a), int(b)) for a, b in m if int(a) in table_src and int(b) in table_tgt]
                for ks, kt in kk:
                    ps, pt = table_src[ks], table_tgt[kt]
                    pairs[(ps[0], pt[0])] = (ps[1], pt[1])
        sim = None
        why_3d = f"{len(pairs)} 3D-3D correspondence(s), need {opt.merge_min_inliers}"
        if len(pairs) >= opt.merge_min_inliers:
            src = np.array([v[0] for v in pairs.values()])
            tgt = np.array([v[1] for v in pairs.values()])
            ro = pycolmap.RANSACOptions()
            ro.max_error = max_error
            ro.random_seed = opt.seed
            found = pycolmap.estimate_sim3d_robust(src, tgt, ro)
            if found is not None:
                M = np.asarray(found["tgt_from_src"].matrix(), dtype=np.float64)  # (3, 4) = [sR | t]
                resid = np.linalg.norm(src @ M[:, :3].T + M[:, 3] - tgt, axis=1)
                inliers = int((resid < max_error).sum())
                why_3d = f"{inliers} of {len(src)} 3D-3D correspondences fit one Sim(3), need {opt.merge_min_inliers}"
                if inliers >= opt.merge_min_inliers and inliers >= 0.3 * len(src):
                    scale = float(np.cbrt(np.linalg.det(M[:, :3])))
                    sim = (scale, M[:, :3] / scale, M[:, 3])
                    how = f"3D-3D Sim(3), {inliers} inliers"
        src_c2w = _c2w_by_image_name(rec)
        if sim is not None:
            moved = {n: _sim3_pose(c2w, *sim) for n, c2w in src_c2w.items()}
            # Repeated texture can make a consistent but wrong set of 3D-3D correspondences: the
            # moved frames must also agree epipolarly with the main model's frames they match.
            if not _merge_agrees(rec, moved, new, main_rec, verified, opt):
                sim, why_3d = None, why_3d + ", but its moved frames contradict their verified matches"
        if sim is None and opt.merge_anchored:
            sim, how, why_anchor = _merge_anchored(rec, new, main_rec, verified, opt, spread, display)
            if sim is not None:
                moved = {n: _sim3_pose(c2w, *sim) for n, c2w in src_c2w.items()}
                if not _merge_agrees(rec, moved, new, main_rec, verified, opt):
                    sim, why_anchor = None, how + ", but its moved frames contradict their verified matches"
            why_3d += f"; anchored merge: {why_anchor}"
        if sim is None:
            notes.append(f"a model of {len(src_c2w)} frames not merged ({why_3d})")
            for n in new:
                not_merged.setdefault(n, f"it is in {notes[-1]}")
            continue
        notes.append(f"a model of {len(src_c2w)} frames merged ({how}): {len(new)} poses")
        added.update({n: moved[n] for n in new})
        for n in new:
            not_merged.pop(n, None)
        known |= set(new)
        s_, R_, t_ = sim
        xyz = np.array([p.xyz for p in rec.points3D.values()], dtype=np.float64).reshape(-1, 3)
        merged_pts.append(s_ * xyz @ R_.T + t_)
    return added, (np.concatenate(merged_pts) if merged_pts else np.zeros((0, 3))), notes, not_merged


def _sim3_pose(c2w: np.ndarray, s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """A c2w pose moved through the similarity x -> s R x + t (numpy, float64)."""
    from .geometry.align import align_poses_sim3

    return np.asarray(align_poses_sim3(np.asarray(c2w, np.float64), np.float64(s), np.asarray(R, np.float64),
                                       np.asarray(t, np.float64)), dtype=np.float64)


def anchored_sim3(src_anchor: np.ndarray, main_anchor: np.ndarray, s: float) -> tuple[float, np.ndarray, np.ndarray]:
    """The similarity x_main = s R x_src + t that puts a frame registered in both models (its
    c2w ``src_anchor`` in the source model, ``main_anchor`` in the main one) exactly onto its
    main pose, for the scale s: the shared frame fixes rotation and translation, not scale."""
    R = main_anchor[:3, :3] @ src_anchor[:3, :3].T
    return float(s), R, main_anchor[:3, 3] - s * R @ src_anchor[:3, 3]


def anchored_scale(src_anchor: np.ndarray, main_anchor: np.ndarray, evidence: list, max_px: float, s0: float = 1.0,
                   span: float = 100.0, band: float = 1.25) -> tuple[float, int, int]:
    """1-D search for the scale of a merge anchored on one shared frame.

    evidence: (K_src, c2w_src, xy_src, K_main, c2w_main, xy_main) per verified pair between a
    frame of the source model (its c2w in that model) and a main-model frame that is not the
    anchor (a pair with the anchor itself fits at every scale), xy (M, 2) matched pixels.
    For each scale on a log grid over [s0 / span, s0 * span] the source frame is moved with
    `anchored_sim3` and its matches are scored against the epipolar geometry of the two poses
    (Sampson distance below ``max_px``); the best scale is refined on a finer grid.
    Returns (scale, support: matches that fit at it, rival: the most that fit at any scale
    more than a factor ``band`` away).  Support well above rival is what fixes the scale;
    a flat profile (scale unobservable) or a second peak (repeated texture) does not."""
    from .features import fundamental_from_poses, sampson_distances

    ev = [e for e in evidence if len(e[2])]

    def profile(scales: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        count = np.zeros(len(scales))
        score = np.zeros(len(scales))
        for i, s in enumerate(scales):
            sim = anchored_sim3(src_anchor, main_anchor, s)
            for K_s, c2w_s, xy_s, K_m, c2w_m, xy_m in ev:
                d = sampson_distances(fundamental_from_poses(K_s, _sim3_pose(c2w_s, *sim), K_m, c2w_m), xy_s, xy_m)
                count[i] += np.sum(d < max_px)
                score[i] += np.sum(np.clip(1.0 - (d / max_px) ** 2, 0.0, None))  # peaks where residuals are least
        return count, score

    step = math.log(1.02)
    coarse = s0 * np.exp(np.arange(-math.log(span), math.log(span) + step, step))
    count, score = profile(coarse)
    if not ev or count.max() == 0:
        return float(s0), 0, 0
    k = int(np.argmax(score))
    fine = coarse[k] * np.exp(np.linspace(-step, step, 21))
    f_count, f_score = profile(fine)
    j = int(np.argmax(f_score))
    best = float(fine[j])
    far = np.abs(np.log(coarse / best)) > math.log(band)
    rival = int(count[far].max()) if far.any() else 0
    return best, int(f_count[j]), rival


def _merge_anchored(rec, new: list[str], main_rec, verified: dict, opt: SfmOptions, spread: float,
                    display: dict[str, str] | None = None):
    """Merge ``rec`` on a frame registered in both models (`anchored_sim3`), the scale from
    `anchored_scale` over the verified matches of its new frames with the other main frames.

    Accepted only if the scale is supported by at least ``merge_min_inliers`` matches more
    than any scale a factor ``merge_scale_band`` away, and every other shared frame lands
    within ``merge_max_error`` (relative to the scene's spread) of its main pose.  Returns
    (s, R, t) or None, what was done, and why not (empty when accepted)."""
    def show(n: str) -> str:
        return (display or {}).get(n, n)

    main_imgs = {img.name: img for img in main_rec.images.values() if img.has_pose}
    src_imgs = {img.name: img for img in rec.images.values() if img.has_pose}
    main_c2w, src_c2w = _c2w_by_image_name(main_rec), _c2w_by_image_name(rec)
    shared = sorted(set(src_c2w) & set(main_c2w))
    if not shared:
        return None, "", "it shares no frame with the main model"
    src_xyz = np.array([p.xyz for p in rec.points3D.values()], dtype=np.float64).reshape(-1, 3)
    src_spread = float(np.median(np.linalg.norm(src_xyz - np.median(src_xyz, 0), axis=1))) if len(src_xyz) else 0.0
    s0 = spread / src_spread if src_spread > 0 else 1.0  # a starting guess; the search spans 1e4 around it
    best = None
    for anchor in shared:
        evidence = []
        for n in new + [x for x in shared if x != anchor]:
            for m_name, m_img in main_imgs.items():
                m = verified.get((n, m_name))
                if m_name == anchor or m is None or (n == m_name):
                    continue
                s_img = src_imgs[n]
                xy_s = np.array([s_img.points2D[int(k)].xy for k in m[:, 0]], dtype=np.float64).reshape(-1, 2)
                xy_m = np.array([m_img.points2D[int(k)].xy for k in m[:, 1]], dtype=np.float64).reshape(-1, 2)
                evidence.append((np.asarray(s_img.camera.calibration_matrix()), src_c2w[n], xy_s,
                                 np.asarray(m_img.camera.calibration_matrix()), main_c2w[m_name], xy_m))
        s, support, rival = anchored_scale(src_c2w[anchor], main_c2w[anchor], evidence, opt.loop_max_epipolar_px,
                                           s0=s0, band=opt.merge_scale_band)
        n_matches = sum(len(e[2]) for e in evidence)
        if best is None or support - rival > best[2] - best[3]:
            best = (anchor, s, support, rival, n_matches, len(evidence))
    anchor, s, support, rival, n_matches, n_pairs = best
    what = f"anchored on shared frame {show(anchor)}, scale fixed by {support} of {n_matches} matches"
    if support - rival < opt.merge_min_inliers:
        listed = ", ".join(show(n) for n in shared)
        if n_pairs == 0:
            why = (f"it shares {listed} with the main model, but none of its frames has a verified match with "
                   f"another main-model frame, so nothing fixes its scale")
        else:
            why = (f"it shares {listed} with the main model, but its scale is not fixed: the best scale fits "
                   f"{support} of the {n_matches} verified matches with other main-model frames, a scale "
                   f"{opt.merge_scale_band:g}x away or more {rival} (need a margin of {opt.merge_min_inliers})")
        return None, what, why
    sim = anchored_sim3(src_c2w[anchor], main_c2w[anchor], s)
    for n in shared:
        off = float(np.linalg.norm(_sim3_pose(src_c2w[n], *sim)[:3, 3] - main_c2w[n][:3, 3]))
        if off > opt.merge_max_error * spread:
            return None, what, (f"anchored on {show(anchor)}, shared frame {show(n)} lands {off / spread:.2f} "
                                f"scene spreads from its main pose")
    return sim, what, ""


# -- leftover frames posed from relative poses ---------------------------------------------

def _rays(y: np.ndarray) -> np.ndarray:
    """(M, 3) viewing rays (x, y, 1) of normalised image points y (M, 2)."""
    y = np.asarray(y, np.float64).reshape(-1, 2)
    return np.concatenate([y, np.ones((len(y), 1))], 1)


def translation_given_rotation(R: np.ndarray, y_a: np.ndarray, y_b: np.ndarray, max_err: float,
                               iterations: int = 500, seed: int = 0) -> tuple[np.ndarray | None, np.ndarray, float]:
    """Unit direction t of x_b = R x_a + t (camera a to camera b) when the rotation R is known.

    y_a, y_b: (M, 2) matched undistorted normalised image points.  Each match constrains t
    linearly, t . ((R y_a) x y_b) = 0, so two matches give a hypothesis: 2-point RANSAC on
    the Sampson error of E = [t]x R (normalised units, ``max_err`` = pixels / focal), the
    inliers refined by least squares, the sign chosen to put them in front of both cameras.
    Returns (t (3,) or None, inlier mask (M,), the standard deviation of t's direction in
    radians, from the inliers' residuals (first order; inf when they leave it free))."""
    from .geometry import hat

    M = len(y_a)
    none = (None, np.zeros(M, dtype=bool), math.inf)
    if M < 2:
        return none
    ya, yb = _rays(y_a), _rays(y_b)
    ra = ya @ np.asarray(R, np.float64).T  # R y_a
    W = np.cross(ra, yb)  # row i . t = 0 for match i

    def sampson_scale(t: np.ndarray) -> np.ndarray:  # Sampson error = |W t| / this
        E = np.asarray(hat(t)) @ R
        Ea, Eb = ya @ E.T, yb @ E
        return np.sqrt(np.maximum(Ea[:, 0] ** 2 + Ea[:, 1] ** 2 + Eb[:, 0] ** 2 + Eb[:, 1] ** 2, 1e-300))

    def errors(t: np.ndarray) -> np.ndarray:
        return np.abs(W @ t) / sampson_scale(t)

    rng = np.random.default_rng(seed)
    best = None
    for _ in range(iterations):
        i, j = rng.choice(M, 2, replace=False)
        t = np.cross(W[i], W[j])
        norm = np.linalg.norm(t)
        if norm < 1e-12:
            continue
        inl = errors(t / norm) < max_err
        if best is None or inl.sum() > best.sum():
            best, t_best = inl, t / norm
    if best is None or best.sum() < 2:
        return none
    t = t_best
    for _ in range(4):  # least squares on the inliers' Sampson errors (reweighted), then their set again
        t = np.linalg.svd(W[best] / sampson_scale(t)[best, None])[2][-1]
        inl = errors(t) < max_err
        if inl.sum() < 2:
            break
        best = inl
    # Depths (s_a, s_b) with s_b y_b = s_a R y_a + t: most inliers must have both positive.
    A = np.stack([ra[best], -yb[best]], 2)  # (K, 3, 2)
    depth = np.array([np.linalg.lstsq(a, -t, rcond=None)[0] for a in A])
    front = np.sum((depth[:, 0] > 0) & (depth[:, 1] > 0))
    behind = np.sum((depth[:, 0] < 0) & (depth[:, 1] < 0))
    # Covariance of t on its unit sphere: Sampson residuals r = W t / scale, noise from their spread.
    J = W[best] / sampson_scale(t)[best, None]
    k = int(best.sum())
    sigma2 = float(np.sum((J @ t) ** 2)) / max(k - 2, 1)
    basis = np.linalg.svd(np.eye(3) - np.outer(t, t))[0][:, :2]  # the tangent plane at t
    info = basis.T @ J.T @ J @ basis
    ev = np.linalg.eigvalsh(info)
    std = math.sqrt(sigma2 / ev[0]) if ev[0] > 0 else math.inf
    return (-t if behind > front else t), best, std


def direction_rotation_sensitivity(R: np.ndarray, y_a: np.ndarray, y_b: np.ndarray, t: np.ndarray,
                                   rotation_std_deg: float) -> float:
    """How far (radians, root sum of squares over the three axes) the direction t fitted under a
    fixed rotation R (`translation_given_rotation`, on its inliers y_a, y_b) turns when R is
    off by ``rotation_std_deg`` about each axis: at low parallax a small rotation error moves
    the fitted translation a lot."""
    from .geometry.lie import so3_exp

    ya, yb = _rays(y_a), _rays(y_b)
    total = 0.0
    for axis in np.eye(3):
        R2 = np.asarray(so3_exp(math.radians(rotation_std_deg) * axis), np.float64) @ R
        W = np.cross(ya @ R2.T, yb)
        W = W / np.maximum(np.linalg.norm(W, axis=1, keepdims=True), 1e-300)
        t2 = np.linalg.svd(W)[2][-1]
        total += math.acos(min(1.0, abs(float(np.dot(t2, t))))) ** 2
    return math.sqrt(total)


def parallax_deg(R: np.ndarray, y_a: np.ndarray, y_b: np.ndarray) -> float:
    """Median angle (degrees) between the two viewing rays of matched normalised points
    y_a, y_b (M, 2) of cameras related by x_b = R x_a + t; 0 for none."""
    if len(y_a) == 0:
        return 0.0
    ra, rb = _rays(y_a) @ np.asarray(R, np.float64).T, _rays(y_b)
    cos = np.sum(ra * rb, 1) / np.linalg.norm(ra, axis=1) / np.linalg.norm(rb, axis=1)
    return float(np.degrees(np.median(np.arccos(np.clip(cos, -1.0, 1.0)))))


def closest_point_to_rays(origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The point nearest (least squares) to the rays o_i + s d_i, (K >= 2, not all parallel).
    Returns (point (3,), s_i of the foot of the point on each ray (K,), distance of the point
    from each ray (K,))."""
    o = np.asarray(origins, np.float64)
    d = np.asarray(directions, np.float64)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    P = np.eye(3)[None] - d[:, :, None] * d[:, None, :]  # projectors onto each ray's normal plane
    x = np.linalg.solve(P.sum(0), np.einsum("kij,kj->i", P, o))
    along = np.sum((x - o) * d, 1)
    gap = np.linalg.norm(x - (o + along[:, None] * d), axis=1)
    return x, along, gap


def _link_poses(db_path: Path, image_dir: Path, rec, images: list[SfmImage], missing: list[str],
                verified: dict[tuple[str, str], np.ndarray], opt: SfmOptions, dense: dict,
                display: dict[str, str] | None = None) -> tuple[dict[str, tuple[np.ndarray, str]], dict[str, str]]:
    """Poses for frames ``missing`` from ``rec`` (left out by COLMAP, or dropped by the pose
    check; see ``SfmOptions.link_leftovers``), from relative poses to its registered frames.

    A frame's rotation is the essential matrix's, fitted to its verified matches with the
    registered frame it matches best; its position the point where the ray towards it from
    that frame meets a ray from a second registered frame, that direction fitted under the
    known rotation (`translation_given_rotation`) to matches of a denser SIFT pass.
    ``dense`` caches that pass's keypoints per image name.  Returns ({image name: (c2w,
    how)}, {image name: why not})."""
    import cv2

    from .features import SiftConfig, create_sift, extract_sift, match_descriptors
    from .geometry import pixels_to_normalised
    from .io import read_image

    pycolmap = import_pycolmap()

    def show(n: str) -> str:
        return (display or {}).get(n, n)

    by_image = {im.image: im for im in images}
    reg = _c2w_by_image_name(rec)
    cams = {img.name: intrinsics_from_colmap(img.camera, by_image[img.name].intrinsics)
            for img in rec.images.values() if img.has_pose and img.name in by_image}
    # Plain OpenCV upscaling: the precise variant found about 40 % fewer of these matches here.
    detector = create_sift(SiftConfig(max_keypoints=0, contrast_threshold=opt.link_contrast_threshold,
                                      precise_upscale=False))

    def keypoints(name: str):
        if name not in dense:
            dense[name] = extract_sift(read_image(image_dir / name), detector=detector)
        return dense[name]

    db = pycolmap.Database.open(str(db_path))
    try:
        colmap_xy = {}
        for n in set(missing) | set(reg):
            img = db.read_image_with_name(n)
            colmap_xy[n] = np.asarray(db.read_keypoints(img.image_id), np.float64)[:, :2] - COLMAP_PIXEL_OFFSET
    finally:
        db.close()
    linked: dict[str, tuple[np.ndarray, str]] = {}
    why: dict[str, str] = {}
    for n in missing:
        K_n = by_image[n].intrinsics
        partners = sorted(((len(verified[(n, m)]), m) for m in reg if (n, m) in verified), reverse=True)
        partners = [(c, m) for c, m in partners if c >= opt.link_rotation_min_inliers]
        if not partners:
            why[n] = (f"no registered frame to take its rotation from (none has {opt.link_rotation_min_inliers} "
                      f"verified matches with it)")
            continue
        # The rotation from the best-matched partner whose matches have parallax: with almost
        # none an essential matrix fixes the rotation poorly and the translation not at all.
        rel, tried = None, []
        for _, m in partners[:3]:
            K_m = cams[m]
            pair = verified[(n, m)]
            y_n = pixels_to_normalised(colmap_xy[n][pair[:, 0]], K_n.K, K_n.dist)
            y_m = pixels_to_normalised(colmap_xy[m][pair[:, 1]], K_m.K, K_m.dist)
            focal = float(np.mean([K_n.fx, K_n.fy, K_m.fx, K_m.fy]))
            cv2.setRNGSeed(int(opt.seed))
            # USAC with local optimisation: plain RANSAC's rotations were 2-5 deg off here (0.3 deg).
            E, mask = cv2.findEssentialMat(y_n, y_m, np.eye(3), method=cv2.USAC_ACCURATE, prob=0.999,
                                           threshold=opt.link_max_px / focal)
            if E is None or E.shape[0] < 3:
                tried.append(f"{show(m)}: no essential matrix from {len(pair)} matches")
                continue
            # No distance cut in the cheirality test: with a short baseline most points are more than
            # recoverPose's default 50 baselines away, and it would pick the decomposition from a few.
            k, R_rel, t_rel, good, _ = cv2.recoverPose(E[:3], y_n, y_m, np.eye(3), distanceThresh=1e12, mask=mask)
            par = parallax_deg(R_rel, y_n[good.ravel() > 0], y_m[good.ravel() > 0])
            if k < opt.link_rotation_min_inliers:
                tried.append(f"{show(m)}: the relative pose rests on {k} of {len(pair)} matches")
            elif par < opt.link_min_parallax:
                tried.append(f"{show(m)}: median parallax {par:.1f} deg (need {opt.link_min_parallax:g})")
            else:
                t0, inl0, std0 = translation_given_rotation(R_rel, y_n, y_m, opt.link_max_px / focal, seed=opt.seed)
                if t0 is None or float(np.dot(t0, t_rel.ravel())) < 0.99:
                    tried.append(f"{show(m)}: its translation is not determined")
                    continue
                std0 = math.hypot(std0, direction_rotation_sensitivity(R_rel, y_n[inl0], y_m[inl0], t0,
                                                                       opt.link_rotation_std))
                rel = (m, k, R_rel, t0, std0)
                break
        if rel is None:
            why[n] = "no registered frame gives its rotation: " + "; ".join(tried)
            continue
        m0, k0, R_rel, t_rel, std0 = rel
        R_n = reg[m0][:3, :3] @ R_rel  # camera-to-world rotation of n
        ray0 = reg[m0][:3, :3] @ t_rel  # x_m0 = R_rel x_n + t_rel: n's centre lies along t_rel
        kp_n = keypoints(n)
        links, weak = [], []
        for m in reg:
            if m == m0:
                continue
            kp_m = keypoints(m)
            put = match_descriptors(kp_n.descriptors, kp_m.descriptors, opt.link_ratio, mutual=True)
            if len(put) < opt.link_min_inliers:
                continue
            K_m = cams[m]
            R_nm = reg[m][:3, :3].T @ R_n
            y_n = pixels_to_normalised(kp_n.xy[put[:, 0]], K_n.K, K_n.dist)
            y_m = pixels_to_normalised(kp_m.xy[put[:, 1]], K_m.K, K_m.dist)
            t, inl, std = translation_given_rotation(
                R_nm, y_n, y_m, opt.link_max_px / float(np.mean([K_n.fx, K_n.fy, K_m.fx, K_m.fy])), seed=opt.seed)
            if t is None:
                continue
            k = int(inl.sum())
            if k >= opt.link_min_inliers and parallax_deg(R_nm, y_n[inl], y_m[inl]) >= opt.link_min_parallax:
                std = math.hypot(std, direction_rotation_sensitivity(R_nm, y_n[inl], y_m[inl], t,
                                                                     opt.link_rotation_std))
                links.append((k, m, reg[m][:3, :3] @ t, std))
            else:
                weak.append((k, m))
        links.sort(key=lambda x: (-x[0], x[1]))
        if not links:
            best = max(weak, default=None)
            best = f"{best[0]} with {show(best[1])}" if best else "none"
            why[n] = (f"rotation from {show(m0)} ({k0} matches), but no second registered frame fixes its "
                      f"position (denser SIFT matches fitting the known rotation with parallax: best {best}, "
                      f"need {opt.link_min_inliers})")
            continue
        refused = []
        for k, m, ray, std in links:
            x, along, gap = closest_point_to_rays(np.stack([reg[m0][:3, 3], reg[m][:3, 3]]), np.stack([ray0, ray]))
            angle = math.degrees(math.acos(np.clip(np.dot(ray0, ray) / np.linalg.norm(ray0) / np.linalg.norm(ray),
                                                   -1.0, 1.0)))
            # How far the point may be off, given the two directions' uncertainties: nearly
            # parallel rays (cameras on one line) leave it free along them.
            info = np.zeros((3, 3))
            for d, a, sd in ((ray0, along[0], std0), (ray, along[1], std)):
                d = d / np.linalg.norm(d)
                info += (np.eye(3) - np.outer(d, d)) / max(abs(a) * sd, 1e-300) ** 2
            ev = np.linalg.eigvalsh(info)
            uncertainty = math.sqrt(1.0 / ev[0]) if ev[0] > 0 else math.inf
            if along.min() <= 0:
                refused.append(f"{show(m)} ({k}): the rays meet behind a camera")
            elif gap.max() > opt.link_max_gap * along.min():
                refused.append(f"{show(m)} ({k}): the rays miss each other by {gap.max() / along.min():.2f} of "
                               f"their length")
            elif uncertainty > opt.link_max_uncertainty * along[0]:
                refused.append(f"{show(m)} ({k}): rays {angle:.0f} deg apart fix the position to "
                               f"{uncertainty / along[0]:.2f} of its distance from {show(m0)} (need "
                               f"{opt.link_max_uncertainty:g})")
            else:
                c2w = np.eye(4)
                c2w[:3, :3], c2w[:3, 3] = R_n, x
                linked[n] = (c2w, f"rotation from {show(m0)} ({k0} matches), position where the rays from "
                                  f"{show(m0)} and {show(m)} ({k} denser SIFT matches) meet, {angle:.0f} deg apart, "
                                  f"to about {uncertainty / along[0]:.2f} of its distance from {show(m0)}")
                break
        if n not in linked:
            why[n] = f"rotation from {show(m0)} ({k0} matches), but no ray pair fixes its position: " + "; ".join(refused)
    return linked, why


def _add_posed_images(rec, db_path: Path, poses: dict[str, np.ndarray]) -> None:
    """Register database images in ``rec`` at the given c2w poses (no 3D points yet)."""
    pycolmap = import_pycolmap()

    db = pycolmap.Database.open(str(db_path))
    try:
        for name, c2w in poses.items():
            img_db = db.read_image_with_name(name)
            w2c = np.linalg.inv(c2w)
            pose = pycolmap.Rigid3d(pycolmap.Rotation3d(w2c[:3, :3]), w2c[:3, 3])
            if rec.exists_image(img_db.image_id):  # in the model but not registered (dropped)
                img = rec.image(img_db.image_id)
                rec.frame(img.frame_id).set_cam_from_world(img.camera_id, pose)
                rec.register_frame(img.frame_id)
                continue
            if not rec.exists_camera(img_db.camera_id):
                rec.add_camera_with_trivial_rig(db.read_camera(img_db.camera_id))
            kp = np.asarray(db.read_keypoints(img_db.image_id), np.float64)[:, :2]
            image = pycolmap.Image(name=name, keypoints=kp, camera_id=img_db.camera_id, image_id=img_db.image_id)
            rec.add_image_with_trivial_frame(image, pose)
    finally:
        db.close()


def _epipolar_agreement(cam_a, c2w_a, xy_a, cam_b, c2w_b, xy_b, max_px: float) -> float:
    """Fraction of matches (xy_a[i], xy_b[i]) (COLMAP pixels) within ``max_px`` Sampson
    distance of the epipolar geometry of the two poses."""
    from .features import fundamental_from_poses, sampson_distances

    F = fundamental_from_poses(np.asarray(cam_a.calibration_matrix()), c2w_a,
                               np.asarray(cam_b.calibration_matrix()), c2w_b)
    return float(np.mean(sampson_distances(F, xy_a, xy_b) < max_px)) if len(xy_a) else 0.0


def _merge_agrees(rec, moved: dict, new: list[str], main_rec, verified: dict, opt: SfmOptions) -> bool:
    """True if the moved frames ``new`` of ``rec`` fit the main model: over their verified
    pairs with main frames (at least two), the match-weighted fraction of matches within
    ``loop_max_epipolar_px`` of the epipolar geometry of the poses is ``pose_min_agreement``
    or more."""
    main_imgs = {img.name: img for img in main_rec.images.values() if img.has_pose}
    main_c2w = _c2w_by_image_name(main_rec)
    src_imgs = {img.name: img for img in rec.images.values() if img.has_pose}
    agreeing = total = pairs = 0
    for n in new:
        for m_name, m_img in main_imgs.items():
            m = verified.get((n, m_name))
            if m is None or len(m) == 0:
                continue
            s_img = src_imgs[n]
            xy_s = np.array([s_img.points2D[int(k)].xy for k in m[:, 0]], dtype=np.float64)
            xy_m = np.array([m_img.points2D[int(k)].xy for k in m[:, 1]], dtype=np.float64)
            frac = _epipolar_agreement(s_img.camera, moved[n], xy_s, m_img.camera, main_c2w[m_name], xy_m,
                                       opt.loop_max_epipolar_px)
            agreeing += frac * len(m)
            total += len(m)
            pairs += 1
    return pairs >= 2 and agreeing >= opt.pose_min_agreement * total


def _contradicted_poses(db_path: Path, poses: dict[str, np.ndarray], rec, opt: SfmOptions) -> dict[str, str]:
    """Registered poses that their own verified matches contradict (a wrong registration).

    For each pair of posed frames with verified matches, the fraction of matches within
    ``loop_max_epipolar_px`` (Sampson) of the two poses' epipolar geometry; for each frame,
    the match-weighted mean of that over its pairs.  A frame below ``pose_min_agreement`` is
    contradicted.  The worst frame is removed first and the others re-scored without it, so
    a good frame is not condemned by its pairs with a wrong one.  Returns {image name: reason}."""
    pycolmap = import_pycolmap()

    db = pycolmap.Database.open(str(db_path))
    try:
        cams = {c.camera_id: c for c in db.read_all_cameras()}
        cams.update({cid: cam for cid, cam in rec.cameras.items()})  # refined, if refined
        info = {}
        for n in poses:
            img = db.read_image_with_name(n)
            info[n] = (cams[img.camera_id], db.read_keypoints(img.image_id)[:, :2].astype(np.float64))
    finally:
        db.close()
    verdict: dict[tuple[str, str], tuple[float, int]] = {}  # (agreeing matches, matches)
    for (a, b), m in _verified_matches(db_path).items():
        if a < b and a in poses and b in poses:
            (cam_a, kp_a), (cam_b, kp_b) = info[a], info[b]
            frac = _epipolar_agreement(cam_a, poses[a], kp_a[m[:, 0]], cam_b, poses[b], kp_b[m[:, 1]],
                                       opt.loop_max_epipolar_px)
            verdict[(a, b)] = verdict[(b, a)] = (frac * len(m), len(m))
    alive = set(poses)
    out: dict[str, str] = {}
    # A camera far outside the others (a degenerate absolute pose) can fit epipolar lines by
    # accident: drop centres more than `pose_max_spread` median spreads from the median.
    names = sorted(poses)
    centres = np.array([poses[n][:3, 3] for n in names])
    dist = np.linalg.norm(centres - np.median(centres, 0), axis=1)
    spread = float(np.median(dist))
    for n, d in zip(names, dist):
        if spread > 0 and d > opt.pose_max_spread * spread:
            alive.discard(n)
            out[n] = (f"COLMAP registered it {d / spread:.0f} times farther from the other cameras than they are "
                      f"from each other: dropped as a wrong registration")
    while True:
        score: dict[str, tuple[float, int, int]] = {}
        for n in alive:
            votes = [v for (a, b), v in verdict.items() if a == n and b in alive]
            if votes:
                total = sum(v[1] for v in votes)
                score[n] = (sum(v[0] for v in votes) / total, total, len(votes))
        bad = {n: v for n, v in score.items() if v[0] < opt.pose_min_agreement}
        if not bad:
            return out
        worst = min(bad, key=lambda n: (bad[n][0], n))
        alive.discard(worst)
        frac, total, npairs = bad[worst]
        out[worst] = (f"COLMAP registered it, but only {100 * frac:.0f} % of its {total} verified matches with "
                      f"{npairs} registered frames fit the pose (epipolar check): dropped as a wrong registration")


# -- why a frame did not register -----------------------------------------------------------

def explain_unregistered(db_path: Path, rec, names: list[str], opt: SfmOptions,
                         merged: list[str] | tuple[str, ...] = ()) -> dict[str, str]:
    """For COLMAP image names not in ``rec``: the reason, from the database and the model.
    ``merged``: frames posed by merging a smaller model (they have a pose but no 3D points
    in ``rec``)."""
    pycolmap = import_pycolmap()

    po = _pipeline_options(opt, leftovers=opt.register_leftovers)
    min_two_view = _verification_options(opt).min_num_inliers
    abs_min = po.mapper.abs_pose_min_num_inliers
    registered = {img.image_id: img for img in rec.images.values() if img.has_pose}
    reasons: dict[str, str] = {}
    db = pycolmap.Database.open(str(db_path))
    try:
        id_of = {n: db.read_image_with_name(n).image_id for n in names}
        merged_ids = {db.read_image_with_name(n).image_id for n in merged}
        pair_ids, geoms = db.read_two_view_geometries()
        raw_ids, raw = db.read_all_matches()
        raw_count = dict(zip(raw_ids, (len(m) for m in raw)))
        for n in names:
            iid = id_of[n]
            n_kp = db.num_keypoints_for_image(iid)
            best_raw = max((c for pid, c in raw_count.items() if iid in pycolmap.pair_id_to_image_pair(pid)), default=0)
            verified = 0
            best_inliers = 0
            to_model = 0  # verified matches with registered frames
            to_merged = 0  # verified matches with frames posed by a merge (no 3D points here)
            corr_3d = set()  # own keypoints whose match in a registered frame has a 3D point
            for pid, g in zip(pair_ids, geoms):
                a, b = pycolmap.pair_id_to_image_pair(pid)
                if iid not in (a, b):
                    continue
                inl = np.asarray(g.inlier_matches).reshape(-1, 2)
                if len(inl) == 0:
                    continue
                verified += 1
                best_inliers = max(best_inliers, len(inl))
                other = b if a == iid else a
                mine, theirs = (inl[:, 0], inl[:, 1]) if a == iid else (inl[:, 1], inl[:, 0])
                if other in merged_ids:
                    to_merged += len(inl)
                if other in registered:
                    to_model += len(inl)
                    img = registered[other]
                    for k_mine, k_theirs in zip(mine, theirs):
                        if img.points2D[int(k_theirs)].has_point3D():
                            corr_3d.add(int(k_mine))
            if n_kp < min_two_view:
                reasons[n] = f"too few features ({n_kp} keypoints): textureless, dark or blurred image"
            elif verified == 0:
                reasons[n] = (f"no geometrically verified match with any other kept frame (best pair: {best_raw} "
                              f"raw matches, fewer than {min_two_view} inliers); frames too far apart or too degraded")
            elif to_model == 0 and to_merged:
                reasons[n] = (f"verified matches ({verified} pairs, best {best_inliers} inliers) only with frames "
                              f"outside the reconstructed model or posed by merging a smaller model (no 3D points "
                              f"of the main model to register against)")
            elif to_model == 0:
                reasons[n] = (f"verified matches ({verified} pairs, best {best_inliers} inliers) only with frames "
                              f"outside the reconstructed model")
            elif len(corr_3d) < abs_min:
                reasons[n] = (f"only {len(corr_3d)} 2D-3D correspondences with the model (registration needs "
                              f"{abs_min} inliers)")
            else:
                reasons[n] = (f"absolute pose rejected: {len(corr_3d)} 2D-3D correspondences but too few "
                              f"consistent inliers (min {abs_min}, min ratio {po.mapper.abs_pose_min_inlier_ratio})")
    finally:
        db.close()
    return reasons


# -- main entry ----------------------------------------------------------------------------

def run_sfm(
    images: list[SfmImage],
    image_dir: str | os.PathLike,
    work_dir: str | os.PathLike,
    options: SfmOptions | None = None,
    features: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
    matches: dict[tuple[str, str], np.ndarray] | None = None,
    log: Callable[[str], None] | None = None,
) -> SfmResult:
    """Reconstruct ``images`` (found under ``image_dir``) with COLMAP.

    features: frame name -> (keypoints (N, 2) xy, descriptors (N, 128)), needed for
    ``features="prepare"``; matches: (name_a, name_b) -> (M, 2) keypoint index pairs into
    those features (prepare's verified adjacent-frame matches).  ``work_dir`` receives the
    database and the intermediate models (delete it afterwards if not needed).
    Raises WsclocError when COLMAP builds no model at all.
    """
    pycolmap = import_pycolmap()

    opt = options or SfmOptions()
    log = log or (lambda s: None)
    image_dir, work = Path(image_dir), Path(work_dir)
    if not images:
        raise WsclocError("no images to reconstruct")
    _check_images(images, image_dir)
    work.mkdir(parents=True, exist_ok=True)
    _quiet_colmap()
    pycolmap.set_random_seed(opt.seed)
    db_path = work / "database.db"
    if db_path.exists():
        db_path.unlink()
    steps: list[SfmStep] = []
    name_of = {im.image: im.name for im in images}
    template = {im.name: im.intrinsics for im in images}

    t0 = time.perf_counter()
    _create_database(db_path, images, image_dir, opt, features)
    steps.append(SfmStep("features", 0, time.perf_counter() - t0, opt.features))
    log(f"sfm: features ({opt.features}) for {len(images)} images in {steps[-1].seconds:.1f} s")

    t0 = time.perf_counter()
    pairs = _pairs(images, opt)
    _match(db_path, work, pairs, opt)
    detail = f"{len(pairs)} pairs"
    held: dict = {}
    # Every verified pair, before any is held out: merging tests its Sim(3) against all of them,
    # and the relative-pose step picks a frame's rotation partner among them.
    verified_all = _verified_matches(db_path) if opt.merge_models or opt.link_leftovers else {}
    if opt.loop_filter:
        held = _hold_out_far_pairs(db_path, images, opt)
        detail += f", {len(held)} far-apart pairs held out"
    if opt.features == "prepare" and opt.prepare_matches:
        detail += f", {_import_prepare_matches(db_path, images, matches, opt)} pairs from prepare's matches"
    steps.append(SfmStep("matching", 0, time.perf_counter() - t0, detail))
    log(f"sfm: matching {detail} in {steps[-1].seconds:.1f} s")

    t0 = time.perf_counter()
    init_note = ""
    if opt.relaxed:
        # COLMAP's own initial-pair thresholds first; the relaxed ones only if they fail.
        models = _map(db_path, image_dir, work / "models-strict", _pipeline_options(opt, relaxed_init=False))
        best = models[0].num_reg_images() if models else 0
        if best < opt.strict_init_min_fraction * len(images):
            relaxed_models = _map(db_path, image_dir, work / "models", _pipeline_options(opt))
            if relaxed_models and relaxed_models[0].num_reg_images() > best:
                models, init_note = relaxed_models, ", relaxed initial pair"
    else:
        models = _map(db_path, image_dir, work / "models", _pipeline_options(opt))
    if not models or models[0].num_reg_images() == 0:
        raise WsclocError(
            f"COLMAP reconstructed no model from {len(images)} frames (no initial pair with enough "
            f"verified matches); try a smaller --every, images with more texture, or relaxed thresholds"
        )
    model_sizes = [m.num_reg_images() for m in models]
    main = models[0]
    steps.append(SfmStep("mapping", main.num_reg_images(), time.perf_counter() - t0,
                         f"models of {model_sizes} images{init_note}"))
    log(f"sfm: mapping: models of {model_sizes} images{init_note} in {steps[-1].seconds:.1f} s")

    if held:
        t0 = time.perf_counter()
        restored, rejected = _restore_far_pairs(db_path, held, main, opt)
        steps.append(SfmStep("loop check", main.num_reg_images(), time.perf_counter() - t0,
                             f"{restored} far-apart pairs restored, {rejected} contradict the model"))
        log(f"sfm: far-apart pairs: {restored} restored, {rejected} rejected (contradict the model)")

    if opt.register_leftovers and main.num_reg_images() < len(images):
        t0 = time.perf_counter()
        before = main.num_reg_images()
        # Each pass triangulates the points of the frames it adds, which can be what the next
        # frame needs (a chain of frames leaving the model's coverage): repeat while it helps.
        for round_ in range(opt.leftover_rounds):
            start = work / f"start{round_}"
            shutil.rmtree(start, ignore_errors=True)
            start.mkdir()
            main.write(str(start))
            cont = _map(db_path, image_dir, work / f"leftovers{round_}", _pipeline_options(opt, leftovers=True),
                        input_path=start)
            if not cont or cont[0].num_reg_images() <= main.num_reg_images():
                break
            main = cont[0]
            if main.num_reg_images() == len(images):
                break
        steps.append(SfmStep("leftovers", main.num_reg_images(), time.perf_counter() - t0,
                             f"{main.num_reg_images() - before} more frames"))
        log(f"sfm: registering leftovers: {main.num_reg_images()} registered in {steps[-1].seconds:.1f} s")

    poses_by_image = _c2w_by_image_name(main)
    merged_names: list[str] = []
    merged_points = np.zeros((0, 3))
    not_merged: dict[str, str] = {}
    if opt.merge_models and len(models) > 1 and len(poses_by_image) < len(images):
        t0 = time.perf_counter()
        added, merged_points, merge_notes, not_merged = _merge(main, models[1:], verified_all, opt, name_of)
        merged_names = sorted(added)
        poses_by_image.update(added)
        detail = f"{len(added)} poses from smaller models" + "".join(f"; {n}" for n in merge_notes)
        steps.append(SfmStep("merge", len(poses_by_image), time.perf_counter() - t0, detail))
        log(f"sfm: merging models: {len(added)} more poses")
        for n in merge_notes:
            log(f"sfm:   {n}")

    contradicted: dict[str, str] = {}
    if opt.check_poses and len(poses_by_image) > 2:
        t0 = time.perf_counter()
        contradicted = _contradicted_poses(db_path, poses_by_image, main, opt)
        for n in contradicted:
            poses_by_image.pop(n)
        merged_names = [n for n in merged_names if n not in contradicted]
        steps.append(SfmStep("pose check", len(poses_by_image), time.perf_counter() - t0,
                             f"{len(contradicted)} registered poses contradict their matches"))
        log(f"sfm: pose check: {len(contradicted)} registered poses contradict their verified matches, dropped")

    linked_names: list[str] = []
    not_linked: dict[str, str] = {}
    if opt.link_leftovers and len(poses_by_image) < len(images):
        t0 = time.perf_counter()
        dense: dict = {}
        previously = set(poses_by_image)
        link_notes: list[str] = []
        # Frames the pose check dropped leave the model, so they can be posed afresh.
        for n in contradicted:
            img = main.find_image_with_name(n)
            if img is not None and img.has_pose:
                main.deregister_frame(img.frame_id)
        # Each round poses the frames it can, then COLMAP triangulates their matches and
        # registers what follows from the new points (the rest of a chain of frames).
        for round_ in range(opt.leftover_rounds):
            missing = [im.image for im in images if im.image not in poses_by_image]
            if not missing:
                break
            linked, not_linked = _link_poses(db_path, image_dir, main, images, missing, verified_all, opt, dense,
                                             name_of)
            if not linked:
                break
            _add_posed_images(main, db_path, {n: c2w for n, (c2w, _) in linked.items()})
            tri = work / f"linked{round_}"
            shutil.rmtree(tri, ignore_errors=True)
            tri.mkdir()
            po = _pipeline_options(opt, leftovers=True)
            main = pycolmap.triangulate_points(main, str(db_path), str(image_dir), str(tri), clear_points=False,
                                               options=po)
            cont = _map(db_path, image_dir, work / f"linked-leftovers{round_}", po, input_path=tri)
            if cont and cont[0].num_reg_images() >= main.num_reg_images():
                main = cont[0]
            registered = _registered_names(main)
            for n, (_, how) in linked.items():
                if n in registered:
                    linked_names.append(n)
                    link_notes.append(f"{name_of[n]}: {how}")
            poses_by_image.update(_c2w_by_image_name(main))
        merged_names = [n for n in merged_names if n not in _registered_names(main)]
        detail = f"{len(linked_names)} frames posed from relative poses, {len(poses_by_image) - len(previously)} in all"
        steps.append(SfmStep("link", len(poses_by_image), time.perf_counter() - t0,
                             detail + "".join(f"; {n}" for n in link_notes)))
        log(f"sfm: relative poses: {detail}")
        for n in link_notes:
            log(f"sfm:   {n}")
        if opt.check_poses and len(poses_by_image) > len(previously):
            # The frames that are new here must fit their matches too.
            again = _contradicted_poses(db_path, poses_by_image, main, opt)
            new_here = {n: why for n, why in again.items() if n not in previously}
            for n in new_here:
                poses_by_image.pop(n)
            linked_names = [n for n in linked_names if n not in new_here]
            contradicted = {**{n: w for n, w in contradicted.items() if n not in poses_by_image}, **new_here}
            log(f"sfm: pose check after them: {len(new_here)} contradict their verified matches, dropped")

    cams = {cid: cam for cid, cam in main.cameras.items()}
    intrinsics: dict[str, Intrinsics] = {}
    for img in main.images.values():
        if img.has_pose and img.name in name_of and img.name in poses_by_image:
            n = name_of[img.name]
            intrinsics[n] = intrinsics_from_colmap(cams[img.camera_id], template[n])
    for n_img in merged_names:
        n = name_of[n_img]
        intrinsics[n] = template[n]

    missing = [im.image for im in images if im.image not in poses_by_image and im.image not in contradicted]
    reasons = explain_unregistered(db_path, main, missing, opt, merged=merged_names) if missing else {}
    for n in missing:
        if n in not_merged:
            reasons[n] += f"; {not_merged[n]}"
    reasons.update(contradicted)
    for n in reasons:
        if n in not_linked:
            reasons[n] += f"; relative poses: {not_linked[n]}"
    pts = list(main.points3D.values())
    xyz = np.array([p.xyz for p in pts], dtype=np.float64).reshape(-1, 3)
    rgb = np.array([p.color for p in pts], dtype=np.uint8).reshape(-1, 3)
    err = np.array([p.error for p in pts], dtype=np.float64).reshape(-1)
    if len(merged_points):
        xyz = np.concatenate([xyz, merged_points])
        rgb = np.concatenate([rgb, np.full((len(merged_points), 3), 128, np.uint8)])
        err = np.concatenate([err, np.full(len(merged_points), np.nan)])
    return SfmResult(
        poses={name_of[k]: v for k, v in poses_by_image.items() if k in name_of},
        intrinsics=intrinsics,
        points_xyz=xyz, points_rgb=rgb, points_error=err,
        unregistered={name_of[k]: v for k, v in reasons.items()},
        merged=[name_of[k] for k in merged_names],
        linked=[name_of[k] for k in linked_names if k in poses_by_image],
        steps=steps, model_sizes=model_sizes,
    )
