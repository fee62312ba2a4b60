"""Pose error metrics: translation distance, rotation angle, summaries, Sim(3)-aligned errors.

Rotation error is the angle of R_gt^T R_est (METHOD.md), computed as atan2(sin, cos) of its
parts, which stays accurate for tiny errors where arccos((trace - 1) / 2) loses half the
digits.  Translation error is the distance between camera centres.
"""

from __future__ import annotations

import numpy as np

from . import _backend as B
from .align import align_poses_sim3, umeyama
from .rotations import rotation_distance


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


def summarize_errors(trans_err, rot_err_deg) -> dict:
    """Median and mean of translation and rotation errors (any shape, flattened).

    Returns {"count", "trans_median", "trans_mean", "rot_median_deg", "rot_mean_deg"} as
    Python numbers; with no errors the statistics are NaN.  Infinite errors (e.g. a failed
    localisation counted as inf) are kept, so they raise the median as they should.
    """
    t = np.asarray(B.to_numpy(trans_err), dtype=np.float64).ravel()
    r = np.asarray(B.to_numpy(rot_err_deg), dtype=np.float64).ravel()
    if t.shape != r.shape:
        raise ValueError(f"{t.size} translation errors but {r.size} rotation errors")
    if t.size == 0:
        nan = float("nan")
        return {"count": 0, "trans_median": nan, "trans_mean": nan, "rot_median_deg": nan, "rot_mean_deg": nan}
    return {
        "count": int(t.size),
        "trans_median": float(np.median(t)),
        "trans_mean": float(np.mean(t)),
        "rot_median_deg": float(np.median(r)),
        "rot_mean_deg": float(np.mean(r)),
    }


def aligned_pose_errors(est_c2w, gt_c2w, fit_mask=None, eval_mask=None, with_scale: bool = True) -> dict:
    """Align estimated poses to ground truth with one Sim(3) and report the errors.

    est_c2w, gt_c2w: (N, 4, 4) corresponding camera-to-world poses (e.g. SfM labels and
    ground truth).  The similarity is Umeyama on camera centres of the frames in ``fit_mask``
    (bool (N,), default all; pass training frames only for the BARF protocol); it is then
    applied to every estimated pose.  The summary covers ``eval_mask`` (default all).

    Returns a dict with numpy float64 values:
      "trans_err" (N,), "rot_err_deg" (N,)   errors of every aligned pose,
      "summary"                              summarize_errors over eval_mask,
      "sim3"                                 (s, R (3, 3), t (3,)): gt ~ s R est + t,
      "aligned_c2w" (N, 4, 4)                the aligned estimated poses.
    Raises WsclocError when fewer than 3 fit frames remain or their centres are degenerate.
    """
    est = np.asarray(B.to_numpy(est_c2w), dtype=np.float64)
    gt = np.asarray(B.to_numpy(gt_c2w), dtype=np.float64)
    if est.shape != gt.shape or est.ndim != 3 or est.shape[1:] != (4, 4):
        raise ValueError(f"expected two (N, 4, 4) pose arrays, got {est.shape} and {gt.shape}")
    n = est.shape[0]
    fit = np.ones(n, bool) if fit_mask is None else np.asarray(B.to_numpy(fit_mask), bool)
    ev = np.ones(n, bool) if eval_mask is None else np.asarray(B.to_numpy(eval_mask), bool)
    if fit.shape != (n,) or ev.shape != (n,):
        raise ValueError(f"masks must have shape ({n},), got {fit.shape} and {ev.shape}")
    s, R, t = umeyama(
        est[fit, :3, 3], gt[fit, :3, 3], with_scale=with_scale,
        what=f"aligning {int(fit.sum())} estimated camera centres to ground truth",
    )
    aligned = align_poses_sim3(est, s, R, t)
    trans, rot = pose_errors(aligned, gt)
    return {
        "trans_err": trans,
        "rot_err_deg": rot,
        "summary": summarize_errors(trans[ev], rot[ev]),
        "sim3": (float(s), R, t),
        "aligned_c2w": aligned,
    }


_RETRIEVAL_DEG_PER_M = 20.0  # retrieval oracle: 1 m of translation error weighs as 20 deg of rotation


def split_coverage(query_c2w, ref_c2w) -> dict:
    """How far query poses (e.g. the test split) are from reference poses (e.g. the kept
    training frames), in one frame (ground truth): what decides whether a pose regressor,
    which interpolates between the poses it was trained on, can reach them.

    Returns medians over the queries (Python floats): "nearest_m", the distance to the
    nearest reference centre; "nearest_deg", the angle to the nearest reference rotation
    (each minimised on its own); and "retrieval_m" / "retrieval_deg", the errors of the
    best guess by retrieval, the reference pose with the least translation error plus rotation
    error at 1 m per 20 degrees (an oracle retrieval: what the closest training pose
    would score as an answer).  Uses pose_errors for all pairs."""
    q = np.asarray(B.to_numpy(query_c2w), dtype=np.float64)
    r = np.asarray(B.to_numpy(ref_c2w), dtype=np.float64)
    if q.ndim != 3 or r.ndim != 3 or q.shape[1:] != (4, 4) or r.shape[1:] != (4, 4) or not len(q) or not len(r):
        raise ValueError(f"expected two non-empty (N, 4, 4) pose arrays, got {q.shape} and {r.shape}")
    t, a = pose_errors(q[:, None], r[None])  # (Q, R)
    best = np.argmin(t + a / _RETRIEVAL_DEG_PER_M, axis=1)
    rows = np.arange(len(q))
    return {
        "nearest_m": float(np.median(t.min(1))), "nearest_deg": float(np.median(a.min(1))),
        "retrieval_m": float(np.median(t[rows, best])), "retrieval_deg": float(np.median(a[rows, best])),
    }
