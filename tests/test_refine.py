"""Test-time refinement (`wscloc.pose.refine`) against an exact map: the tiny synthetic room's
ray caster standing in for the trained radiance field, at 160 x 120 (40 x 30 is too small for
SIFT)."""

from __future__ import annotations

import json
import shutil
from types import SimpleNamespace

import numpy as np
import pytest

from wscloc.geometry import rotation_distance
from wscloc.geometry.camera import Intrinsics
from wscloc.pose import refine
from wscloc.pose.refine import (
    FEATURES,
    FieldMap,
    Keyframes,
    Refiner,
    calibrate,
    fit_calibration,
    global_descriptor,
)
from wscloc.render_match import matching_size
from wscloc.synth.renderer import render

from conftest import ExactField
from conftest import offset_pose as _offset

K = Intrinsics(160, 120, 130.0, 130.0, 79.5, 59.5)


def _image(scene, c2w):
    return (np.clip(render(scene, K, c2w)[0], 0, 1) * 255 + 0.5).astype(np.uint8)


@pytest.fixture(scope="module")
def room_map(tiny_room):
    poses = tiny_room.trajectory(8, span=0.7 * np.pi)
    names = [f"f{i}" for i in range(8)]
    images = {n: _image(tiny_room.scene, P) for n, P in zip(names, poses)}
    field_map = FieldMap(ExactField(tiny_room.scene, names, poses))
    keyframes = Keyframes.build(field_map, images, matching_size(K, 160))
    return SimpleNamespace(map=field_map, keyframes=keyframes, images=images, poses=poses, names=names)


def test_a_known_pose_offset_is_recovered_and_the_starts_agree(tiny_room, room_map):
    truth = tiny_room.trajectory(3, start=0.1, span=0.8 * np.pi)[1]
    image = _image(tiny_room.scene, truth)
    start = _offset(truth, np.array([0.12, -0.08, 0.05]), np.array([3.0, -4.0, 2.0]))  # 15 cm, 5.4 deg off
    res = Refiner(room_map.map, room_map.keyframes, K).refine(image, start)
    assert res.refined and not res.reason and res.probability == 1.0  # uncalibrated: accepted or not
    assert room_map.map.renderer.depth_calls == 8  # kept frames' depth only where their keypoints are
    assert np.linalg.norm(res.c2w[:3, 3] - truth[:3, 3]) < 0.01
    assert rotation_distance(res.c2w[:3, :3], truth[:3, :3], degrees=True) < 0.3
    assert np.array_equal(res.regressor_c2w, start)
    assert res.inliers >= 25 and res.inlier_ratio > 0.5 and res.reprojection_px < 1.0
    assert res.agreeing_starts >= 1 and set(res.seconds) >= {"render", "match", "pnp", "total"}
    # the inliers pin the centre to well under the 1 cm the answer is off
    assert res.accepted and 0 < res.centre_spread_m < 0.005
    # the nearest kept frames by the global descriptor are the nearest along the arc
    assert [kf.name for kf in room_map.keyframes.nearest(room_map.images["f3"], 3)][0] == "f3"
    assert "f3" not in [kf.name for kf in room_map.keyframes.nearest(room_map.images["f3"], 3, frozenset(["f3"]))]


def test_a_grossly_wrong_regressor_is_rescued_by_a_retrieved_start(tiny_room, room_map):
    truth = tiny_room.trajectory(3, start=0.1, span=0.8 * np.pi)[2]
    wrong = _offset(truth, np.array([0.5, 0.3, 0.0]), np.array([0.0, 150.0, 0.0]))  # facing away
    res = Refiner(room_map.map, room_map.keyframes, K).refine(_image(tiny_room.scene, truth), wrong)
    assert res.refined and res.start != "regressor"
    assert np.linalg.norm(res.c2w[:3, 3] - truth[:3, 3]) < 0.02


def test_a_query_from_elsewhere_falls_back_to_the_regressor(tiny_room, room_map):
    noise = np.random.default_rng(0).integers(0, 256, (120, 160, 3), dtype=np.uint8)
    start = room_map.poses[2]
    res = Refiner(room_map.map, room_map.keyframes, K).refine(noise, start)
    assert not res.refined and res.probability < 0.5 and res.reason and not res.outside_support
    assert np.array_equal(res.c2w, start)  # the answer is the regressor's pose, and says so
    assert res.to_dict()["fell_back"] == res.reason and res.to_dict()["refined"] is False
    assert not res.accepted and res.to_dict()["centre_spread_m"] is None  # no inliers, no spread


class _Recording(FieldMap):
    """The map, recording the size of every render it is asked for."""

    def __init__(self, renderer):
        super().__init__(renderer)
        self.sizes = []

    def drawer(self, image, like_frame):
        draw = super().drawer(image, like_frame)

        def recorded(c2w, K_):
            self.sizes.append((K_.width, K_.height))
            return draw(c2w, K_)

        return recorded


def test_the_regressor_start_is_the_stored_views_nearest_its_pose_with_no_render(tiny_room, room_map):
    truth = tiny_room.trajectory(3, start=0.1, span=0.8 * np.pi)[1]
    near = _offset(truth, np.array([0.04, 0.0, 0.02]), np.array([1.0, 2.0, 0.0]))
    kf = room_map.keyframes
    # by centre and look-at point: the arc's frames in order of their distance from the pose
    centre_d = np.linalg.norm(kf.centres - near[:3, 3], axis=1)
    look_d = np.linalg.norm(kf.centres + kf.look_depth * kf.axes - (near[:3, 3] + kf.look_depth * near[:3, 2]), axis=1)
    order = [kf.frames[j].name for j in np.argsort(centre_d + look_d)]
    assert [f.name for f in kf.nearest_pose(near, 3)] == order[:3]
    assert [f.name for f in kf.nearest_pose(near, 2, frozenset(order[:1]))] == order[1:3]
    assert 0.5 < kf.look_depth < 10.0  # the tiny room is a few metres across
    recording = _Recording(room_map.map.renderer)
    # no retrieved start, so the regressor's start alone places the query
    res = Refiner(recording, kf, K).refine(_image(tiny_room.scene, truth), near, retrieved=0)
    assert res.refined and res.start in order[:2] and recording.sizes == []
    assert np.linalg.norm(res.c2w[:3, 3] - truth[:3, 3]) < 0.02
    assert res.seconds["render"] < 1e-3  # the stored view is taken, not rendered


def test_a_rendered_regressor_start_renders_at_its_own_width(room_map):
    """With ``render_regressor`` the regressor's start costs a render: at most
    ``regressor_width`` wide, while the stored views match at the full matching width."""
    recording = _Recording(room_map.map.renderer)
    cfg = refine.RefineConfig(regressor_width=120, render_regressor=True)
    everything = frozenset(room_map.names)  # no stored view as a start: the regressor's is the only one
    res = Refiner(recording, room_map.keyframes, K, cfg).refine(
        room_map.images["f2"], room_map.poses[2], exclude=everything)
    assert recording.sizes == [(120, 90)] and res.start == "regressor" and res.inliers > 0


def test_refiners_of_two_models_match_each_query_against_the_stored_views_once(tiny_room, room_map, monkeypatch):
    truth = tiny_room.trajectory(3, start=0.1, span=0.8 * np.pi)[1]
    image = _image(tiny_room.scene, truth)
    starts = [_offset(truth, np.array([0.1, 0.0, 0.05]), np.array([2.0, 0.0, 1.0])),
              _offset(truth, np.array([0.4, 0.2, 0.0]), np.array([0.0, 120.0, 0.0]))]
    alone = [Refiner(room_map.map, room_map.keyframes, K).refine(image, P) for P in starts]
    calls = []
    counted = refine.render_and_match
    monkeypatch.setattr(refine, "render_and_match", lambda *a, **k: calls.append(1) or counted(*a, **k))
    shared: dict = {}
    together = [Refiner(room_map.map, room_map.keyframes, K, shared_starts=shared).refine(image, P) for P in starts]
    assert len(shared) == 1 and len(calls) == len(room_map.keyframes.frames)  # the second model: none
    for a, b in zip(alone, together):
        assert np.allclose(a.c2w, b.c2w) and (a.inliers, a.start, a.refined) == (b.inliers, b.start, b.refined)
    assert together[1].seconds["match"] < together[0].seconds["match"]  # time not spent is not reported


def test_calibration_is_fitted_on_kept_frames_and_separates_good_from_bad(room_map):
    refiner = Refiner(room_map.map, room_map.keyframes, K)
    regressor = {n: _offset(P, np.array([0.05, 0.0, 0.02]), np.array([0.0, 2.0, 0.0]))
                 for n, P in zip(room_map.names, room_map.poses)}
    cal, rows = calibrate(refiner, room_map.images, regressor)
    assert len(rows) == 3 * len(room_map.names) and {r["kind"] for r in rows} == {"query", "farther", "elsewhere"}
    # only accepted answers are fitted: the others fall back whatever the calibration says
    assert cal.samples == sum(r["accepted"] for r in rows)
    assert 0 < cal.positives < cal.samples  # placed as queries: within; as from elsewhere: mostly not
    assert all(r["within"] for r in rows if r["kind"] == "query")
    fitted = [r for r in rows if r["accepted"]]
    good = [cal.probability(np.array([r[f] for f in FEATURES])) for r in fitted if r["within"]]
    bad = [cal.probability(np.array([r[f] for f in FEATURES])) for r in fitted if not r["within"]]
    # the room's textures repeat, so a wrong pose can gather support: most, not all, are told apart
    assert np.mean(np.array(good) > 0.5) >= 0.75 and np.mean(np.array(bad) < 0.5) >= 0.75
    assert np.mean(good) > np.mean(bad) + 0.4
    assert refine.Calibration.from_dict(json.loads(json.dumps(cal.to_dict()))).probability(good[0]) == \
        pytest.approx(cal.probability(good[0]))


def test_fit_calibration_is_monotone_in_the_support_and_constant_with_one_class():
    rng = np.random.default_rng(1)
    inl = rng.uniform(0, 200, 200)
    X = np.stack([np.log1p(inl), np.full(200, 0.5), np.ones(200), np.full(200, 0.5), np.full(200, -3.0)], 1)
    y = inl + rng.normal(0, 20, 200) > 60
    cal = fit_calibration(X, y)
    p = [cal.probability(np.array([np.log1p(n), 0.5, 1.0, 0.5, -3.0])) for n in (5, 60, 150)]
    assert p[0] < 0.2 < p[1] < p[2] and p[2] > 0.9
    one = fit_calibration(X[:10], np.ones(10, bool))
    assert one.positives == 10 and 0.9 < one.probability(X[0]) == one.probability(X[5])
    # no accepted answer to fit (a map that placed none of its own frames): an even chance
    none = fit_calibration(np.zeros((0, len(FEATURES))), np.zeros(0, bool))
    assert none.samples == 0 and none.probability(np.zeros(len(FEATURES))) == pytest.approx(0.5)
    assert none.support is None and none.weaker(np.zeros(len(FEATURES))) == []


def test_support_edges_are_the_right_placements_quantiles_in_the_weak_direction():
    rng = np.random.default_rng(2)
    X = rng.normal(size=(300, len(FEATURES)))
    X[:, 3] = rng.uniform(0.5, 2.5, 300)  # log(1 + agreeing starts): every placement agreed with another
    y = rng.uniform(size=300) < 0.7
    cal = fit_calibration(X, y)
    q = refine.SUPPORT_QUANTILE
    # inliers, inlier ratio, agreeing starts: fewer is weaker; reprojection error, centre spread: more
    expected = [np.quantile(X[y, j], q if w < 0 else 1 - q) for j, w in enumerate(refine.WEAKER)]
    assert np.allclose(cal.support, expected) and cal.positives == y.sum()
    assert [FEATURES[j] for j, w in enumerate(refine.WEAKER) if w > 0] == ["reprojection_px", "log_centre_spread"]
    # about 5 % of the right placements beyond each edge, so two at once rarely
    beyond = np.array([len(cal.weaker(x)) for x in X[y]])
    assert 0.0 < np.mean(beyond >= 1) < 0.35 and np.mean(beyond >= 2) < 0.05
    inside = np.array(cal.support) - 0.01 * np.array(refine.WEAKER)
    assert cal.weaker(inside) == []
    x = inside.copy()
    x[0] -= 1.0  # fewer inliers
    x[4] += 1.0  # a looser centre
    assert cal.weaker(x) == ["log_inliers", "log_centre_spread"]
    assert cal.weaker(x, min_right=int(y.sum()) + 1) == []  # too few right placements: no rule
    # no other start reached the answer: weak, though no right placement's count is below it
    alone = inside.copy()
    alone[3] = 0.0
    assert cal.support[3] > 0.5 and cal.weaker(alone) == ["log_agreeing_starts"]
    some_alone = X.copy()
    some_alone[::5, 3] = 0.0  # a fifth of the placements stood alone: the count's 5 % edge is its floor
    low = fit_calibration(some_alone, y)
    assert low.support[3] == 0.0
    assert low.weaker(np.where(np.arange(5) == 3, 0.0, np.array(low.support) - 0.01 * np.array(refine.WEAKER))) == \
        ["log_agreeing_starts"]
    again = refine.Calibration.from_dict(json.loads(json.dumps(cal.to_dict())))
    assert again.support == pytest.approx(cal.support) and again.weaker(x) == cal.weaker(x)
    with pytest.raises(refine.WsclocError, match="one per feature"):
        refine.Calibration.from_dict({**cal.to_dict(), "support": [0.0, 1.0]})


def test_a_confident_answer_outside_the_calibrations_support_falls_back(tiny_room, room_map):
    """A logistic calibration that never saw a wrong accepted placement calls everything
    accepted right; the support rule still refuses evidence weaker than its right placements."""
    truth = tiny_room.trajectory(3, start=0.1, span=0.8 * np.pi)[1]
    image = _image(tiny_room.scene, truth)
    start = _offset(truth, np.array([0.12, -0.08, 0.05]), np.array([3.0, -4.0, 2.0]))
    plain = Refiner(room_map.map, room_map.keyframes, K).refine(image, start)
    x = plain.features()
    sure = dict(weights=[0.0] * len(FEATURES), bias=8.0, mean=[0.0] * len(FEATURES), std=[1.0] * len(FEATURES),
                samples=40, positives=40)
    # the answer's evidence just inside every edge: refined
    inside = refine.Calibration(**sure, support=(x + 0.01 * np.array(refine.WEAKER)).tolist())
    res = Refiner(room_map.map, room_map.keyframes, K, calibration=inside).refine(image, start)
    assert res.refined and res.weaker == () and not res.outside_support and np.allclose(res.c2w, plain.c2w)
    # weaker than the edges in inliers and inlier ratio: the regressor's pose, and why
    edges = x + 0.01 * np.array(refine.WEAKER)
    edges[:2] = x[:2] + 0.1
    outside = refine.Calibration(**sure, support=edges.tolist())
    res = Refiner(room_map.map, room_map.keyframes, K, calibration=outside).refine(image, start)
    assert res.accepted and res.probability > 0.99 and not res.refined
    assert res.weaker == ("log_inliers", "inlier_ratio") and np.array_equal(res.c2w, start) and res.outside_support
    assert "outside the calibration's support" in res.reason and "log_inliers, inlier_ratio" in res.reason
    assert np.allclose(res.refined_c2w, plain.c2w)  # the refined pose is kept beside the answer
    d = res.to_dict()
    assert d["weaker_than_calibration"] == ["log_inliers", "inlier_ratio"] and d["fell_back"] == res.reason
    # one measure weaker is not enough; nor are edges from fewer right placements than the floor
    edges[1] = x[1] - 0.1
    one = refine.Calibration(**sure, support=edges.tolist())
    assert Refiner(room_map.map, room_map.keyframes, K, calibration=one).refine(image, start).refined
    few = refine.Calibration(**{**sure, "positives": 5}, support=outside.support)
    res = Refiner(room_map.map, room_map.keyframes, K, calibration=few).refine(image, start)
    assert res.refined and res.weaker == ()


def test_global_descriptor_is_a_unit_vector_that_ignores_exposure(room_map):
    im = room_map.images["f2"]
    d = global_descriptor(im)
    darker = global_descriptor((im * 0.6).astype(np.uint8))
    other = global_descriptor(room_map.images["f6"])
    assert np.linalg.norm(d) == pytest.approx(1.0)
    assert d @ darker > 0.95 > d @ other


# -- wscloc localize --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def big_run(tmp_path_factory, tiny_room):
    """A run at 160 x 120 (exact labels) with a regressor trained for 2 steps: its poses are
    far off, the refinement has to find them."""
    from wscloc.pose.config import PoseTrainConfig
    from wscloc.stages.pose import main as pose_main
    from conftest import TinyRoom

    room = TinyRoom(tiny_room.scene)
    room.intrinsics = K
    run, poses = room.make_run(tmp_path_factory.mktemp("refine") / "run", n=8, labels=("initial", "refined"))
    pose_main(PoseTrainConfig(labels="refined", rvs=False, interframe=False, steps=2, backbone="mobilenet_v3_small",
                              hidden_dim=64, dropout=0.0, input_width=24, batch_size=8, val_fraction=0.25),
              run, progress=False, log=lambda m: None)
    names = [f.name for f in run.frames("train")]
    return run, ExactField(tiny_room.scene, names, poses)


def test_localize_refines_by_default_and_writes_the_sidecar(big_run, tmp_path, monkeypatch, capsys):
    from wscloc.cli import main
    from wscloc.formats.hloc import read_hloc

    run, field = big_run
    copy = tmp_path / "run"
    shutil.copytree(run.path, copy)
    monkeypatch.setattr(refine.NerfRenderer, "load", classmethod(lambda cls, run, device=None: field))
    test = run.frames("test")
    noise = tmp_path / "noise.png"
    from wscloc.io import write_image
    write_image(noise, np.random.default_rng(0).integers(0, 256, (120, 160, 3), dtype=np.uint8))
    images = [str(copy / "prepare" / "images" / f.image) for f in test] + [str(noise)]
    # without a radiance field: the regressor's poses, said so
    assert main(["localize", str(copy), *images, "--out", str(tmp_path / "none.txt")]) == 0
    assert "no trained radiance field" in capsys.readouterr().err
    assert json.loads((tmp_path / "none.txt.json").read_text())["refinement"] is None
    (copy / "nerf" / "checkpoints").mkdir(parents=True)  # what the stand-in field's load is asked for
    (copy / "nerf" / "checkpoints" / "step_00000001.safetensors").write_bytes(b"")
    (copy / "nerf" / "config.json").write_text("{}")
    assert main(["localize", str(copy), *images, "--out", str(tmp_path / "raw.txt"), "--no-refine"]) == 0
    assert main(["localize", str(copy), *images, "--out", str(tmp_path / "a.txt")]) == 0
    err = capsys.readouterr().err
    assert "fitting the confidence calibration" in err and "fell back" in err
    _, raw = read_hloc(tmp_path / "raw.txt")
    names, answer = read_hloc(tmp_path / "a.txt")
    note = json.loads((tmp_path / "a.txt.json").read_text())
    assert json.loads((tmp_path / "raw.txt.json").read_text())["refinement"] is None
    side = note["refinement"]
    assert (copy / side["calibration"]).is_file() and side["min_probability"] == 0.5 and side["support_weaker"] == 2
    assert list(side["images"]) == names == images
    for i, (n, entry) in enumerate(side["images"].items()):
        assert set(entry) >= {"refined", "probability", "inliers", "matches", "inlier_ratio", "reprojection_px",
                              "agreement", "start", "fell_back", "regressor", "seconds", "weaker_than_calibration"}
        assert np.allclose(_hloc_values(raw[i]), entry["regressor"], atol=1e-6)  # the raw regressor pose
        if entry["refined"]:
            assert entry["fell_back"] is None and entry["probability"] >= 0.5
            truth = test[i].gt_c2w
            assert np.linalg.norm(answer[i][:3, 3] - truth[:3, 3]) < 0.02  # the 2-step regressor is far off
        else:
            assert entry["fell_back"] and np.allclose(answer[i], raw[i], atol=1e-6)
    assert all(side["images"][n]["refined"] for n in images[:3])
    assert not side["images"][str(noise)]["refined"] and side["refined"] == 3
    # the calibration is reused, not refitted
    assert main(["localize", str(copy), images[0], "--out", str(tmp_path / "b.txt")]) == 0
    assert "fitting" not in capsys.readouterr().err


def _hloc_values(c2w):
    from wscloc.formats.hloc import format_hloc_line
    return [float(v) for v in format_hloc_line("x", c2w).split()[1:]]


def test_eval_adds_refined_rows_with_recalls_and_confidence(big_run, tmp_path, monkeypatch):
    from wscloc.report import tables
    from wscloc.stages import eval as evaluation

    run, field = big_run
    copy = tmp_path / "run"
    shutil.copytree(run.path, copy)
    stages = evaluation.check_stages
    monkeypatch.setattr(evaluation, "check_stages", lambda run, partial=False: {**stages(run, True), "nerf": True})
    monkeypatch.setattr(evaluation.NerfRenderer, "load", classmethod(lambda cls, run, device=None: field))
    monkeypatch.setattr(evaluation, "_psnr", lambda *a: None)
    metrics = evaluation.main(evaluation.EvalConfig(render_frames=0, synthetic_views=0), copy, log=lambda m: None)
    row = metrics["refinement"]["pose"]
    assert row["title"] == "PoseNet, refined labels, no RVS, no IF + refinement" and row["frames"] == 3
    assert (copy / "eval" / row["predictions"]).is_file() and (copy / "eval" / "confidence.png").is_file()
    # the 2-step regressor is far off; the refined answers are on the ground truth
    assert metrics["models"]["pose"]["errors"]["trans_median"] > 0.1
    assert row["refined"] == 3 and row["errors"]["trans_median"] < 0.02
    assert row["thresholds"][0]["fraction"] == 1.0  # under 5 cm / 5 deg
    assert all(f["probability"] >= 0.5 and f["refined"] for f in row["per_frame"])
    assert sum(b["frames"] for b in row["confidence"]["bins"]) == 3
    assert row["confidence"]["outside_support"] == 0 and all(f["outside_support"] is False for f in row["per_frame"])
    heads = [t[0] for t in tables(metrics)]
    assert "Test-time refinement" in heads and "Refinement: error against confidence" in heads
    summary = evaluation.format_summary(metrics)
    assert "+ refinement" in summary
    # the far-off regressor started none of the answers: they came from the kept frames, and
    # the summary says so (the reason two models' refined rows can be the same)
    assert row["from_regressor"] == 0 and "3 of 3 refined (0 from the regressor's pose)" in summary


def test_flagged_means_fell_back_whatever_the_probability():
    from wscloc.stages.eval import confidence_summary

    def frame(t, p, refined, outside=False):
        return {"probability": p, "refined": refined, "refined_translation": t, "refined_rotation_deg": 1.0,
                "outside_support": outside}

    rows = [frame(0.01, 0.9, True), frame(0.9, 0.8, False, outside=True), frame(1.2, 0.2, False),
            frame(0.7, 0.95, True)]
    c = confidence_summary(rows)
    # three far answers: one fell back on its confidence, one outside the support, one refined
    assert c["far_frames"] == 3 and c["far_flagged"] == pytest.approx(2 / 3)
    assert c["confident_frames"] == 2 and c["outside_support"] == 1
    assert [b["frames"] for b in c["bins"]] == [1, 0, 0, 3]


def test_the_map_stores_only_verified_labels(big_run, tmp_path):
    """A kept frame the refined labels dropped (no pose in the model, listed under "dropped")
    or only interpolated gives no stored view: its pose in the field is an unverified guess."""
    from wscloc.formats.colmap import read_colmap_poses, write_colmap_text
    from wscloc.run_dir import RunDir

    run, _ = big_run
    copy = tmp_path / "run"
    shutil.copytree(run.path, copy)
    run = RunDir(copy)
    names = [f.name for f in run.frames("train")]
    d = run.labels_dir("refined")
    assert refine.map_frames(run, names) == names
    poses = read_colmap_poses(d)
    kept = [(n, *poses[n]) for n in names[1:]]
    write_colmap_text(d, kept, None)
    (d / "labels.json").write_text(json.dumps({
        "frames": [{"name": n, "status": "interpolated" if n == names[1] else "registered"} for n in names[1:]],
        "dropped": [{"name": names[0], "reason": "not placed by the radiance field"}]}))
    assert refine.map_frames(run, names) == names[2:]
