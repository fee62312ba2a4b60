"""Render-and-match: place an image against a map that can render colour and depth.

From a starting pose, render the map there, match SIFT between the image and the render,
lift the render's matched keypoints to 3D with its depth, and solve the absolute pose with
PnP in RANSAC (OpenCV), refined by Levenberg-Marquardt on the inliers.  Repeat from the new
pose until it stops moving.  The answer carries its evidence (inliers, inlier ratio,
reprojection error), so a caller can accept it or not.

One component for every caller: the NeRF stage completes the labels of frames SfM did not
register with it, and localisation can refine a regressor's answer with it.  The map is any
callable ``render(c2w, intrinsics) -> RenderedView``: a trained WFT-NeRF
(`wscloc.nerf.api.NerfRenderer`), or an exact synthetic renderer in the tests.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import cv2
import numpy as np

from .features import Keypoints, create_sift, extract_sift, match_descriptors
from .geometry import axis_angle_to_matrix, so3_log
from .geometry.camera import Intrinsics, pixels_to_normalised


@dataclass
class RenderedView:
    """A render at a pose: colour (H, W, 3) float in [0, 1] or uint8, z-depth (H, W) in the
    map's units, NaN where the map holds nothing; ``features``, its SIFT when already known."""

    rgb: np.ndarray
    depth: np.ndarray
    features: Keypoints | None = None


Render = Callable[[np.ndarray, Intrinsics], RenderedView]


@dataclass
class RenderMatchConfig:
    """Settings of `render_and_match`."""

    width: int = 160  # render and match at most this wide (the image is area-downsampled to it)
    iterations: int = 4  # render / match / PnP rounds at most
    ratio: float = 0.8  # Lowe's ratio test
    ransac_px: float = 2.0  # PnP RANSAC inlier threshold at the matching resolution
    min_inliers: int = 25  # a pose with fewer inliers is not accepted
    min_inlier_ratio: float = 0.3  # ... nor one with a smaller share of the matches
    max_depth_jump: float = 0.05  # relative depth spread in a keypoint's 3x3 window: an edge, not lifted
    stop_deg: float = 0.05  # converged when a round turns the pose by less than this ...
    stop_shift: float = 1e-3  # ... and moves it by less than this fraction of the median depth


@dataclass
class MatchedPose:
    """The outcome of `render_and_match`: the pose (c2w, the map's frame) and its evidence."""

    c2w: np.ndarray
    accepted: bool
    inliers: int = 0
    matches: int = 0
    reprojection_px: float = float("nan")  # median over the inliers, at the matching resolution
    rounds: int = 0
    reason: str = ""  # why the pose was not accepted ("" when it was)
    steps: list = field(default_factory=list)  # per round: (rotation deg, shift / median depth)
    seconds: dict = field(default_factory=lambda: {"render": 0.0, "match": 0.0, "pnp": 0.0})  # where the time went
    # the inlier correspondences: map points (M, 3) and the image's normalised points (M, 2)
    inlier_points: tuple | None = None

    @property
    def inlier_ratio(self) -> float:
        return self.inliers / self.matches if self.matches else 0.0

    def to_dict(self) -> dict:
        return {"accepted": self.accepted, "inliers": self.inliers, "matches": self.matches,
                "inlier_ratio": self.inlier_ratio, "reprojection_px": self.reprojection_px,
                "rounds": self.rounds, "reason": self.reason}


def matching_size(intrinsics: Intrinsics, width: int) -> Intrinsics:
    """The intrinsics at which to render and match: at most ``width`` pixels wide."""
    if intrinsics.width <= width:
        return intrinsics
    w = int(width)
    h = max(1, int(round(intrinsics.height * w / intrinsics.width)))
    return intrinsics.scaled(w, h)


def _as_uint8(rgb: np.ndarray) -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.dtype == np.uint8:
        return rgb
    return (np.clip(rgb, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def _resized(image: np.ndarray, K: Intrinsics) -> np.ndarray:
    image = _as_uint8(image)
    if image.shape[:2] == (K.height, K.width):
        return image
    return cv2.resize(image, (K.width, K.height), interpolation=cv2.INTER_AREA)


def window_depth(depth_at: Callable[[np.ndarray], np.ndarray], uv: np.ndarray, K: Intrinsics) -> np.ndarray:
    """A depth image (H, W) of camera ``K`` known only in the 3 x 3 windows around pixels uv
    (M, 2), NaN elsewhere: what `lift_pixels` reads to lift those pixels, for a fraction of the rays
    of a full render.  ``depth_at`` maps integer pixels (P, 2) to their z-depths (P,)."""
    u = np.clip(np.round(uv[:, 0]).astype(int), 1, K.width - 2)
    v = np.clip(np.round(uv[:, 1]).astype(int), 1, K.height - 2)
    pix = np.unique(np.stack([np.concatenate([u + du for dv in (-1, 0, 1) for du in (-1, 0, 1)]),
                              np.concatenate([v + dv for dv in (-1, 0, 1) for du in (-1, 0, 1)])], 1), axis=0)
    out = np.full((K.height, K.width), np.nan)
    if len(pix):
        out[pix[:, 1], pix[:, 0]] = depth_at(pix.astype(np.float64))
    return out


def lift_pixels(depth: np.ndarray, K: Intrinsics, c2w: np.ndarray, uv: np.ndarray, max_jump: float):
    """World points (M, 3) of pixels uv (M, 2) of a view at ``c2w`` from its z-depth image
    ``depth`` (H, W), and the mask of the pixels that could be lifted (depth known and smooth
    around the pixel)."""
    H, W = depth.shape
    u = np.clip(np.round(uv[:, 0]).astype(int), 1, W - 2)
    v = np.clip(np.round(uv[:, 1]).astype(int), 1, H - 2)
    win = np.stack([depth[v + dv, u + du] for dv in (-1, 0, 1) for du in (-1, 0, 1)], -1)
    z = depth[v, u]
    ok = np.all(np.isfinite(win), axis=1) & (z > 0)
    spread = np.where(ok[:, None], win, 0.0)  # only windows whose depths are all known count
    ok &= (spread.max(axis=1) - spread.min(axis=1)) <= max_jump * np.abs(np.where(ok, z, 0.0))
    xy = pixels_to_normalised(uv, K.K, K.dist)
    pc = np.concatenate([xy * z[:, None], z[:, None]], 1)
    return pc @ c2w[:3, :3].T + c2w[:3, 3], ok


def _pnp(X: np.ndarray, xy: np.ndarray, f: float, cfg: RenderMatchConfig):
    """PnP RANSAC + LM on normalised image points; (c2w, inlier mask) or None."""
    obj = np.ascontiguousarray(X, dtype=np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(xy, dtype=np.float64).reshape(-1, 1, 2)
    eye = np.eye(3)
    ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, eye, None, iterationsCount=1000,
                                             reprojectionError=cfg.ransac_px / f, confidence=0.9999,
                                             flags=cv2.SOLVEPNP_EPNP)
    if not ok or inl is None or len(inl) < 6:
        return None
    idx = inl.reshape(-1)
    rvec, tvec = cv2.solvePnPRefineLM(obj[idx], img[idx], eye, None, rvec, tvec)
    R, _ = cv2.Rodrigues(rvec)
    c2w = np.eye(4)
    c2w[:3, :3] = R.T
    c2w[:3, 3] = -R.T @ tvec.reshape(3)
    # inliers and error under the refined pose
    pc = (X - c2w[:3, 3]) @ c2w[:3, :3]
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = pc[:, :2] / pc[:, 2:3]
    err = np.linalg.norm(proj - xy, axis=1) * f
    mask = (pc[:, 2] > 0) & (err <= cfg.ransac_px)
    return c2w, mask, err


def pose_from_points(X: np.ndarray, xy: np.ndarray, intrinsics: Intrinsics, cfg: RenderMatchConfig | None = None,
                     c2w0: np.ndarray | None = None) -> MatchedPose:
    """PnP RANSAC + LM on given correspondences: map points X (M, 3), normalised image points
    xy (M, 2) of an image taken with ``intrinsics`` (pooled from several `render_and_match`
    answers' ``inlier_points``); the same acceptance as `render_and_match`."""
    cfg = cfg or RenderMatchConfig()
    K = matching_size(intrinsics, cfg.width)
    tick = time.perf_counter()
    solved = _pnp(X, xy, math.sqrt(K.fx * K.fy), cfg) if len(X) >= 6 else None
    seconds = {"render": 0.0, "match": 0.0, "pnp": time.perf_counter() - tick}
    if solved is None:
        c2w = np.eye(4) if c2w0 is None else np.asarray(c2w0, np.float64)
        return MatchedPose(c2w, False, matches=len(X), reason=f"PnP RANSAC found no pose ({len(X)} points)", seconds=seconds)
    c2w, inl, err = solved
    n_in = int(inl.sum())
    accepted = n_in >= cfg.min_inliers and n_in >= cfg.min_inlier_ratio * len(X)
    return MatchedPose(c2w, accepted, n_in, len(X), float(np.median(err[inl])) if n_in else float("nan"), 1,
                       "" if accepted else f"{n_in} PnP inliers of {len(X)} points", seconds=seconds,
                       inlier_points=(X[inl], xy[inl]))


def query_features(image: np.ndarray, intrinsics: Intrinsics, cfg: RenderMatchConfig | None = None) -> Keypoints:
    """SIFT of ``image`` at the matching size: computed once when one image is matched from
    several starting poses."""
    cfg = cfg or RenderMatchConfig()
    return extract_sift(_resized(image, matching_size(intrinsics, cfg.width)))


def render_and_match(image: np.ndarray, intrinsics: Intrinsics, c2w0: np.ndarray, render: Render,
                     cfg: RenderMatchConfig | None = None, *, query: Keypoints | None = None,
                     first_view: RenderedView | None = None) -> MatchedPose:
    """Place ``image`` (H, W, 3), taken with ``intrinsics``, starting from the rigid c2w
    ``c2w0`` (4, 4) in the map's frame (see the module docstring).  ``query``: the image's
    `query_features`, when the caller has them.  ``first_view``: what the map shows at
    ``c2w0`` at the matching size, when the caller has it (a stored view of a mapped frame:
    its real image with the map's depth), used for the first round instead of a render."""
    cfg = cfg or RenderMatchConfig()
    K = matching_size(intrinsics, cfg.width)
    f = math.sqrt(K.fx * K.fy)
    sift = create_sift()
    tick = time.perf_counter()
    if query is None:
        query = extract_sift(_resized(image, K), detector=sift)
    seconds = {"render": 0.0, "match": time.perf_counter() - tick, "pnp": 0.0}
    if len(query.xy) < cfg.min_inliers:
        return MatchedPose(np.asarray(c2w0, np.float64), False, reason=f"only {len(query.xy)} SIFT keypoints in the image",
                           seconds=seconds)
    xy_query = pixels_to_normalised(query.xy, K.K, K.dist)
    c2w = np.asarray(c2w0, dtype=np.float64).copy()
    best = MatchedPose(c2w.copy(), False, reason="no round ran", seconds=seconds)
    for rnd in range(1, cfg.iterations + 1):
        tick = time.perf_counter()
        view = first_view if rnd == 1 and first_view is not None else render(c2w, K)
        seconds["render"] += time.perf_counter() - tick
        tick = time.perf_counter()
        rk = view.features if view.features is not None else extract_sift(_resized(view.rgb, K), detector=sift)
        m = match_descriptors(query.descriptors, rk.descriptors, ratio=cfg.ratio)
        seconds["match"] += time.perf_counter() - tick
        if len(m) < cfg.min_inliers:
            best.reason = best.reason if best.accepted else f"{len(m)} SIFT matches with the render (round {rnd})"
            break
        X, ok = lift_pixels(view.depth, K, c2w, rk.xy[m[:, 1]].astype(np.float64), cfg.max_depth_jump)
        m, X = m[ok], X[ok]
        if len(m) < cfg.min_inliers:
            best.reason = best.reason if best.accepted else f"{len(m)} matches with rendered depth (round {rnd})"
            break
        tick = time.perf_counter()
        solved = _pnp(X, xy_query[m[:, 0]], f, cfg)
        seconds["pnp"] += time.perf_counter() - tick
        if solved is None:
            best.reason = best.reason if best.accepted else f"PnP RANSAC found no pose (round {rnd}, {len(m)} matches)"
            break
        new, inl, err = solved
        n_in = int(inl.sum())
        rot = math.degrees(float(np.linalg.norm(np.asarray(so3_log(c2w[:3, :3].T @ new[:3, :3])))))
        depth = float(np.nanmedian(view.depth)) if np.isfinite(view.depth).any() else 1.0
        shift = float(np.linalg.norm(new[:3, 3] - c2w[:3, 3])) / max(depth, 1e-12)
        accepted = n_in >= cfg.min_inliers and n_in >= cfg.min_inlier_ratio * len(m)
        cand = MatchedPose(new, accepted, n_in, len(m), float(np.median(err[inl])) if n_in else float("nan"), rnd,
                           "" if accepted else f"{n_in} PnP inliers of {len(m)} matches", best.steps + [(rot, shift)],
                           seconds, (X[inl], xy_query[m[inl, 0]]))
        if best.accepted and n_in < best.inliers:  # a worse round: keep the better pose
            break
        best = cand
        c2w = new
        if rot < cfg.stop_deg and shift < cfg.stop_shift:
            break
    return best


def pose_spread(X: np.ndarray, xy: np.ndarray, c2w: np.ndarray, sigma: float) -> tuple[float, float]:
    """How well the correspondences determine a pose: the standard deviation of the camera
    centre (the map's units) and of the rotation (deg), to first order, for image noise
    ``sigma`` (normalised units) on the points X (M, 3) -> xy (M, 2) at the pose ``c2w``.

    Many inliers can still leave a pose loose: points bunched in a corner of the image, or
    all far away, fix the rotation but hardly the position along the view."""
    R = c2w[:3, :3].T
    t = -R @ c2w[:3, 3]

    def project(delta: np.ndarray) -> np.ndarray:  # rotation and translation change in the camera frame
        dR = np.asarray(axis_angle_to_matrix(delta[:3]))
        pc = X @ (dR @ R).T + (dR @ t + delta[3:])
        return (pc[:, :2] / pc[:, 2:3]).ravel()

    eps = 1e-6
    base = project(np.zeros(6))
    J = np.stack([(project(eps * e) - base) / eps for e in np.eye(6)], 1)
    cov = sigma ** 2 * np.linalg.pinv(J.T @ J)
    centre = R.T @ cov[3:, 3:] @ R  # the centre -R^T t moves as the translation does, to first order
    return float(np.sqrt(np.trace(centre))), float(np.degrees(np.sqrt(np.trace(cov[:3, :3]))))
