"""Test-time refinement of a regressor's pose against the run's map, with a calibrated confidence.

A query is placed by `wscloc.render_match` from several starting poses:

* the kept training frames most like it by a global descriptor (`global_descriptor`: a
  thumbnail's gradient-orientation and colour layout, nothing to download).  Their first
  round needs no render: each kept frame's stored view is its real image with the map's depth
  at its refined pose (`Keyframes`, depth rendered once, at its SIFT keypoints only), so real
  SIFT matches real SIFT;
* the regressor's pose, when no kept frame placed the query (``always_regressor``: always):
  the stored views of the kept frames nearest that pose (``regressor_views``, by camera centre
  and the point the camera looks at), again no render; with ``render_regressor``, a render of
  the map at the pose itself.  On the room, the street and the object the rendered start never
  gave an answer (docs/BENCHMARKS.md) and cost three quarters of `wscloc eval`.

The answer with the most verified support (PnP inliers) is solved again on the inliers of
every start that reached it (``pool``), and can then be polished by render rounds
at its own pose (``polish_rounds``, a render each).  Its evidence (inliers, inlier ratio, reprojection error, the share of starts that
reached the same pose) goes through a logistic calibration (`Calibration`), fitted on the kept
training frames, each placed with itself left out of the stored views (`calibrate`): the
probability that the pose is within 0.25 m / 2 deg.  Below ``min_probability`` the answer is
the regressor's pose, and says so.  So is an answer outside the calibration's support: one whose
evidence is weaker than nearly all (``SUPPORT_QUANTILE``) of the calibration's right placements
on ``support_weaker`` or more of the measures.  A logistic fit extrapolates there, and a map
whose own frames were all placed right (the kept frames lie where the map is) teaches it that
"accepted" means "right"; queries from an unmapped part then come out confident and wrong.

Poses are rigid c2w in the map's frame (the run's label frame); distances in label units, with
``units_per_metre`` to turn the metric tolerances into them.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import torch
from scipy.optimize import minimize

from ..errors import WsclocError
from ..features import extract_sift
from ..geometry import rotation_distance
from ..geometry.camera import Intrinsics
from ..formats.colmap import find_model, read_colmap_poses
from ..io import atomic_save_npz, atomic_write_json, read_image, read_json
from ..metrics import label_status
from ..nerf.api import NerfRenderer
from ..nerf.checkpoint import latest_checkpoint
from ..render_match import (
    MatchedPose,
    Render,
    RenderedView,
    RenderMatchConfig,
    matching_size,
    pose_from_points,
    pose_spread,
    query_features,
    render_and_match,
    window_depth,
)
from ..run_dir import RunDir

# the kept frames whose refined poses the map's views are trusted at (not "interpolated")
MAP_STATUSES = ("registered", "given", "completed")
# log_centre_spread: how loosely the inliers fix the camera centre (`pose_spread`, metres).
# Points all far along the view (a street's far end) fix the rotation but not the position:
# on the street such answers had 60-170 inliers and were 0.5-1.5 m off.
FEATURES = ("log_inliers", "inlier_ratio", "reprojection_px", "log_agreeing_starts", "log_centre_spread")
# how calibrate() places each kept frame (part of a stored calibration's key), and how many of
# its nearest kept frames (by camera centre) the "farther" placement leaves out besides itself
CALIBRATION_KINDS = ("query", "farther", "elsewhere")
FARTHER_LEFT_OUT = 5
# the spread of an answer with no inlier correspondences (the worst the feature takes)
MAX_SPREAD_M = 10.0
# which way each feature weakens (-1: smaller is weaker), and the share of the calibration's
# right placements allowed beyond the support edge of each feature
WEAKER = (-1, -1, +1, -1, +1)
SUPPORT_QUANTILE = 0.05
# RefineConfig fields that decide on an answer's evidence but do not change it (not part of a
# stored calibration's key)
DECISION_FIELDS = ("min_probability", "support_min_right", "support_weaker")


@dataclass
class RefineConfig:
    """Settings of `Refiner`."""

    # fewer inliers than label completion asks for: the calibration, not this count, decides.
    # 240 px wide: on the room's 320 x 240 frames, 160 px gave 0.039 m / 1.04 deg and 58 % within
    # 25 cm / 2 deg, 240 px 0.026 m / 0.69 deg and 71 %, 320 px no better (docs/BENCHMARKS.md)
    match: RenderMatchConfig = field(default_factory=lambda: RenderMatchConfig(width=240, min_inliers=20))
    retrieved: int = 16  # kept frames most like the query tried as starts (each costs a match, no render)
    pool: bool = True  # one more PnP on the inliers of all the starts that reached the best answer
    polish_rounds: int = 0  # render rounds at the best start's answer (each costs a render)
    # try the regressor's start also when a kept-frame start placed the query (else only when
    # none did)
    always_regressor: bool = False
    # the regressor's start: the stored views of this many kept frames nearest its pose (not
    # already tried), or with render_regressor a render of the map at the pose itself
    regressor_views: int = 2
    render_regressor: bool = False
    # a rendered regressor start renders and matches at most this wide: a render's cost grows
    # with its pixels, and the stored views (real images, no render) carry the precision
    regressor_width: int = 160
    success_m: float = 0.25  # what the confidence is the probability of: within this ...
    success_deg: float = 2.0  # ... and this; starts agree within the same tolerance
    min_probability: float = 0.5  # below: the regressor's pose is the answer
    # the support rule: an answer weaker than the calibration's support edge on this many of the
    # measures falls back, when the calibration saw at least support_min_right right placements
    # (with fewer, the 5 % edge is one or two samples: on the object, 7 of 16 right answers
    # would have fallen back with one)
    support_weaker: int = 2
    support_min_right: int = 20
    calibration_frames: int = 0  # kept frames placed to fit the calibration (0: all)


@dataclass
class RenderedKeyframe:
    name: str
    c2w: np.ndarray  # (4, 4) refined pose, map frame
    view: RenderedView  # the real image at the matching size, the map's depth there
    descriptor: np.ndarray


class FieldMap:
    """A trained radiance field (`wscloc.nerf.api.NerfRenderer`) as the map: its kept frames
    and refined poses, and renders with the appearance of a query (its histogram)."""

    def __init__(self, renderer):
        self.renderer = renderer
        self.names = list(renderer.names)

    def poses(self) -> np.ndarray:
        return self.renderer.refined_c2w()

    def frame_depth(self, name: str, K: Intrinsics, uv: np.ndarray | None = None) -> np.ndarray:
        """The field's depth (H, W) at a kept frame's refined pose; with pixels ``uv`` (M, 2),
        only in their 3 x 3 windows (what lifting them reads), NaN elsewhere: a fraction of the
        rays of a full render."""
        r = self.renderer
        P, codes = r.refined_c2w(name), r.codes_for_frame(name)
        if uv is None:
            return r.render(P, K, codes).depth[0]
        def depth_at(pix: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                d = r.depth_at(torch.as_tensor(P)[None], torch.as_tensor(pix)[None], K, codes, coarse_only=False)
            return d[0].double().cpu().numpy()

        return window_depth(depth_at, uv, K)

    def drawer(self, image: np.ndarray, like_frame: str | None) -> Render:
        r = self.renderer
        codes = r.codes_from_image(image, like_frame=like_frame)

        def draw(c2w, K):
            out = r.render(c2w, K, codes)
            return RenderedView(out.rgb[0], out.depth[0])

        return draw


def global_descriptor(rgb: np.ndarray) -> np.ndarray:
    """A unit vector describing an image's layout: gradient orientations (8 bins, magnitude
    weighted, each of 4 x 4 cells normalised so exposure matters little) and a 4 x 3 colour
    thumbnail with its mean removed, of a 32 x 24 thumbnail."""
    img = np.asarray(rgb)
    img = img.astype(np.float32) / (255.0 if img.dtype == np.uint8 else 1.0)
    small = cv2.resize(img, (32, 24), interpolation=cv2.INTER_AREA)
    grey = small @ np.array([0.299, 0.587, 0.114], np.float32)
    gy, gx = np.gradient(grey)
    mag, ang = np.hypot(gx, gy), np.mod(np.arctan2(gy, gx), 2 * np.pi)
    bins = np.minimum((ang / (2 * np.pi) * 8).astype(int), 7)
    cells = np.zeros((4, 4, 8), np.float64)
    rows, cols = np.indices(grey.shape)
    np.add.at(cells, (rows // 6, cols // 8, bins), mag)
    cells /= np.linalg.norm(cells, axis=-1, keepdims=True) + 1e-6
    colour = cv2.resize(small, (4, 3), interpolation=cv2.INTER_AREA).astype(np.float64)
    colour = (colour - colour.mean()).reshape(-1)
    colour /= np.linalg.norm(colour) + 1e-6
    out = np.concatenate([cells.reshape(-1) / 4.0, 0.5 * colour])
    return out / (np.linalg.norm(out) + 1e-12)


class Keyframes:
    """The kept training frames as stored views: real image, map depth, pose, descriptor."""

    def __init__(self, frames: list[RenderedKeyframe]):
        if not frames:
            raise WsclocError("refinement needs kept training frames with refined poses; the map has none")
        self.frames = frames
        self.descriptors = np.stack([f.descriptor for f in frames])
        self.centres = np.stack([f.c2w[:3, 3] for f in frames])
        self.axes = np.stack([f.c2w[:3, 2] for f in frames])
        # how far the kept frames look: their median map depth (where pose distances compare
        # the points the cameras look at)
        depths = np.concatenate([np.ravel(f.view.depth) for f in frames])
        depths = depths[np.isfinite(depths) & (depths > 0)]
        self.look_depth = float(np.median(depths)) if len(depths) else 1.0

    @classmethod
    def build(cls, field_map: FieldMap, images: dict[str, np.ndarray], K: Intrinsics,
              depths: dict[str, np.ndarray] | None = None) -> "Keyframes":
        """``images``: kept frame name -> its image (any size of the camera ``K``'s aspect);
        ``K`` is the matching size; ``depths``: the map's depth of the frames at ``K`` when
        already rendered."""
        P = field_map.poses()
        out = []
        for i, name in enumerate(field_map.names):
            if name not in images:
                continue
            rgb = cv2.resize(_uint8(images[name]), (K.width, K.height), interpolation=cv2.INTER_AREA)
            sift = extract_sift(rgb)
            depth = depths[name] if depths and name in depths else field_map.frame_depth(name, K, sift.xy)
            view = RenderedView(rgb, depth, sift)
            out.append(RenderedKeyframe(name, P[i], view, global_descriptor(rgb)))
        return cls(out)

    def nearest_pose(self, c2w: np.ndarray, k: int, exclude: frozenset = frozenset()) -> list[RenderedKeyframe]:
        """The ``k`` kept frames nearest pose ``c2w`` (not in ``exclude``): by the distance of
        the camera centres plus that of the points the cameras look at, ``look_depth`` ahead."""
        c, axis = np.asarray(c2w)[:3, 3], np.asarray(c2w)[:3, 2]
        d = (np.linalg.norm(self.centres - c, axis=1)
             + np.linalg.norm(self.centres + self.look_depth * self.axes - (c + self.look_depth * axis), axis=1))
        order = np.argsort(d, kind="stable")
        return [self.frames[j] for j in order if self.frames[j].name not in exclude][:k]

    def nearest(self, image: np.ndarray, k: int, exclude: frozenset = frozenset()) -> list[RenderedKeyframe]:
        sim = self.descriptors @ global_descriptor(image)
        order = np.argsort(-sim, kind="stable")
        return [self.frames[j] for j in order if self.frames[j].name not in exclude][:k]


@dataclass
class Calibration:
    """Logistic regression of "within success_m / success_deg" on the answer's evidence."""

    weights: list
    bias: float
    mean: list
    std: list
    samples: int = 0
    positives: int = 0
    features: tuple = FEATURES
    # per feature, the evidence that SUPPORT_QUANTILE of the accepted right placements are weaker
    # than (`support_edges`); None without right placements
    support: list | None = None

    def probability(self, x: np.ndarray) -> float:
        z = (np.asarray(x, np.float64) - np.asarray(self.mean)) / np.asarray(self.std)
        return float(1.0 / (1.0 + math.exp(-float(np.clip(z @ np.asarray(self.weights) + self.bias, -50, 50)))))

    def weaker(self, x: np.ndarray, min_right: int = 0) -> list[str]:
        """The features on which evidence ``x`` is weaker than the support edge; none when the
        calibration saw fewer than ``min_right`` right placements."""
        if self.support is None or self.positives < min_right:
            return []
        x = np.asarray(x, np.float64)
        beyond = (x - np.asarray(self.support)) * np.asarray(WEAKER) > 0
        # no other start reached the answer: the count's floor, which is its 5 % edge on any
        # map where more than 5 % of the right placements stood alone, so "beyond" never holds
        # there.  Right test answers stand alone 5-6 % of the time, far ones 80-100 %.
        beyond[self.features.index("log_agreeing_starts")] |= bool(x[self.features.index("log_agreeing_starts")] <= 0)
        return [f for f, b in zip(self.features, beyond) if b]

    def to_dict(self) -> dict:
        return {**asdict(self), "features": list(self.features)}

    @classmethod
    def from_dict(cls, d: dict) -> "Calibration":
        if list(d.get("features", [])) != list(FEATURES):
            raise WsclocError(f"calibration features {d.get('features')} are not {list(FEATURES)}; refit it")
        support = d.get("support")
        if support is not None and len(support) != len(FEATURES):
            raise WsclocError(f"calibration support has {len(support)} values, not one per feature {list(FEATURES)}")
        return cls(d["weights"], float(d["bias"]), d["mean"], d["std"], int(d.get("samples", 0)),
                   int(d.get("positives", 0)), support=None if support is None else [float(v) for v in support])


def support_edges(X_right: np.ndarray) -> list | None:
    """Per feature, the value that ``SUPPORT_QUANTILE`` of the right placements' evidence
    ``X_right`` (n, features) is weaker than: its low quantile where smaller is weaker, its high
    one where larger is."""
    X_right = np.asarray(X_right, np.float64)
    if not len(X_right):
        return None
    if X_right.ndim != 2 or X_right.shape[1] != len(FEATURES):
        raise WsclocError(f"support_edges: evidence of shape {X_right.shape}, expected (n, {len(FEATURES)})")
    lo, hi = np.quantile(X_right, SUPPORT_QUANTILE, axis=0), np.quantile(X_right, 1 - SUPPORT_QUANTILE, axis=0)
    return np.where(np.asarray(WEAKER) > 0, hi, lo).tolist()


def fit_calibration(X: np.ndarray, y: np.ndarray, l2: float = 1.0) -> Calibration:
    """L2-regularised logistic regression on standardised features; with one class only, a
    constant probability (the smoothed share of positives; 0.5 with no samples at all)."""
    X, y = np.asarray(X, np.float64), np.asarray(y, np.float64)
    X = X.reshape(len(y), X.shape[-1] if X.ndim == 2 else len(FEATURES))  # no samples: (0, features)
    mean, std = X.mean(0) if len(X) else np.zeros(len(FEATURES)), X.std(0) if len(X) else np.ones(len(FEATURES))
    std = np.where(std > 1e-9, std, 1.0)
    pos = int(y.sum())
    support = support_edges(X[y.astype(bool)])
    if pos == 0 or pos == len(y):
        w, b = np.zeros(X.shape[1]), math.log((pos + 0.5) / (len(y) - pos + 0.5))
        return Calibration(w.tolist(), b, mean.tolist(), std.tolist(), len(y), pos, support=support)
    Z = (X - mean) / std

    def loss(p):
        s = Z @ p[:-1] + p[-1]
        nll = np.sum(np.logaddexp(0.0, s) - y * s)
        grad_s = 1.0 / (1.0 + np.exp(-s)) - y
        return nll + 0.5 * l2 * p[:-1] @ p[:-1], np.append(Z.T @ grad_s + l2 * p[:-1], grad_s.sum())

    res = minimize(loss, np.zeros(X.shape[1] + 1), jac=True, method="L-BFGS-B")
    return Calibration(res.x[:-1].tolist(), float(res.x[-1]), mean.tolist(), std.tolist(), len(y), pos,
                       support=support)


@dataclass
class RefinedPose:
    """One query's answer and its evidence."""

    c2w: np.ndarray  # the answer: the refined pose, or the regressor's when it fell back
    regressor_c2w: np.ndarray
    refined_c2w: np.ndarray  # the best refined pose (kept even when it fell back)
    refined: bool  # the answer is the refined pose
    accepted: bool  # the best refined pose passed PnP's checks (if not, it fell back whatever its probability)
    probability: float
    inliers: int
    matches: int
    reprojection_px: float
    agreement: float  # share of the starts with an accepted answer whose answer is the best one's
    agreeing_starts: int  # other starts that reached the best answer (within the tolerance)
    centre_spread_m: float  # first-order standard deviation of the camera centre from the inliers (metres)
    start: str  # where the best answer started: "regressor" or a kept frame's name
    reason: str  # why it fell back ("" when refined)
    seconds: dict
    # the features on which the evidence is weaker than the calibration's support edge
    # (`Calibration.weaker`); with support_weaker of them or more it fell back
    weaker: tuple = ()
    outside_support: bool = False  # fell back for that reason alone (accepted, confident enough)

    @property
    def inlier_ratio(self) -> float:
        return self.inliers / self.matches if self.matches else 0.0

    def features(self) -> np.ndarray:
        return evidence(self.inliers, self.inlier_ratio, self.reprojection_px, self.agreeing_starts,
                        self.centre_spread_m)

    def to_dict(self) -> dict:
        r = self.reprojection_px
        return {"refined": bool(self.refined), "probability": float(self.probability), "inliers": int(self.inliers),
                "matches": int(self.matches), "inlier_ratio": self.inlier_ratio,
                "reprojection_px": r if math.isfinite(r) else None, "agreement": float(self.agreement),
                "agreeing_starts": int(self.agreeing_starts),
                "centre_spread_m": float(self.centre_spread_m) if math.isfinite(self.centre_spread_m) else None,
                "start": self.start, "fell_back": (self.reason or None) if not self.refined else None,
                "weaker_than_calibration": list(self.weaker),
                "seconds": {k: round(v, 4) for k, v in self.seconds.items()}}


def evidence(inliers: int, ratio: float, reprojection_px: float, agreeing: int, centre_spread_m: float,
             ransac_px: float = 2.0) -> np.ndarray:
    reproj = reprojection_px if math.isfinite(reprojection_px) else ransac_px  # no inliers: the worst
    spread = min(centre_spread_m, MAX_SPREAD_M) if math.isfinite(centre_spread_m) else MAX_SPREAD_M
    return np.array([math.log1p(inliers), ratio, min(reproj, ransac_px), math.log1p(agreeing),
                     math.log(spread + 1e-3)], np.float64)


def centre_spread(res: MatchedPose, intrinsics: Intrinsics, width: int, units_per_metre: float) -> float:
    """`pose_spread`'s camera-centre standard deviation of an answer, in metres, for image noise
    at its median reprojection error (inf without inlier correspondences)."""
    if not res.accepted or res.inlier_points is None or len(res.inlier_points[0]) < 4:
        return math.inf
    X, xy = res.inlier_points
    K = matching_size(intrinsics, width)
    sigma = max(float(res.reprojection_px), 0.1) / float(np.sqrt(K.fx * K.fy))
    centre, _ = pose_spread(X, xy, res.c2w, sigma)
    return centre / units_per_metre


def pose_close(a: np.ndarray, b: np.ndarray, metres: float, degrees: float, units_per_metre: float) -> bool:
    return (float(np.linalg.norm(a[:3, 3] - b[:3, 3])) < metres * units_per_metre
            and rotation_distance(a[:3, :3], b[:3, :3], degrees=True) < degrees)


def _uint8(rgb: np.ndarray) -> np.ndarray:
    rgb = np.asarray(rgb)
    return rgb if rgb.dtype == np.uint8 else (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8)


def _better(a: MatchedPose, b: MatchedPose | None) -> bool:
    return b is None or (a.accepted, a.inliers) > (b.accepted, b.inliers)


class Refiner:
    """Refines queries of one camera (``intrinsics``, any size of its aspect) against a map."""

    def __init__(self, field_map: FieldMap, keyframes: Keyframes, intrinsics: Intrinsics,
                 cfg: RefineConfig | None = None, calibration: Calibration | None = None,
                 units_per_metre: float = 1.0, shared_starts: dict | None = None):
        self.map, self.keyframes, self.intrinsics = field_map, keyframes, intrinsics
        self.cfg = cfg or RefineConfig()
        self.calibration = calibration
        self.units_per_metre = float(units_per_metre)
        # the kept-frame starts of a query do not depend on the regressor: refiners of several
        # models of one map that share this dict match each query against the stored views once
        self.shared_starts = shared_starts

    def _close(self, a, b) -> bool:
        return pose_close(a, b, self.cfg.success_m, self.cfg.success_deg, self.units_per_metre)

    def _starts(self, image, regressor_c2w, exclude, retrieved):
        """Round one from every start: stored kept-frame views first (no render), then the
        regressor's start (the stored views nearest its pose, or a render there) when none of
        them placed the query, or always with ``always_regressor`` unless an answer already
        agrees with it."""
        cfg = self.cfg
        one = RenderMatchConfig(**{**asdict(cfg.match), "iterations": 1})
        key = None
        if self.shared_starts is not None:
            image = np.ascontiguousarray(image)
            key = (hashlib.sha1(image.tobytes()).hexdigest(), image.shape, exclude, retrieved, json.dumps(asdict(one)),
                   tuple(kf.name for kf in self.keyframes.frames))
        if key is not None and key in self.shared_starts:
            kept, query, draw = self.shared_starts[key]
            kept = [(n, replace(r, seconds={k: 0.0 for k in r.seconds})) for n, r in kept]  # not spent again
        else:
            query = query_features(image, self.intrinsics, one)
            near = self.keyframes.nearest(image, retrieved, exclude)
            draw = self.map.drawer(image, near[0].name if near else None)
            kept = [(kf.name, render_and_match(image, self.intrinsics, kf.c2w, draw, one, query=query,
                                               first_view=kf.view)) for kf in near]
            if key is not None:
                self.shared_starts[key] = (kept, query, draw)
        results: list[tuple[str, MatchedPose]] = list(kept)
        placed = [r for _, r in results if r.accepted]
        wanted = not placed or cfg.always_regressor
        if regressor_c2w is not None and wanted and not any(self._close(r.c2w, regressor_c2w) for r in placed):
            if cfg.render_regressor:
                small = replace(one, width=min(one.width, cfg.regressor_width))
                results.append(("regressor", render_and_match(image, self.intrinsics, regressor_c2w, draw, small,
                                                              query=query if small.width == one.width else None)))
            else:
                tried = exclude | {name for name, _ in results}
                for kf in self.keyframes.nearest_pose(regressor_c2w, cfg.regressor_views, frozenset(tried)):
                    results.append((kf.name, render_and_match(image, self.intrinsics, kf.c2w, draw, one, query=query,
                                                              first_view=kf.view)))
        return results, query, draw

    def _pooled(self, results, best: MatchedPose) -> MatchedPose | None:
        """One PnP on the inliers of every start whose answer agrees with the best: more of
        the image, and points lifted from several views, pin the pose better than one view."""
        agree = [r for _, r in results if r.accepted and r.inlier_points is not None and self._close(r.c2w, best.c2w)]
        if len(agree) < 2:
            return None
        X = np.concatenate([r.inlier_points[0] for r in agree])
        xy = np.concatenate([r.inlier_points[1] for r in agree])
        return pose_from_points(X, xy, self.intrinsics, self.cfg.match, best.c2w)

    def refine(self, image: np.ndarray, regressor_c2w: np.ndarray | None, exclude: frozenset = frozenset(),
               retrieved: int | None = None) -> RefinedPose:
        """Refine one query (H, W, 3).  ``exclude``: kept frames left out of the starts (the
        query itself, when calibrating)."""
        cfg = self.cfg
        tick = time.perf_counter()
        results, query, draw = self._starts(image, regressor_c2w, exclude,
                                            cfg.retrieved if retrieved is None else retrieved)
        best_name, best = None, None
        for name, r in results:
            if _better(r, best):
                best_name, best = name, r
        seconds = {"render": 0.0, "match": 0.0, "pnp": 0.0}
        for _, r in results:
            for k in seconds:
                seconds[k] += r.seconds.get(k, 0.0)
        if best is not None and best.accepted and cfg.pool:
            pooled = self._pooled(results, best)
            if pooled is not None:
                for k in seconds:
                    seconds[k] += pooled.seconds.get(k, 0.0)
                if pooled.accepted and pooled.inliers > best.inliers:
                    best = pooled
        if best is not None and best.accepted and cfg.polish_rounds > 0:
            polish_cfg = RenderMatchConfig(**{**asdict(cfg.match), "iterations": cfg.polish_rounds})
            p = render_and_match(image, self.intrinsics, best.c2w, draw, polish_cfg, query=query)
            for k in seconds:
                seconds[k] += p.seconds.get(k, 0.0)
            if p.accepted and p.inliers >= best.inliers:
                best = p
        raw = np.asarray(regressor_c2w if regressor_c2w is not None else (best.c2w if best else np.eye(4)), np.float64)
        if best is None:
            best = MatchedPose(raw, False, reason="no starting pose")
        # the other starts that reached the best answer; a regressor pose that a kept-frame
        # answer matched without a render counts as one
        answers = [r.c2w for _, r in results if r.accepted]
        if regressor_c2w is not None and not any(n == "regressor" for n, _ in results):
            answers.append(np.asarray(regressor_c2w))
        agreeing = max(0, int(sum(self._close(P, best.c2w) for P in answers)) - 1) if best.accepted else 0
        agreement = (agreeing + 1) / len(answers) if best.accepted else 0.0
        width = min(cfg.match.width, cfg.regressor_width) if best_name == "regressor" else cfg.match.width
        spread = centre_spread(best, self.intrinsics, width, self.units_per_metre)
        x = evidence(best.inliers, best.inlier_ratio, best.reprojection_px, agreeing, spread, cfg.match.ransac_px)
        prob = (self.calibration.probability(x) if self.calibration else float(best.accepted)) if best.accepted else 0.0
        weaker = tuple(self.calibration.weaker(x, cfg.support_min_right)) if self.calibration and best.accepted else ()
        confident = bool(best.accepted and prob >= cfg.min_probability)
        outside = confident and len(weaker) >= cfg.support_weaker
        refined = confident and not outside
        if refined:
            reason = ""
        elif not confident:
            reason = best.reason or f"confidence {prob:.2f} below {cfg.min_probability:g}"
        else:
            reason = (f"outside the calibration's support: {', '.join(weaker)} weaker than "
                      f"{100 * (1 - SUPPORT_QUANTILE):.0f} % of its right placements")
        seconds["total"] = time.perf_counter() - tick
        return RefinedPose(best.c2w if refined else raw, raw, best.c2w, refined, bool(best.accepted), prob,
                           best.inliers, best.matches, best.reprojection_px, agreement, agreeing, spread,
                           best_name or "", reason, seconds, weaker, outside)


def calibrate(refiner: Refiner, images: dict[str, np.ndarray], regressor_c2w: dict[str, np.ndarray],
              frames: int = 0) -> tuple[Calibration, list[dict]]:
    """Fit the calibration on the kept training frames, never test frames.  Each frame is placed
    three times, its own stored view left out: as a query is (its regressor pose, the kept
    frames most like it); farther from the map (its ``FARTHER_LEFT_OUT`` nearest kept frames left
    out too, so that it is placed from views as far as a sparse map's, where answers can be
    accepted and wrong);
    and as a query from elsewhere looks (the regressor pose of the kept frame facing farthest
    from it, only kept frames facing more than 60 deg away from it as starts).  Truth: the
    frame's refined pose.  Only accepted answers are fitted: the others fall back whatever the
    calibration says."""
    kfs = [kf for kf in refiner.keyframes.frames if kf.name in images and kf.name in regressor_c2w]
    if frames and len(kfs) > frames:
        kfs = [kfs[j] for j in np.linspace(0, len(kfs) - 1, frames).round().astype(int)]
    every = refiner.keyframes.frames
    facing = np.stack([kf.c2w[:3, 2] for kf in every])
    centres = np.stack([kf.c2w[:3, 3] for kf in every])
    X, y, rows = [], [], []
    for kf in kfs:
        cos = facing @ kf.c2w[:3, 2]
        far = every[int(np.argmin(cos))]
        away = frozenset(f.name for f, c in zip(every, cos) if c > math.cos(math.radians(60.0)))
        by_distance = np.argsort(np.linalg.norm(centres - kf.c2w[:3, 3], axis=1))  # itself first
        nearest = frozenset(every[j].name for j in by_distance[: FARTHER_LEFT_OUT + 1])
        for kind, res in (("query", refiner.refine(images[kf.name], regressor_c2w[kf.name], frozenset([kf.name]))),
                          ("farther", refiner.refine(images[kf.name], regressor_c2w[kf.name], nearest | {kf.name})),
                          ("elsewhere", refiner.refine(images[kf.name], regressor_c2w.get(far.name, far.c2w), away))):
            ok = bool(res.inliers > 0 and refiner._close(res.refined_c2w, kf.c2w))
            if res.accepted:
                X.append(res.features())
                y.append(ok)
            rows.append({"frame": kf.name, "kind": kind, "accepted": bool(res.accepted), "within": ok,
                         **dict(zip(FEATURES, res.features().tolist()))})
    return fit_calibration(np.array(X).reshape(len(y), len(FEATURES)), np.array(y, dtype=bool)), rows


# -- a run's refiner ------------------------------------------------------------------------------


def calibration_path(run: RunDir, model_dir: str) -> Path:
    return run.refine_dir / ("calibration_" + re.sub(r"[^A-Za-z0-9._-]+", "_", model_dir) + ".json")


def query_intrinsics(run: RunDir) -> Intrinsics:
    """The camera of the queries: the kept training frames' (the regressor assumes it too)."""
    frames = run.frames("train")
    if not frames:
        raise WsclocError(f"{run.path}: no training frames (frames.json)")
    return frames[0].intrinsics


def read_query(path, K: Intrinsics) -> np.ndarray:
    """A query image at the kept frames' working size (same aspect, checked by the regressor's reader)."""
    rgb = read_image(path)
    if rgb.shape[:2] != (K.height, K.width):
        rgb = cv2.resize(rgb, (K.width, K.height), interpolation=cv2.INTER_AREA)
    return rgb


def load_refiner(run: RunDir, localizer, cfg: RefineConfig | None = None, device=None,
                 log: Callable[[str], None] = lambda m: None, field_map: FieldMap | None = None,
                 shared_starts: dict | None = None) -> Refiner:
    """The refiner of RUN for the regressor ``localizer`` (a `wscloc.pose.localize.Localizer`):
    the run's radiance field, its kept frames' stored views, and the calibration, read from
    RUN/refine/ when it was fitted for this field, model and configuration, else fitted on the
    kept training frames and written there."""
    cfg = cfg or RefineConfig()
    field_map = field_map or FieldMap(NerfRenderer.load(run, device=device))
    K = query_intrinsics(run)
    train = {f.name: f for f in run.frames("train")}
    images = {n: read_image(run.image_path(train[n])) for n in map_frames(run, field_map.names)}
    keyframes = _stored_views(run, field_map, images, matching_size(K, cfg.match.width))
    meta = localizer.meta
    upm = float(meta.get("units_per_metre") or 1.0)
    refiner = Refiner(field_map, keyframes, K, cfg, None, upm, shared_starts)
    model_dir = meta.get("model_dir") or "pose"
    samples_cfg = {k: v for k, v in asdict(cfg).items() if k not in DECISION_FIELDS}  # what changes the samples
    key = {"model_dir": model_dir, "model_steps": meta.get("steps"), "config": samples_cfg,
           "field": str(latest_checkpoint(run.nerf_dir) or ""),
           "units_per_metre": upm, "features": list(FEATURES), "samples": list(CALIBRATION_KINDS),
           "map_frames": [kf.name for kf in keyframes.frames]}
    path = calibration_path(run, model_dir)
    stored = read_json(path) if path.is_file() else None
    if stored and stored.get("key") == _jsonable(key):
        refiner.calibration = Calibration.from_dict(stored["calibration"])
        return refiner
    names = [kf.name for kf in keyframes.frames]
    log(f"refine: fitting the confidence calibration on {len(names)} kept training frames (once per model)")
    preds = localizer.predict_images([images[n] for n in names])
    refiner.calibration, rows = calibrate(refiner, images, dict(zip(names, preds)), cfg.calibration_frames)
    atomic_write_json(path, _jsonable({"key": key, "calibration": refiner.calibration.to_dict(), "samples": rows,
                                       "what": "logistic regression of 'within success_m / success_deg of the "
                                               "refined label' on the answer's evidence, on kept training frames"}))
    return refiner


def map_frames(run: RunDir, names) -> list[str]:
    """The kept frames of ``names`` (the field's) whose views the map may store: those with a
    refined label of a verified status.  An interpolated label was never verified, and a frame
    the refined labels dropped is in the field only at its unverified guess: their views would
    place queries as wrongly as they are."""
    train = {f.name for f in run.frames("train")}
    refined = run.labels_dir("refined")
    if find_model(refined):
        status, labelled = label_status(refined), set(read_colmap_poses(refined))
    else:
        status, labelled = {}, set(names)
    return [n for n in names if n in train and n in labelled and status.get(n, "given") in MAP_STATUSES]


def _stored_views(run: RunDir, field_map: FieldMap, images: dict, K: Intrinsics) -> Keyframes:
    """The kept frames' stored views; their depth renders are kept in RUN/refine/ for the
    field's checkpoint and reused (they cost a render each)."""
    ckpt = str(latest_checkpoint(run.nerf_dir) or "") if isinstance(field_map.renderer, NerfRenderer) else ""
    path = run.refine_dir / f"depth_{K.width}x{K.height}.npz"
    depths = None
    if ckpt and path.is_file():
        with np.load(path) as z:
            if str(z["checkpoint"]) == ckpt:
                depths = {str(n): d for n, d in zip(z["names"], z["depth"])}
    keyframes = Keyframes.build(field_map, images, K, depths)
    if ckpt and depths is None:
        atomic_save_npz(path, checkpoint=np.array(ckpt), names=np.array([f.name for f in keyframes.frames]),
                        depth=np.stack([f.view.depth for f in keyframes.frames]).astype(np.float32))
    return keyframes


def _jsonable(obj):
    return json.loads(json.dumps(obj, default=lambda o: o.tolist() if isinstance(o, np.ndarray) else str(o)))
