"""Similarity alignment of point sets (Umeyama 1991) and of camera trajectories, and the
per-pose errors left after it.

Rotation error is the angle of R_gt^T R_est, computed as atan2(sin, cos) of its parts, which
stays accurate for tiny errors where arccos((trace - 1) / 2) loses half the digits.
Translation error is the distance between camera centres (docs/CONVENTIONS.md, "Evaluation").
Works on numpy arrays and torch tensors; batched over leading dimensions.
"""

from __future__ import annotations

import numpy as np

from ..errors import WsclocError
from . import _backend as B
from .lie import pose_from_rt
from .rotations import rotation_distance

# Second singular value of the centred source points, relative to the first, below which the
# set is treated as collinear (rotation about the line undetermined).
_COLLINEAR_RTOL = 1e-9


def _check_point_sets(src, dst, what: str) -> None:
    s, d = B.to_numpy(src), B.to_numpy(dst)
    if s.ndim < 2 or s.shape[-1] != 3 or s.shape != d.shape:
        raise WsclocError(
            f"{what}: expected two point sets of the same shape (..., N, 3), got {s.shape} and {d.shape}"
        )
    n = s.shape[-2]
    if n < 3:
        raise WsclocError(f"{what}: need at least 3 corresponding points, got {n}")
    if not (np.all(np.isfinite(s)) and np.all(np.isfinite(d))):
        raise WsclocError(f"{what}: points contain NaN or infinite coordinates")
    for name, pts in (("source", s), ("target", d)):
        centred = pts - pts.mean(-2, keepdims=True)
        sv = np.linalg.svd(centred.reshape(-1, n, 3), compute_uv=False)
        bad = sv[:, 1] <= _COLLINEAR_RTOL * np.maximum(sv[:, 0], np.finfo(np.float64).tiny)
        if np.any(bad):
            kind = "coincide" if np.any(sv[bad, 0] == 0) else "are collinear"
            raise WsclocError(
                f"{what}: the {name} points {kind} ({n} points, singular values "
                f"{np.round(sv[np.argmax(bad)], 12).tolist()}); a similarity is not determined"
            )


def umeyama(src, dst, with_scale: bool = True, what: str = "umeyama alignment"):
    """Least-squares similarity with dst ~ s R src + t (Umeyama 1991).

    src, dst: (..., N, 3) corresponding points, N >= 3, not collinear.
    Returns (s (...), R (..., 3, 3), t (..., 3)); s = 1 when ``with_scale`` is False.
    Unbatched numpy inputs give a float s.  Raises WsclocError (prefixed with ``what``) for
    fewer than 3 points, non-finite values or degenerate (coincident / collinear) sets.
    """
    src, dst = B.common(src, dst)
    _check_point_sets(src, dst, what)
    xp = B.xp_of(src)
    mu_s, mu_d = src.mean(-2), dst.mean(-2)
    X, Y = src - mu_s[..., None, :], dst - mu_d[..., None, :]
    n = src.shape[-2]
    cov = xp.swapaxes(Y, -1, -2) @ X / n  # (..., 3, 3) = E[y x^T]
    U, D, Vh = xp.linalg.svd(cov)
    d = xp.linalg.det(U) * xp.linalg.det(Vh)
    ones = xp.ones_like(d)
    S = xp.stack([ones, ones, xp.where(d < 0, -ones, ones)], -1)
    R = (U * S[..., None, :]) @ Vh
    if with_scale:
        var_s = (X * X).sum((-1, -2)) / n
        s = (D * S).sum(-1) / var_s
    else:
        s = ones
    t = mu_d - s[..., None] * (R @ mu_s[..., None])[..., 0]
    if not B.is_torch(s) and np.ndim(s) == 0:
        s = float(s)
    return s, R, t


def align_poses_sim3(c2w, s, R, t):
    """Map camera-to-world poses (..., 4, 4) through the similarity x -> s R x + t.

    The rotation becomes R @ R_c and the centre s R c + t; the result is again a rigid c2w
    (the scale moves the cameras, it does not enter the rotation block)."""
    c2w, s, R, t = B.common(c2w, s, R, t)
    Rc, c = c2w[..., :3, :3], c2w[..., :3, 3]
    centre = s[..., None] * (R @ c[..., None])[..., 0] + t
    return pose_from_rt(R @ Rc, centre)


def pose_errors(est_c2w, gt_c2w):
    """Per-pose errors of camera-to-world poses (..., 4, 4) (broadcast).

    Returns (trans_err (...), rot_err_deg (...)): ||c_est - c_gt|| in scene units and the
    rotation angle of R_gt^T R_est in degrees.  Same array kind as the inputs.
    """
    est, gt = B.common(est_c2w, gt_c2w)
    xp = B.xp_of(est)
    d = est[..., :3, 3] - gt[..., :3, 3]
    trans = xp.sqrt((d * d).sum(-1))
    rot = rotation_distance(gt[..., :3, :3], est[..., :3, :3], degrees=True)
    return trans, rot


def consistent_frames(est_c2w, gt_c2w, max_trans: float, max_rot_deg: float, hypotheses: int = 300,
                      seed: int = 0) -> np.ndarray:
    """(N,) bool: the largest set of poses that ONE similarity maps onto ground truth within
    ``max_trans`` (ground-truth units) and ``max_rot_deg``; RANSAC over triples of camera
    centres, then a refit on the winning set.

    For labels (or a reference) in which a part of the poses is consistent and the rest is
    placed wrongly as a block, the least-squares fit on all of them fits neither; this one
    fits the larger part.  All True when no triple gives a sound similarity."""
    est = np.asarray(B.to_numpy(est_c2w), dtype=np.float64)
    gt = np.asarray(B.to_numpy(gt_c2w), dtype=np.float64)
    n = len(est)
    everything = np.ones(n, bool)
    if n < 3:
        return everything
    rng = np.random.default_rng(seed)
    triples = np.array([rng.choice(n, 3, replace=False) for _ in range(hypotheses)])
    src, dst = est[triples, :3, 3], gt[triples, :3, 3]

    def spread(p):  # second / first singular value of each centred triple
        sv = np.linalg.svd(p - p.mean(-2, keepdims=True), compute_uv=False)
        return sv[:, 1] / np.maximum(sv[:, 0], np.finfo(np.float64).tiny)

    sound = (spread(src) > 1e-3) & (spread(dst) > 1e-3)
    if not sound.any():
        return everything

    def within(s, R, t):
        trans, rot = pose_errors(align_poses_sim3(est[None], s, R, t), gt[None])
        return (trans < max_trans) & (rot < max_rot_deg)

    s, R, t = umeyama(src[sound], dst[sound])
    votes = within(s[:, None], R[:, None], t[:, None])
    best = votes[np.argmax(votes.sum(1))]
    if best.sum() < 3:
        return everything
    try:
        s, R, t = umeyama(est[best, :3, 3], gt[best, :3, 3])
    except WsclocError:  # the winning set is degenerate: keep the triple's verdict
        return best
    refit = within(s, R, t)[0]
    return refit if refit.sum() >= best.sum() else best
