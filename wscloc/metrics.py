"""Errors of pose labels and pose predictions against ground truth, in one key schema.

Every error summary (label quality, eval's test-split errors, the NeRF trainer's log) is::

    {"count", "trans_median", "trans_mean", "rot_median_deg", "rot_mean_deg"}

translation in ground-truth units, rotation in degrees (docs/CONVENTIONS.md, "Evaluation").

Labels live in the label (SfM) frame: ONE Sim(3), Umeyama on camera centres, maps them to ground
truth.  It is fitted on the frames `alignment_mask` picks: those whose label came from SfM or the
data (`FIT_STATUSES`), because an interpolated guess can be far off and would tilt the alignment
of all the others.  The per-frame label status ("registered": SfM, "interpolated", "given": the
data's own or ground truth, "completed": placed by the radiance field) is the one the label and
NeRF stages wrote to labels.json (`label_status`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import WsclocError
from .formats.colmap import find_model, read_colmap_flags
from .geometry import _backend as B
from .geometry.align import align_poses_sim3, consistent_frames, pose_errors, umeyama
from .io import read_json
from .run_dir import LABELS_JSON

# The status of a label (labels.json): an SfM pose, a pose interpolated in time from registered
# neighbours, a pose from the dataset / ground truth, or a pose the radiance field placed by
# render-and-match (refined labels only); "oriented": a frame whose rotation verified geometry
# fixes (a smaller SfM model sharing a frame with the main one, or the essential matrix with a
# registered frame) but not its position, which is interpolated in time; "dropped": a kept frame
# the refined labels left out (never placed, never trained on), listed in labels.json with the
# reason.
STATUSES = ("registered", "interpolated", "given", "completed", "oriented", "dropped")
# The statuses whose rotation alone is a label: the regressor learns their rotation, not their
# position, and nothing renders or triangulates from them.
ROTATION_ONLY_STATUSES = ("oriented",)
# The statuses whose labels a Sim(3) to ground truth is fitted on: SfM's and the data's own.
# Interpolated and field-completed labels are measured, never trusted to fix the alignment.
FIT_STATUSES = ("registered", "given")
# A Sim(3) has 7 degrees of freedom: 3 non-collinear camera centres fix it.
MIN_ALIGNMENT_FRAMES = 3
# The robust fit's tolerance for a frame to count as consistent: a share of the scene's radius
# (median distance of the cameras from their centroid) and an angle.  Only gross misplacement
# fails it (a block of frames on the wrong side of an object), not noisy labels.
CONSISTENT_RADIUS_SHARE = 0.25
CONSISTENT_DEG = 30.0
# Second / first singular value of the fit frames' centred ground-truth centres below which the
# alignment's rotation about the line of the path is poorly determined.
_COLLINEAR_NOTE_BELOW = 0.1
# retrieval oracle: 1 m of translation error weighs as 20 deg of rotation
_RETRIEVAL_DEG_PER_M = 20.0
# Label-quality files (quality.json, nerf/metrics.json) written before the one key schema.
_OLD_SUMMARY_KEYS = {"translation_median": "trans_median", "translation_mean": "trans_mean",
                     "rotation_median_deg": "rot_median_deg", "rotation_mean_deg": "rot_mean_deg"}


# -- which frames fix the alignment ------------------------------------------------------------


def alignment_mask(solid, min_frames: int = MIN_ALIGNMENT_FRAMES) -> np.ndarray:
    """(N,) bool: the frames a Sim(3) to ground truth is fitted on.

    ``solid`` (N,) bool marks the frames whose label was not interpolated; they are the fit
    frames, unless fewer than ``min_frames`` are: then every frame is (a fit on all beats no
    fit at all)."""
    solid = np.asarray(B.to_numpy(solid), dtype=bool).reshape(-1)
    return solid.copy() if int(solid.sum()) >= min_frames else np.ones(len(solid), bool)


def label_status(directory: str | Path) -> dict[str, str]:
    """Frame name -> status (one of `STATUSES`) of the labels in
    ``directory`` (RUN/labels/KIND), from its labels.json, its "dropped" list included (those
    frames have no label in the model); frames it does not list are "given".

    A label model without labels.json (a COLMAP model written by other means) gives its
    wscloc.json flags instead: "interpolated" for the flagged frames."""
    directory = Path(directory)
    path = directory / LABELS_JSON
    if path.is_file():
        doc = read_json(path)
        status = {d["name"]: "dropped" for d in doc.get("dropped", [])}
        status.update({d["name"]: d.get("status", "given") for d in doc.get("frames", [])})
        return status
    if find_model(directory) is None:
        return {}
    return {n: "interpolated" for n, flags in read_colmap_flags(directory).items() if "interpolated" in flags}


# -- summaries -------------------------------------------------------------------------------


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


def read_error_summary(summary: dict | None) -> dict | None:
    """An error summary read from a file, in the one key schema: label-quality files of older
    runs name the statistics "translation_median", "rotation_median_deg", ..."""
    if not summary:
        return summary
    return {_OLD_SUMMARY_KEYS.get(k, k): v for k, v in summary.items()}


def aligned_pose_errors(est_c2w, gt_c2w, fit_mask=None, eval_mask=None, with_scale: bool = True) -> dict:
    """Align estimated poses to ground truth with one Sim(3) and report the errors.

    est_c2w, gt_c2w: (N, 4, 4) corresponding camera-to-world poses (e.g. SfM labels and
    ground truth).  The similarity is Umeyama on camera centres of the frames in ``fit_mask``
    (bool (N,), default all; pass `alignment_mask` of the non-interpolated frames for labels,
    the training frames only for the BARF protocol); it is then applied to every estimated
    pose.  The summary covers ``eval_mask`` (default all).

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


def threshold_fractions(trans: np.ndarray, rot: np.ndarray, thresholds) -> list[dict]:
    """Fraction of frames with translation < T AND rotation < R, per (T, R)."""
    n = len(trans)
    return [{"translation": t, "rotation_deg": r,
             "fraction": float(np.mean((trans < t) & (rot < r))) if n else float("nan")}
            for t, r in thresholds]


# -- label quality ---------------------------------------------------------------------------


def label_quality(
    label_c2w: dict[str, np.ndarray],
    gt_c2w: dict[str, np.ndarray],
    status: dict[str, str] | None = None,
    total: int | None = None,
) -> dict:
    """Errors of pose labels against ground truth after ONE Sim(3) alignment.

    label_c2w: frame name -> (4, 4) label c2w in any frame and scale; gt_c2w: frame name ->
    (4, 4) ground truth for (at least) every labelled frame; status: frame name -> one of
    STATUSES (default "given"); total: number of frames that should have a label (default:
    len(gt_c2w)).

    The similarity is Umeyama on the camera centres (labels -> ground truth) of the frames
    `alignment_mask` picks from the statuses; it is applied to every label.  Translation errors
    are in ground-truth units, rotation errors in degrees.  Returns a JSON-ready dict: counts,
    ``alignment`` (scale, rotation, translation), ``errors`` over all labelled frames, the same
    over registered frames only (``errors_registered``) when both kinds exist, and per-frame
    errors.
    """
    names = list(label_c2w)
    missing = [n for n in names if n not in gt_c2w]
    if missing:
        raise WsclocError(f"label quality: no ground truth for {len(missing)} labelled frame(s): {', '.join(missing[:5])}")
    listed = status or {}
    status = {n: listed.get(n, "given") for n in names}
    out: dict = {
        "frames": int(total if total is not None else len(gt_c2w)),
        "labelled": len(names),
        **{s: sum(1 for n in names if status[n] == s) for s in STATUSES if s != "dropped"},
        # dropped frames have no label: they are counted from the statuses given
        "dropped": sum(1 for st in listed.values() if st == "dropped"),
    }
    if len(names) < MIN_ALIGNMENT_FRAMES:
        out["note"] = "fewer than 3 labelled frames: no Sim(3) alignment"
        return out
    est = np.stack([np.asarray(label_c2w[n], dtype=np.float64) for n in names])
    gt = np.stack([np.asarray(gt_c2w[n], dtype=np.float64) for n in names])
    fit = alignment_mask([status[n] in FIT_STATUSES for n in names])
    aligned = aligned_pose_errors(est, gt, fit_mask=fit)
    t_err = np.asarray(aligned["trans_err"], dtype=np.float64)
    r_err = np.asarray(aligned["rot_err_deg"], dtype=np.float64)
    conditioning = _alignment_conditioning(gt[fit, :3, 3])
    if conditioning < _COLLINEAR_NOTE_BELOW:
        # say so, so nobody reads an alignment artefact as label error
        out["note"] = (f"camera centres nearly collinear (second/first singular value {conditioning:.3f}): the "
                       f"alignment's rotation about the path is poorly determined, rotation errors may be inflated")
    s, R, t = aligned["sim3"]
    out["alignment"] = {"fit_frames": int(fit.sum()), "conditioning": conditioning, "scale": float(s),
                        "rotation": np.asarray(R).tolist(), "translation": np.asarray(t).tolist()}
    out["errors"] = aligned["summary"]
    out["robust"] = _robust_quality(est, gt, fit, names)
    registered = np.array([status[n] == "registered" for n in names])
    if registered.any() and not registered.all():
        out["errors_registered"] = summarize_errors(t_err[registered], r_err[registered])
    out["per_frame"] = [
        {"name": n, "status": status[n], "translation": float(te), "rotation_deg": float(re)}
        for n, te, re in zip(names, t_err, r_err)
    ]
    return out


def _robust_quality(est: np.ndarray, gt: np.ndarray, fit: np.ndarray, names: list[str]) -> dict:
    """The errors after one Sim(3) fitted robustly (`consistent_frames`) on the fit frames, and
    which frames it found inconsistent with the rest."""
    centres = gt[fit, :3, 3]
    radius = float(np.median(np.linalg.norm(centres - centres.mean(0), axis=1)))
    ok = np.zeros(len(names), bool)
    ok[np.flatnonzero(fit)] = consistent_frames(est[fit], gt[fit], CONSISTENT_RADIUS_SHARE * radius, CONSISTENT_DEG)
    robust = aligned_pose_errors(est, gt, fit_mask=ok) if ok.sum() >= MIN_ALIGNMENT_FRAMES else None
    return {"fit_frames": int(ok.sum()), "errors": robust["summary"] if robust else None,
            "inconsistent": [n for n, f, k in zip(names, fit, ok) if f and not k],
            "tolerance": {"translation": CONSISTENT_RADIUS_SHARE * radius, "rotation_deg": CONSISTENT_DEG}}


def _alignment_conditioning(centres: np.ndarray) -> float:
    """Second / first singular value of the centred points (N, 3): near 0 for a straight path,
    about whose line Umeyama on camera centres fixes the rotation poorly."""
    sv = np.linalg.svd(centres - centres.mean(0), compute_uv=False)
    return float(sv[1] / sv[0]) if sv[0] > 0 else 0.0


def format_quality(q: dict, units: str = "m") -> str:
    """One or two lines for the terminal."""
    head = (f"labels: {q['labelled']}/{q['frames']} kept frames labelled "
            f"({q['registered']} registered, {q['interpolated']} interpolated, {q['given']} given"
            + (f", {q['oriented']} oriented" if q.get("oriented") else "") + ")")
    if "errors" not in q:
        return head + (f"; {q['note']}" if "note" in q else "")
    e = q["errors"]
    line = (f"{head}\nlabel error after Sim(3) alignment to ground truth: median {e['trans_median']:.4f} {units} / "
            f"{e['rot_median_deg']:.3f} deg, mean {e['trans_mean']:.4f} {units} / {e['rot_mean_deg']:.3f} deg, "
            f"scale {q['alignment']['scale']:.4g}")
    if "errors_registered" in q:
        r = q["errors_registered"]
        line += f"\n  registered only: median {r['trans_median']:.4f} {units} / {r['rot_median_deg']:.3f} deg"
    robust = q.get("robust") or {}
    if robust.get("inconsistent") and robust.get("errors"):
        r = robust["errors"]
        line += (f"\n  {len(robust['inconsistent'])} of {q['alignment']['fit_frames']} frames do not fit one Sim(3) "
                 f"with the rest; fitted to the {robust['fit_frames']} that do: median {r['trans_median']:.4f} "
                 f"{units} / {r['rot_median_deg']:.3f} deg")
    if "note" in q:
        line += f"\n  note: {q['note']}"
    return line


# -- the test split's reach ---------------------------------------------------------------------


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
