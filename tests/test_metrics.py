"""Error summaries, the alignment-frame rule, label quality and the label status, against
closed forms (`wscloc.metrics`)."""

import json
import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation as SciRot

import wscloc.geometry as G
from wscloc.errors import WsclocError
from wscloc.formats.colmap import write_colmap_text
from wscloc.geometry.camera import Intrinsics
from wscloc.metrics import (
    FIT_STATUSES,
    ROTATION_ONLY_STATUSES,
    MIN_ALIGNMENT_FRAMES,
    STATUSES,
    aligned_pose_errors,
    alignment_mask,
    format_quality,
    label_quality,
    label_status,
    read_error_summary,
    split_coverage,
    summarize_errors,
    threshold_fractions,
)

RNG = np.random.default_rng(4321)


def _rot(axis, deg):
    return SciRot.from_rotvec(np.asarray(axis, float) / np.linalg.norm(axis) * math.radians(deg)).as_matrix()


def _random_poses(n, rng=RNG):
    P = np.tile(np.eye(4), (n, 1, 1))
    P[:, :3, :3] = SciRot.random(n, random_state=rng).as_matrix()
    P[:, :3, 3] = rng.normal(size=(n, 3))
    return P


def _random_similarity(rng=RNG):
    return float(rng.uniform(0.2, 5.0)), SciRot.random(random_state=rng).as_matrix(), rng.normal(size=3) * 3


def _trajectory(n: int) -> list[np.ndarray]:
    """Centres on an arc with some height (never collinear), the camera turning."""
    out = []
    for i in range(n):
        c2w = np.eye(4)
        c2w[:3, :3] = _rot([0, 1, 0], 4.0 * i) @ _rot([1, 0, 0], 5 * math.sin(i / 3))
        c2w[:3, 3] = [math.cos(i / 8), 0.1 * math.sin(i / 2), math.sin(i / 8)]
        out.append(c2w)
    return out


def _into_label_frame(gt_c2w: np.ndarray, s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The pose a label frame with x_gt = s R x_label + t gives to a camera at gt_c2w."""
    out = np.eye(4)
    out[:3, :3] = R.T @ gt_c2w[:3, :3]
    out[:3, 3] = R.T @ (gt_c2w[:3, 3] - t) / s
    return out


# -- the alignment-frame rule -------------------------------------------------------------------


def test_alignment_mask_fits_on_solid_frames_from_three_on():
    three = [True, False, True, False, True]
    assert alignment_mask(three).tolist() == three  # 3 solid frames: those
    assert alignment_mask([True, False, True, False, False]).tolist() == [True] * 5  # 2: every frame
    assert alignment_mask([False] * 4).tolist() == [True] * 4
    assert alignment_mask(np.array([1, 1, 0]), min_frames=2).tolist() == [True, True, False]
    assert alignment_mask(torch.tensor([True, True, True])).dtype == bool
    assert MIN_ALIGNMENT_FRAMES == 3
    mask = np.array(three)
    alignment_mask(mask)[0] = False
    assert mask[0]  # a copy, never a view of the input


# -- summaries ----------------------------------------------------------------------------------


def test_summarize_errors():
    s = summarize_errors(np.array([0.1, 0.4, 0.2, 10.0]), np.array([1.0, 3.0, 2.0, 90.0]))
    assert s == {"count": 4, "trans_median": pytest.approx(0.3), "trans_mean": pytest.approx(2.675),
                 "rot_median_deg": pytest.approx(2.5), "rot_mean_deg": pytest.approx(24.0)}
    e = summarize_errors(np.zeros(0), np.zeros(0))
    assert e["count"] == 0 and math.isnan(e["trans_median"])
    with pytest.raises(ValueError):
        summarize_errors(np.zeros(3), np.zeros(2))


def test_old_label_quality_summaries_read_in_the_one_schema():
    old = {"count": 3, "translation_median": 0.1, "translation_mean": 0.2, "rotation_median_deg": 1.0,
           "rotation_mean_deg": 2.0}
    assert read_error_summary(old) == {"count": 3, "trans_median": 0.1, "trans_mean": 0.2, "rot_median_deg": 1.0,
                                       "rot_mean_deg": 2.0}
    new = summarize_errors(np.array([0.1]), np.array([1.0]))
    assert read_error_summary(new) == new and read_error_summary(None) is None


def test_threshold_fractions_need_both_errors_under():
    tr, rot = np.array([0.01, 0.1, 0.3, 1.0]), np.array([1.0, 10.0, 1.0, 1.0])
    out = threshold_fractions(tr, rot, [(0.05, 5.0), (0.5, 5.0), (5.0, 20.0)])
    assert [o["fraction"] for o in out] == [0.25, 0.5, 1.0]
    assert out[0]["translation"] == 0.05 and out[0]["rotation_deg"] == 5.0
    assert math.isnan(threshold_fractions(np.zeros(0), np.zeros(0), [(1.0, 1.0)])[0]["fraction"])


def test_aligned_pose_errors_recovers_alignment_and_reports_errors():
    n = 12
    est = _random_poses(n)
    s, R, t = _random_similarity()
    gt = G.align_poses_sim3(est, s, R, t)
    # perturb three frames of the ground truth; fit on the others only
    bad = np.array([0, 5, 9])
    d_t = np.array([[0.1, 0, 0], [0, -0.2, 0], [0, 0, 0.3]])
    d_ang = np.radians([2.0, 4.0, 8.0])
    gt[bad, :3, 3] += d_t
    gt[bad, :3, :3] = gt[bad, :3, :3] @ G.axis_angle_to_matrix(np.array([[0, 0, 1.0]]) * d_ang[:, None])
    fit = np.ones(n, bool)
    fit[bad] = False
    out = aligned_pose_errors(est, gt, fit_mask=fit)
    s2, R2, t2 = out["sim3"]
    assert abs(s2 - s) < 1e-9 * s
    np.testing.assert_allclose(R2, R, atol=1e-9)
    np.testing.assert_allclose(out["trans_err"][bad], [0.1, 0.2, 0.3], atol=1e-9)
    np.testing.assert_allclose(out["rot_err_deg"][bad], [2.0, 4.0, 8.0], atol=1e-9)
    np.testing.assert_allclose(out["trans_err"][fit], 0, atol=1e-9)
    assert out["summary"]["count"] == n
    assert out["summary"]["trans_mean"] == pytest.approx(0.6 / n, abs=1e-9)
    ev = aligned_pose_errors(est, gt, fit_mask=fit, eval_mask=~fit)["summary"]
    assert ev["count"] == 3 and ev["rot_median_deg"] == pytest.approx(4.0, abs=1e-9)
    np.testing.assert_allclose(out["aligned_c2w"][fit], gt[fit], atol=1e-9)
    with pytest.raises(WsclocError, match="aligning 2 estimated camera centres"):
        aligned_pose_errors(est, gt, fit_mask=np.arange(n) < 2)


def test_split_coverage_nearest_and_retrieval():
    def pose(deg_z, x):
        P = np.eye(4)
        P[:3, :3] = SciRot.from_euler("z", deg_z, degrees=True).as_matrix()
        P[0, 3] = x
        return P

    refs = np.stack([pose(0, 0.0), pose(40, 0.3)])
    # The nearest centre (ref 0, 0.05 m) and the nearest rotation (ref 1, 5 deg) differ; the
    # retrieval oracle weighs both (1 m ~ 20 deg) and picks ref 1: 0.25 m / 5 deg.
    cov = split_coverage(pose(35, 0.05)[None], refs)
    assert cov["nearest_m"] == pytest.approx(0.05) and cov["nearest_deg"] == pytest.approx(5.0)
    assert cov["retrieval_m"] == pytest.approx(0.25) and cov["retrieval_deg"] == pytest.approx(5.0)
    # Medians over queries: a query on a reference pose scores zero everywhere.
    cov = split_coverage(np.stack([refs[0], refs[0], pose(35, 0.05)]), refs)
    assert cov == pytest.approx({"nearest_m": 0.0, "nearest_deg": 0.0, "retrieval_m": 0.0, "retrieval_deg": 0.0}, abs=1e-7)
    with pytest.raises(ValueError):
        split_coverage(np.zeros((0, 4, 4)), refs)


# -- label quality ------------------------------------------------------------------------------


def test_quality_is_zero_for_a_similarity_of_ground_truth():
    gt = {f"f{i}": p for i, p in enumerate(_trajectory(10))}
    s, R, t = 2.5, _rot([1, 2, 3], 40), np.array([1.0, -2.0, 3.0])
    labels = {n: _into_label_frame(p, s, R, t) for n, p in gt.items()}
    q = label_quality(labels, gt, {n: "registered" for n in gt})
    assert q["errors"]["trans_median"] < 1e-9
    assert q["errors"]["rot_median_deg"] < 1e-6
    assert q["alignment"]["scale"] == pytest.approx(s, rel=1e-9)
    assert q["registered"] == 10 and q["interpolated"] == 0 and q["frames"] == 10


def test_quality_reports_known_perturbation_and_fits_on_registered_only():
    gt = {f"f{i}": p for i, p in enumerate(_trajectory(12))}
    labels = {n: p.copy() for n, p in gt.items()}
    labels["f5"][:3, 3] += [0.0, 0.0, 3.0]  # one interpolated frame, far off
    labels["f5"][:3, :3] = labels["f5"][:3, :3] @ _rot([0, 0, 1], 30)
    status = {n: "registered" for n in gt}
    status["f5"] = "interpolated"
    q = label_quality(labels, gt, status, total=13)
    per = {e["name"]: e for e in q["per_frame"]}
    # The alignment ignores the interpolated frame, so it is exact and f5's error is the offset.
    assert per["f5"]["translation"] == pytest.approx(3.0, abs=1e-9)
    assert per["f5"]["rotation_deg"] == pytest.approx(30.0, abs=1e-6)
    assert per["f0"]["translation"] < 1e-9
    assert q["errors_registered"]["trans_median"] < 1e-9
    assert q["errors"]["trans_mean"] == pytest.approx(3.0 / 12, abs=1e-9)
    assert q["frames"] == 13 and q["labelled"] == 12 and q["interpolated"] == 1


def test_quality_of_a_known_sim3_with_known_offsets_has_known_medians():
    """Three registered frames fix the Sim(3) exactly; four interpolated ones are off by known
    amounts in ground-truth units: the medians and means are those of the offsets."""
    traj = _trajectory(7)
    gt = {f"f{i}": p for i, p in enumerate(traj)}
    s, R, t = 0.25, _rot([0.2, 1, -0.4], 70), np.array([4.0, 0.5, -1.0])
    offsets = {"f3": (0.1, 1.0), "f4": (0.2, 2.0), "f5": (0.4, 4.0), "f6": (0.8, 8.0)}  # metres, degrees
    labels, status = {}, {}
    for n, p in gt.items():
        q = p.copy()
        if n in offsets:
            d, deg = offsets[n]
            q[:3, 3] += d * np.array([0.6, 0.0, 0.8])
            q[:3, :3] = q[:3, :3] @ _rot([1, 1, 0], deg)
        labels[n] = _into_label_frame(q, s, R, t)
        status[n] = "interpolated" if n in offsets else "registered"
    q = label_quality(labels, gt, status)
    assert q["alignment"]["fit_frames"] == 3 and q["alignment"]["scale"] == pytest.approx(s, rel=1e-9)
    e = q["errors"]
    assert e["count"] == 7
    assert e["trans_median"] == pytest.approx(0.1, abs=1e-9) and e["trans_mean"] == pytest.approx(1.5 / 7, abs=1e-9)
    assert e["rot_median_deg"] == pytest.approx(1.0, abs=1e-6) and e["rot_mean_deg"] == pytest.approx(15.0 / 7, abs=1e-6)
    assert q["errors_registered"] == pytest.approx({"count": 3, "trans_median": 0.0, "trans_mean": 0.0,
                                                    "rot_median_deg": 0.0, "rot_mean_deg": 0.0}, abs=1e-6)
    # With only 2 registered frames every frame fixes the alignment: the offsets tilt it.
    status["f2"] = "interpolated"
    q2 = label_quality(labels, gt, status)
    assert q2["alignment"]["fit_frames"] == 7
    assert max(p["translation"] for p in q2["per_frame"] if p["status"] == "registered") > 1e-3
    assert q2["interpolated"] == 5 and q2["registered"] == 2


def test_quality_counts_notes_and_formatting():
    gt = {f"f{i}": p for i, p in enumerate(_trajectory(5))}
    few = label_quality({"f0": gt["f0"], "f1": gt["f1"]}, gt)
    assert few["labelled"] == 2 and few["given"] == 2 and few["frames"] == 5 and "errors" not in few
    assert "fewer than 3" in format_quality(few)
    line = [p.copy() for p in gt.values()]
    for i, p in enumerate(line):
        p[:3, 3] = [i, 2.0 * i, 0.02 * (-1) ** i]  # a nearly straight path: the alignment's roll is barely fixed
    straight = {f"f{i}": p for i, p in enumerate(line)}
    q = label_quality(straight, straight)
    assert q["alignment"]["conditioning"] < 0.1 and "nearly collinear" in q["note"]
    text = format_quality(label_quality(gt, gt), units="m")
    assert "5/5 kept frames labelled (0 registered, 0 interpolated, 5 given)" in text and "median 0.0000 m" in text
    assert set(STATUSES) == {"registered", "interpolated", "given", "completed", "oriented", "dropped"}
    assert set(FIT_STATUSES) == {"registered", "given"}  # the labels a Sim(3) to ground truth rests on
    # a rotation-only label is counted and measured, and fixes no part of the alignment
    assert set(ROTATION_ONLY_STATUSES) == {"oriented"}
    q = label_quality(gt, gt, status={"f0": "oriented", **{f"f{i}": "registered" for i in range(1, 5)}})
    assert q["oriented"] == 1 and q["registered"] == 4 and q["alignment"]["fit_frames"] == 4
    assert "(4 registered, 0 interpolated, 0 given, 1 oriented)" in format_quality(q)
    with pytest.raises(WsclocError, match="no ground truth for 1 labelled frame"):
        label_quality({"nope": gt["f0"]}, gt)


# -- the label status --------------------------------------------------------------------------


def test_label_status_comes_from_labels_json(tmp_path):
    K = Intrinsics(8, 6, 5.0, 5.0, 3.5, 2.5)
    d = tmp_path / "labels"
    assert label_status(d) == {}  # no labels at all
    write_colmap_text(d, [(f"f{i}", K, p) for i, p in enumerate(_trajectory(3))], flags={"f1": ["interpolated"]})
    # a model written without labels.json: its wscloc.json flags
    assert label_status(d) == {"f1": "interpolated"}
    (d / "labels.json").write_text(json.dumps({"frames": [
        {"name": "f0", "status": "registered"}, {"name": "f1", "status": "interpolated"}, {"name": "f2"}]}))
    assert label_status(d) == {"f0": "registered", "f1": "interpolated", "f2": "given"}
    # refined labels list the frames they left out (no pose in the model) with the reason
    (d / "labels.json").write_text(json.dumps({"frames": [{"name": "f0", "status": "registered"}],
                                               "dropped": [{"name": "f9", "reason": "not placed"}]}))
    assert label_status(d) == {"f0": "registered", "f9": "dropped"}
    q = label_quality({n: gt for n, gt in zip(("f0", "f1", "f2"), _trajectory(3))},
                      {f"f{i}": p for i, p in enumerate(_trajectory(10))}, label_status(d))
    assert q["dropped"] == 1 and q["registered"] == 1 and q["given"] == 2
