"""Two-view geometry: epipolar constraint, Sampson error, translation under a known rotation,
viewing rays and where they meet.

Unlike the rest of `wscloc.geometry` these are numpy only (float64): they serve robust fitting
(RANSAC loops, least squares on inliers), never a differentiable graph.

The relative motion of two cameras is written x_b = R x_a + t (camera a's coordinates to camera
b's); its essential matrix E = [t]x R satisfies y_b^T E y_a = 0 for matched normalised image
points, and F = K_b^-T E K_a^-1 the same for pixels.
"""

from __future__ import annotations

import math

import numpy as np

from .lie import so3_exp
from .rotations import hat


def homogeneous(xy: np.ndarray) -> np.ndarray:
    """Image points (M, 2) -> (M, 3) float64 (x, y, 1); for normalised image points these are
    their viewing rays in camera coordinates."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    return np.concatenate([xy, np.ones((len(xy), 1))], 1)


def essential_from_motion(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Essential matrix (3, 3) E = [t]x R of the motion x_b = R x_a + t (R (3, 3), t (3,))."""
    return hat(t) @ R


def fundamental_from_poses(K1: np.ndarray, c2w1: np.ndarray, K2: np.ndarray, c2w2: np.ndarray) -> np.ndarray:
    """Fundamental matrix F (3, 3) with x2^T F x1 = 0 for pixels x1 in camera 1, x2 in camera 2.

    K1, K2: (3, 3); c2w1, c2w2: (4, 4) camera-to-world, OpenCV axes.
    """
    R1, t1 = c2w1[:3, :3], c2w1[:3, 3]
    R2, t2 = c2w2[:3, :3], c2w2[:3, 3]
    R21 = R2.T @ R1  # camera 1 -> camera 2
    t21 = R2.T @ (t1 - t2)
    E = essential_from_motion(R21, t21)
    return np.linalg.inv(K2).T @ E @ np.linalg.inv(K1)


def sampson_terms(F: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The two parts of the Sampson error of x2^T F x1 = 0 for homogeneous points x1, x2 (M, 3)
    (`homogeneous`): (residual x2^T F x1 (M,), denominator (M,)), error = |residual| / denominator.

    Returned apart because a least-squares fit of F's parameters reweights its linear residuals by
    the denominator (`translation_given_rotation`)."""
    Fx1 = x1 @ F.T
    Ftx2 = x2 @ F
    r = np.sum(x2 * Fx1, 1)
    den = Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2
    return r, np.sqrt(np.maximum(den, 1e-300))


def sampson_distances(F: np.ndarray, xy1: np.ndarray, xy2: np.ndarray) -> np.ndarray:
    """Sampson distance (M,) of matched points xy1, xy2 (M, 2): the first-order geometric error of
    x2^T F x1 = 0, in pixels for a fundamental matrix, normalised units for an essential one."""
    r, den = sampson_terms(F, homogeneous(xy1), homogeneous(xy2))
    return np.abs(r) / den


def epipolar_distances(F: np.ndarray, xy1: np.ndarray, xy2: np.ndarray) -> np.ndarray:
    """Symmetric point-to-epipolar-line distance in pixels, (M,), for matched pixels
    xy1, xy2 (M, 2): the mean of the distance of x2 to F x1 and of x1 to F^T x2."""
    x1, x2 = homogeneous(xy1), homogeneous(xy2)
    l2 = x1 @ F.T  # lines in image 2
    l1 = x2 @ F  # lines in image 1
    r = np.abs(np.sum(x2 * l2, 1))
    d2 = r / np.maximum(np.hypot(l2[:, 0], l2[:, 1]), 1e-300)
    d1 = r / np.maximum(np.hypot(l1[:, 0], l1[:, 1]), 1e-300)
    return 0.5 * (d1 + d2)


def translation_given_rotation(R: np.ndarray, y_a: np.ndarray, y_b: np.ndarray, max_err: float,
                               iterations: int = 500, seed: int = 0) -> tuple[np.ndarray | None, np.ndarray, float]:
    """Unit direction t (3,) of x_b = R x_a + t (camera a to camera b) when the rotation R (3, 3)
    is known.

    y_a, y_b: (M, 2) matched undistorted normalised image points.  Each match constrains t
    linearly, t . ((R y_a) x y_b) = 0, so two matches give a hypothesis: 2-point RANSAC on
    the Sampson error of E = [t]x R (normalised units, ``max_err`` = pixels / focal), the
    inliers refined by least squares, the sign chosen to put them in front of both cameras.
    Returns (t (3,) or None, inlier mask (M,), the standard deviation of t's direction in
    radians, from the inliers' residuals (first order; inf when they leave it free))."""
    M = len(y_a)
    none = (None, np.zeros(M, dtype=bool), math.inf)
    if M < 2:
        return none
    ya, yb = homogeneous(y_a), homogeneous(y_b)
    ra = ya @ np.asarray(R, np.float64).T  # R y_a
    # Row i . t = y_b^T E y_a of match i, the Sampson residual; kept in this form because the
    # hypotheses and the least-squares fit solve for t in it.
    W = np.cross(ra, yb)

    def sampson_scale(t: np.ndarray) -> np.ndarray:  # Sampson error = |W t| / this
        return sampson_terms(essential_from_motion(R, t), ya, yb)[1]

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
    """How far (radians, root sum of squares over the three axes) the direction t (3,) fitted
    under a fixed rotation R (3, 3) (`translation_given_rotation`, on its inliers y_a, y_b
    (M, 2)) turns when R is off by ``rotation_std_deg`` about each axis: at low parallax a small
    rotation error moves the fitted translation a lot."""
    ya, yb = homogeneous(y_a), homogeneous(y_b)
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
    y_a, y_b (M, 2) of cameras related by x_b = R x_a + t (R (3, 3)); 0 for none."""
    if len(y_a) == 0:
        return 0.0
    ra, rb = homogeneous(y_a) @ np.asarray(R, np.float64).T, homogeneous(y_b)
    cos = np.sum(ra * rb, 1) / np.linalg.norm(ra, axis=1) / np.linalg.norm(rb, axis=1)
    return float(np.degrees(np.median(np.arccos(np.clip(cos, -1.0, 1.0)))))


def closest_point_to_rays(origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The point nearest (least squares) to the rays o_i + s d_i, origins and directions (K, 3),
    K >= 2, not all parallel.  Returns (point (3,), s_i of the foot of the point on each ray
    (K,), distance of the point from each ray (K,))."""
    o = np.asarray(origins, np.float64)
    d = np.asarray(directions, np.float64)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    P = np.eye(3)[None] - d[:, :, None] * d[:, None, :]  # projectors onto each ray's normal plane
    x = np.linalg.solve(P.sum(0), np.einsum("kij,kj->i", P, o))
    along = np.sum((x - o) * d, 1)
    gap = np.linalg.norm(x - (o + along[:, None] * d), axis=1)
    return x, along, gap


def closest_point_uncertainty(directions: np.ndarray, along: np.ndarray, direction_std: np.ndarray) -> float:
    """How far (1 sigma, along its worst-determined direction) the point where rays meet
    (`closest_point_to_rays`) may be off, given each ray's direction uncertainty.

    directions (K, 3); along (K,): the distance of the point along each ray; direction_std (K,):
    each direction's standard deviation in radians.  Nearly parallel rays leave the point free
    along them: inf when they are exactly parallel."""
    info = np.zeros((3, 3))
    for d, a, sd in zip(directions, along, direction_std):
        d = d / np.linalg.norm(d)
        info += (np.eye(3) - np.outer(d, d)) / max(abs(a) * sd, 1e-300) ** 2
    ev = np.linalg.eigvalsh(info)
    return math.sqrt(1.0 / ev[0]) if ev[0] > 0 else math.inf
