"""What the trainer trains on, in memory: :class:`TrainingData` (the training frames with their
initial labels, matches and scene points) and :class:`TestView` (a test image with its ground
truth).  ``wscloc.nerf.stage.load_training_data`` builds them from a run directory; tests
build them directly.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .._pycolmap import import_pycolmap
from ..errors import WsclocError
from ..features import load_features, load_matches
from ..formats.colmap import find_model, read_colmap_poses
from ..geometry.camera import Intrinsics
from ..io import read_image
from ..metrics import FIT_STATUSES, label_status
from ..run_dir import RunDir
from .sampling import match_pairs, match_table, triangulate_matches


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

    def fit_frames(self) -> np.ndarray:
        """(F,) bool: frames whose initial label came from SfM or the data (not interpolated,
        not completed by the field): the frames every Sim(3) to ground truth is fitted to."""
        return np.array([self.flags.get(n, "given") in FIT_STATUSES for n in self.names])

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


def load_training_data(run: RunDir, log=print) -> TrainingData:
    """TrainingData from a prepared and labelled run (initial labels in the label frame)."""
    frames = run.frames()
    train = [f for f in frames if f.split == "train"]
    labels_dir = run.labels_dir("initial")
    if not labels_dir.is_dir() or find_model(labels_dir) is None:
        raise WsclocError(f"{run.path}: no initial labels in {labels_dir}; run `wscloc label {run.path}` first")
    poses = read_colmap_poses(labels_dir)
    status = label_status(labels_dir)
    kept = [f for f in train if f.name in poses]
    missing = [f.name for f in train if f.name not in poses]
    if missing:
        log(f"nerf: {len(missing)} kept frame(s) have no initial label and are left out (e.g. {missing[0]})")
    unknown = sorted(set(poses) - {f.name for f in train})
    if unknown:
        raise WsclocError(f"{labels_dir}: labels for images that are not kept training frames of the run: "
                          f"{', '.join(unknown[:3])}; rerun `wscloc label {run.path}`")
    if len(kept) < 2:
        raise WsclocError(f"{labels_dir}: only {len(kept)} kept frame(s) have labels; WFT-NeRF needs at least 2")
    images, intr = [], []
    for f in kept:
        im = read_image(run.image_path(f))
        li = poses[f.name][0]
        k = li if (li.width, li.height) == (im.shape[1], im.shape[0]) else li.scaled(im.shape[1], im.shape[0])
        images.append(im)
        intr.append(k)
    init = np.stack([poses[f.name][1] for f in kept])
    names = [f.name for f in kept]
    # scene points: the SfM points of the labels, else matches triangulated with the labels
    points, source = _label_points(find_model(labels_dir)), "SfM points of the initial labels"
    keypoints = partners = pairs = None
    feats = matches = None
    if run.features_npz.is_file() and run.matches_npz.is_file():
        feats = load_features(run)
        matches = load_matches(run, feats)
        # keypoint rays and the reprojection loss: adjacent pairs; the epipolar loss: all pairs
        keypoints, partners = match_table(len(names), match_pairs(names, feats, matches, adjacent_only=True))
        pairs = match_pairs(names, feats, matches)
    else:
        log("nerf: no prepare/features.npz or matches.npz: uniform rays only")
    if (points is None or len(points) < 20) and feats is not None:
        idx = {n: i for i, n in enumerate(names)}
        fi = [idx.get(n) for n in feats["names"]]
        ok_pairs, ok_matches = [], []
        for (a, b), m in zip(matches["pairs"], matches["matches"]):
            if fi[a] is not None and fi[b] is not None:
                ok_pairs.append((fi[a], fi[b]))
                ok_matches.append(m)
        kp = [np.asarray(feats["keypoints"][feats["index"][n]]) if n in feats["index"] else np.zeros((0, 2)) for n in names]
        points = triangulate_matches(list(init), [k.K for k in intr], kp, np.asarray(ok_pairs).reshape(-1, 2), ok_matches)
        source = "SIFT matches triangulated with the initial labels"
    gt = np.stack([f.gt_c2w for f in kept]) if all(f.gt_c2w is not None for f in kept) else None
    tests = []
    for f in frames:
        if f.split == "test" and f.gt_c2w is not None:
            tests.append(TestView(f.name, None, f.intrinsics, f.gt_c2w, np.asarray(f.histogram)))
    data = TrainingData(
        names=names, images=images, intrinsics=intr, init_c2w=init, histograms=np.stack([f.histogram for f in kept]),
        sequences=[f.sequence for f in kept], time_indices=[f.time_index for f in kept], keypoints=keypoints, partners=partners,
        match_pairs=pairs, points=points, points_source=source, gt_c2w=gt, flags={n: status.get(n, "given") for n in names}, test=tests)
    return data


def _label_points(model_dir: Path | None) -> np.ndarray | None:
    if model_dir is None:
        return None
    try:
        pycolmap = import_pycolmap()

        rec = pycolmap.Reconstruction(str(model_dir))
    except Exception as e:  # pycolmap raises plain exceptions for unreadable models
        raise WsclocError(f"{model_dir}: cannot read the COLMAP model's points ({e})") from None
    pts = [np.asarray(p.xyz, dtype=np.float64) for p in rec.points3D.values()]
    return np.stack(pts) if pts else None
