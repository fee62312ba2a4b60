"""`wscloc eval` and the report, on a tiny complete run (tiny synthetic scene, a few steps of
each stage): metrics against an independent computation from the written predictions and the
ground truth, missing stages, pose-model discovery, no ground truth, the HTML report."""

from __future__ import annotations

import base64
import io
import json
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from wscloc.errors import WsclocError
from wscloc.stages.eval import EvalConfig, find_pose_models, format_summary
from wscloc.stages.eval import main as eval_main

SMALL = dict(backbone="mobilenet_v3_small", hidden_dim=64, dropout=0.0, input_width=24, batch_size=8, val_fraction=0.25)
FAST = dict(render_frames=2, synthetic_views=2, render_width=40)


@pytest.fixture(scope="module")
def complete_run(tmp_path_factory, tiny_room):
    """prepare (exact fixture) -> noisy initial labels -> 4 WFT-NeRF steps -> baseline and
    WSCLoc (RVS + inter-frame loss) in RUN/pose/baseline and RUN/pose/wscloc (the layout of
    `wscloc run`), 2 steps each."""
    from wscloc.stages.nerf import main as nerf_main
    from wscloc.nerf.config import make_config
    from wscloc.pose.config import PoseTrainConfig, RVSConfig
    from wscloc.stages.pose import main as pose_main

    root = tmp_path_factory.mktemp("eval")
    run, _ = tiny_room.make_run(root / "run", n=8, labels=("initial",), label_noise=0.05)
    nerf_main(make_config("tiny", steps=4, checkpoint_every=4, device="cpu", eval_max_frames=2, test_views=2), run.path, progress=False, log=lambda m: None)
    quiet = dict(progress=False, log=lambda m: None)
    pose_main(PoseTrainConfig(labels="initial", rvs=False, interframe=False, steps=2, **SMALL, name="baseline"), run, **quiet)
    pose_main(PoseTrainConfig(labels="refined", steps=2, if_pairs=1, if_matches=16, if_start=0.0,
                                    rvs_config=RVSConfig(views_per_frame=1), **SMALL, name="wscloc"), run, **quiet)
    metrics = eval_main(EvalConfig(**FAST), run.path, log=lambda m: None)
    return run, metrics


# -- independent reference computations -------------------------------------------------------


def read_hloc_ref(path: Path) -> dict[str, np.ndarray]:
    """name -> c2w from 'name qw qx qy qz tx ty tz' (world-to-camera), parsed here with scipy."""
    out = {}
    for line in path.read_text().splitlines():
        name, *v = line.split()
        qw, qx, qy, qz, tx, ty, tz = map(float, v)
        R_w2c = Rotation.from_quat([qx, qy, qz, qw]).as_matrix()
        c2w = np.eye(4)
        c2w[:3, :3] = R_w2c.T
        c2w[:3, 3] = -R_w2c.T @ np.array([tx, ty, tz])
        out[name] = c2w
    return out


def sim3_ref(src: np.ndarray, dst: np.ndarray):
    """Least-squares dst ~ s R src + t: rotation by scipy's Wahba solver on centred points,
    then the optimal scale for that rotation and the translation."""
    ms, md = src.mean(0), dst.mean(0)
    X, Y = src - ms, dst - md
    rot, _ = Rotation.align_vectors(Y, X)
    R = rot.as_matrix()
    s = float(np.sum(Y * (X @ R.T)) / np.sum(X * X))
    return s, R, md - s * R @ ms


def errors_ref(pred: dict, gt: dict, s, R, t):
    names = sorted(gt)
    trans, rot = [], []
    for n in names:
        c = s * R @ pred[n][:3, 3] + t
        trans.append(np.linalg.norm(c - gt[n][:3, 3]))
        rot.append(np.degrees(Rotation.from_matrix(gt[n][:3, :3].T @ (R @ pred[n][:3, :3])).magnitude()))
    return names, np.array(trans), np.array(rot)


# -- metrics ----------------------------------------------------------------------------------


def test_metrics_match_an_independent_computation(complete_run):
    from wscloc.formats.colmap import read_colmap_poses
    from wscloc.pose.localize import localize_run

    run, metrics = complete_run
    ev = run.stage_dir("eval")
    on_disk = json.loads((ev / "metrics.json").read_text())
    assert on_disk["models"].keys() == metrics["models"].keys() == {"pose/wscloc", "pose/baseline"}
    assert metrics["main"] == "pose/wscloc"
    wscloc, baseline = metrics["models"]["pose/wscloc"], metrics["models"]["pose/baseline"]
    assert wscloc["kind"] == "wscloc" and baseline["kind"] == "baseline"
    assert (wscloc["labels"], wscloc["rvs"], wscloc["interframe"]) == ("refined", True, True)
    assert (baseline["labels"], baseline["rvs"], baseline["interframe"]) == ("initial", False, False)
    assert wscloc["predictions"] == "predictions.txt" and baseline["predictions"] == "predictions_baseline.txt"

    frames = run.frames()
    test_gt = {f.name: f.gt_c2w for f in frames if f.split == "test"}
    train_gt = {f.name: f.gt_c2w for f in frames if f.split == "train"}
    assert metrics["test_frames"] == len(test_gt) == 3
    for name, kind in (("pose/wscloc", "refined"), ("pose/baseline", "initial")):
        m = metrics["models"][name]
        pred = read_hloc_ref(ev / m["predictions"])
        assert sorted(pred) == sorted(test_gt)  # the full test split, by frame name
        model_json = json.loads((run.path / name / "model.json").read_text())
        fit = model_json["train_frames"] + model_json["val_frames"]
        assert len(model_json["val_frames"]) == 2 and len(fit) == 8  # validation frames are training frames too
        labels = {n: c2w for n, (_, c2w) in read_colmap_poses(run.labels_dir(kind)).items()}
        s, R, t = sim3_ref(np.stack([labels[n][:3, 3] for n in fit]), np.stack([train_gt[n][:3, 3] for n in fit]))
        assert m["alignment"]["scale"] == pytest.approx(s, rel=1e-9)
        assert np.allclose(m["alignment"]["rotation"], R, atol=1e-9)
        assert m["alignment"]["fit_frames"] == 8
        names, tr, rot = errors_ref(pred, test_gt, s, R, t)
        e = m["errors"]
        assert e["count"] == 3
        assert e["trans_median"] == pytest.approx(np.median(tr), rel=1e-7)
        assert e["trans_mean"] == pytest.approx(np.mean(tr), rel=1e-7)
        assert e["rot_median_deg"] == pytest.approx(np.median(rot), rel=1e-6, abs=1e-9)
        assert e["rot_mean_deg"] == pytest.approx(np.mean(rot), rel=1e-6, abs=1e-9)
        per = {p["name"]: p for p in m["per_frame"]}
        assert [per[n]["translation"] for n in names] == pytest.approx(tr, rel=1e-7)
        for th in m["thresholds"]:
            want = np.mean((tr < th["translation"]) & (rot < th["rotation_deg"]))
            assert th["fraction"] == pytest.approx(want)
        assert [(t["translation"], t["rotation_deg"]) for t in m["thresholds"]] == [(0.05, 5), (0.25, 2), (0.5, 5), (5, 10)]
        # the hloc note carries the evaluation's Sim(3)
        note = json.loads((ev / (m["predictions"] + ".json")).read_text())
        assert note["label_to_ground_truth_sim3"]["scale"] == pytest.approx(s, rel=1e-9)

    # predictions.txt holds the main (WSCLoc) model's poses: what `wscloc localize` gives
    test_frames = [f for f in frames if f.split == "test"]
    loc = localize_run(run, [run.image_path(f) for f in test_frames], run.path / "loc.txt", name="wscloc")
    pred = read_hloc_ref(ev / "predictions.txt")
    for f, c2w in zip(test_frames, loc.c2w):
        assert np.allclose(pred[f.name], c2w, atol=1e-9)

    # label quality equals what the nerf stage wrote (same function, same alignment); PSNR is its
    stored = json.loads((run.labels_dir("refined") / "quality.json").read_text())
    keys = {"count", "trans_median", "trans_mean", "rot_median_deg", "rot_mean_deg"}  # one schema everywhere
    for kind, want in (("initial", stored["initial"]), ("refined", stored["errors"])):
        got = metrics["labels"][kind]["errors"]
        assert got.keys() == want.keys() == keys and all(got[k] == pytest.approx(want[k], rel=1e-9) for k in got)
    nerf_metrics = json.loads((run.stage_dir("nerf") / "metrics.json").read_text())
    assert metrics["psnr"]["test_views"]["psnr_mean"] == pytest.approx(nerf_metrics["test_views"]["psnr_mean"])
    assert metrics["psnr"]["test_views"]["views"] == 2

    # coverage of the test split by the kept frames, from the ground truth directly
    t = np.linalg.norm(np.stack(list(test_gt.values()))[:, None, :3, 3] - np.stack(list(train_gt.values()))[None, :, :3, 3], axis=-1)
    assert metrics["test_coverage"]["nearest_m"] == pytest.approx(np.median(t.min(1)), rel=1e-9)
    assert 0 < metrics["test_coverage"]["nearest_deg"] <= metrics["test_coverage"]["retrieval_deg"]

    text = format_summary(metrics)
    assert "WSCLoc (PoseNet)" in text and "PoseNet on initial labels" in text and "report:" in text
    assert "nearest kept frame" in text


def test_localize_uses_the_runs_main_model_and_skips_depth_maps(complete_run, tmp_path, capsys):
    from wscloc.cli import main
    from wscloc.io import write_image
    from wscloc.pose.localize import localize_run

    run, metrics = complete_run
    copy = tmp_path / "run"
    shutil.copytree(run.path, copy)
    folder = tmp_path / "seq-01"  # colour frames and 16-bit depth maps side by side, as 7-Scenes has them
    frame = run.frames("test")[0]
    folder.mkdir()
    shutil.copy(run.image_path(frame), folder / "frame-000000.color.png")
    write_image(folder / "frame-000000.depth.png", np.full((30, 40), 1200, np.uint16))
    # the model the evaluation measured better by default, without --name
    best = metrics["best"]
    assert best in ("pose/baseline", "pose/wscloc")
    loc = localize_run(copy, [folder], tmp_path / "a.txt")
    assert loc.model_dir == best and loc.skipped == 1 and [Path(n).name for n in loc.names] == ["frame-000000.color.png"]
    pred = read_hloc_ref(copy / "eval" / metrics["models"][best]["predictions"])
    # the same model's answer; float32 convolutions round differently for a batch of one than in
    # eval's batches (oneDNN picks its kernels by shape), so equal to float32 precision, not bitwise
    assert np.allclose(read_hloc_ref(tmp_path / "a.txt")[str(folder / "frame-000000.color.png")], pred[frame.name],
                       atol=1e-5)
    # with ground truth, the same poses in metres beside them (the model's training Sim(3))
    sim3 = json.loads((copy / best / "model.json").read_text())["label_to_gt"]
    metres = read_hloc_ref(tmp_path / "a_gt.txt")[str(folder / "frame-000000.color.png")]
    label = read_hloc_ref(tmp_path / "a.txt")[str(folder / "frame-000000.color.png")]
    s, R, t = sim3["scale"], np.asarray(sim3["rotation"]), np.asarray(sim3["translation"])
    assert np.allclose(metres[:3, 3], s * R @ label[:3, 3] + t, atol=1e-6)
    assert np.allclose(metres[:3, :3], R @ label[:3, :3], atol=1e-6)
    # without an evaluation: the WSCLoc model
    shutil.rmtree(copy / "eval")
    assert localize_run(copy, [folder], tmp_path / "b.txt").model_dir == "pose/wscloc"
    # the command line: exit 0, says what it skipped and which model it used; a wrong name lists the models
    assert main(["localize", str(copy), str(folder), "--out", str(tmp_path / "c.txt")]) == 0
    err = capsys.readouterr().err
    assert "skipped 1 files" in err and "from pose/wscloc" in err
    assert main(["localize", str(copy), str(folder), "--out", str(tmp_path / "d.txt"), "--name", "nosuch"]) == 2
    assert "found pose/baseline, pose/wscloc" in capsys.readouterr().err


def test_pose_models_are_found_generically_and_can_be_chosen(complete_run, tmp_path):
    run, _ = complete_run
    copy = tmp_path / "run"
    shutil.copytree(run.path, copy, ignore=shutil.ignore_patterns("eval"))
    shutil.copytree(copy / "pose" / "baseline", copy / "pose-extra")  # a model directly under RUN
    (copy / "pose" / "baseline" / "model.json").rename(copy / "pose" / "baseline" / "model.json.bak")  # unfinished
    (copy / "pose" / "baseline" / "checkpoint.json").write_text('{"step": 1}')
    from wscloc.run_dir import RunDir

    models, unfinished = find_pose_models(RunDir(copy))
    assert [m.name for m in models] == ["pose-extra", "pose/wscloc"] and unfinished == ["pose/baseline"]
    m = eval_main(EvalConfig(pose=["pose-extra"], report=False), copy, log=lambda s: None)
    assert list(m["models"]) == ["pose-extra"] and m["main"] == "pose-extra"
    assert (copy / "eval" / "predictions.txt").is_file() and not (copy / "eval" / "report.html").exists()
    assert any("pose/baseline" in n and "interrupted" in n for n in m["notes"])
    m = eval_main(EvalConfig(main="pose-extra", report=False), copy, log=lambda s: None)
    assert m["main"] == "pose-extra" and list(m["models"]) == ["pose-extra", "pose/wscloc"]
    assert (copy / "eval" / "predictions_wscloc.txt").is_file()
    with pytest.raises(WsclocError, match="--pose 'nope'.*found pose-extra, pose/wscloc"):
        eval_main(EvalConfig(pose=["nope"]), copy, log=lambda s: None)

    from wscloc.cli import main

    # NAME of RUN/pose/NAME/ (as given to `wscloc pose --name`) works too
    assert main(["eval", str(copy), "--pose", "wscloc", "--no-report", "--thresholds", "0.1/3, 1/20"]) == 0
    m = json.loads((copy / "eval" / "metrics.json").read_text())
    assert list(m["models"]) == ["pose/wscloc"] and m["thresholds"] == [[0.1, 3.0], [1.0, 20.0]]
    per = m["models"]["pose/wscloc"]["per_frame"]
    fr = [t["fraction"] for t in m["models"]["pose/wscloc"]["thresholds"]]
    assert fr == pytest.approx([np.mean([(p["translation"] < t) & (p["rotation_deg"] < r) for p in per])
                                for t, r in ((0.1, 3), (1, 20))])
    assert main(["eval", str(copy), "--no-report", "--thresholds", "0.1"]) == 2  # not T/R: a clear error


def test_a_failed_evaluation_leaves_the_previous_one(complete_run, tmp_path, monkeypatch):
    run, _ = complete_run
    copy = tmp_path / "run"
    shutil.copytree(run.path, copy)
    before = (copy / "eval" / "metrics.json").read_bytes()
    import wscloc.stages.eval as eval_stage

    def broken(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(eval_stage, "write_hloc", broken)
    with pytest.raises(RuntimeError, match="disk full"):
        eval_main(EvalConfig(report=False), copy, log=lambda s: None)
    assert (copy / "eval" / "metrics.json").read_bytes() == before
    assert sorted(p.name for p in copy.iterdir() if p.name.startswith(".")) == []  # no temporary left


# -- bad input --------------------------------------------------------------------------------


def test_missing_stages_say_which_stage_to_run(complete_run, tmp_path, capsys):
    from wscloc.cli import main

    run, _ = complete_run
    src = run.path

    def partial_copy(name, keep):
        dst = tmp_path / name
        dst.mkdir()
        for item in ["run.json", *keep]:
            p = src / item
            (shutil.copytree if p.is_dir() else shutil.copy2)(p, dst / item)
        return dst

    with pytest.raises(WsclocError, match="run directory not found"):
        eval_main(EvalConfig(), tmp_path / "nowhere")
    no_prepare = partial_copy("a", [])
    with pytest.raises(WsclocError, match="stage 'prepare' has not finished.*wscloc prepare"):
        eval_main(EvalConfig(), no_prepare)
    no_labels = partial_copy("b", ["prepare"])
    with pytest.raises(WsclocError, match=r"stages label, nerf, pose missing; run `wscloc label .*`; then `wscloc nerf"):
        eval_main(EvalConfig(), no_labels)
    only_labels = partial_copy("c", ["prepare", "labels"])
    with pytest.raises(WsclocError, match=r"stages nerf, pose missing.*`wscloc nerf .*--partial.*`wscloc pose"):
        eval_main(EvalConfig(), only_labels)
    no_pose = partial_copy("d", ["prepare", "labels", "nerf"])
    assert main(["eval", str(no_pose)]) == 2
    err = capsys.readouterr().err
    assert "stage pose missing; run `wscloc pose" in err and "Traceback" not in err
    baseline_only = partial_copy("e", ["prepare", "pose/baseline"])
    shutil.copytree(src / "labels" / "initial", baseline_only / "labels" / "initial")
    with pytest.raises(WsclocError, match="stage nerf missing.*--partial"):
        eval_main(EvalConfig(), baseline_only)
    m = eval_main(EvalConfig(partial=True, **FAST), baseline_only, log=lambda s: None)
    assert list(m["models"]) == ["pose/baseline"] and m["psnr"] is None
    assert "refined" not in m["labels"] and m["labels"]["initial"]["errors"]["count"] == 8
    assert any("stage nerf" in n for n in m["notes"])
    assert (baseline_only / "eval" / "report.html").is_file()


def _copy_with_frames(run, tmp_path, edit) -> Path:
    """A copy of the run without its evaluation, its frames.json list passed through ``edit``."""
    copy = tmp_path / "run"
    shutil.copytree(run.path, copy, ignore=shutil.ignore_patterns("eval"))
    fj = copy / "prepare" / "frames.json"
    frames = json.loads(fj.read_text())
    frames["frames"] = edit(frames["frames"])
    fj.write_text(json.dumps(frames))
    return copy


def test_without_ground_truth_it_reports_what_it_can(complete_run, tmp_path):
    run, _ = complete_run
    copy = _copy_with_frames(run, tmp_path, lambda frames: [{**f, "gt_c2w": None} for f in frames])
    nerf_metrics = copy / "nerf" / "metrics.json"  # a dataset without ground truth has no test-view PSNR
    nm = json.loads(nerf_metrics.read_text())
    del nm["test_views"]
    nerf_metrics.write_text(json.dumps(nm))
    m = eval_main(EvalConfig(pose=["baseline"], **FAST), copy, log=lambda s: None)
    assert m["ground_truth"] is False and "errors" not in m["models"]["pose/baseline"]
    assert m["labels"].get("initial") is None and "test_views" not in (m["psnr"] or {})
    assert m["test_coverage"] is None
    assert any("no ground-truth poses" in n for n in m["notes"])
    assert len(read_hloc_ref(copy / "eval" / "predictions.txt")) == 3
    # no cached synthetic views for the baseline: views rendered at perturbed poses instead
    assert "synthetic_views.png" in m["report"]["figures"]
    assert "no ground-truth poses" in (copy / "eval" / "report.html").read_text()


def test_without_evaluation_frames_it_still_writes_a_report(complete_run, tmp_path):
    run, _ = complete_run
    copy = _copy_with_frames(run, tmp_path, lambda frames: [f for f in frames if f["split"] == "train"])
    # intrinsics that prepare guessed, and the label stage refined: the report says so
    (copy / "prepare" / "summary.json").write_text(json.dumps(
        {"intrinsics": "guessed from a 60 degree field of view", "intrinsics_guessed": True}))
    cfg = copy / "labels" / "initial" / "config.json"
    cfg.write_text(json.dumps({**(json.loads(cfg.read_text()) if cfg.is_file() else {}), "refine_intrinsics": True}))
    m = eval_main(EvalConfig(**FAST), copy, log=lambda s: None)
    assert any("guessed from a 60 degree" in n and "SfM refined them" in n for n in m["notes"])
    assert m["test_frames"] == 0 and m["best"] is None and set(m["models"]) == {"pose/baseline", "pose/wscloc"}
    assert any("no evaluation frames" in n for n in m["notes"])
    assert (copy / "eval" / "predictions.txt").read_text() == ""
    assert "no evaluation frames" in (copy / "eval" / "report.html").read_text()


def test_a_dense_sfm_reference_stands_in_for_missing_ground_truth(complete_run, tmp_path, monkeypatch):
    from wscloc import dense_reference
    from wscloc.sfm import SfmResult

    run, metrics = complete_run
    truth = {f.name: f for f in run.frames()}
    copy = _copy_with_frames(run, tmp_path, lambda frames: [{**f, "gt_c2w": None} for f in frames])
    # the reference: ground truth in another similarity frame (scale 2.5), one test frame unregistered
    s, R, t = 2.5, Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix(), np.array([1.0, -2.0, 0.5])
    missing = run.frames("test")[-1].name
    built = []

    def fake_sfm(images, image_dir, work, options, log=None, **kw):
        built.append(options.preset)
        poses = {}
        for im in images:
            if im.name != missing:
                c2w = np.eye(4)
                c2w[:3, :3], c2w[:3, 3] = R @ truth[im.name].gt_c2w[:3, :3], s * R @ truth[im.name].gt_c2w[:3, 3] + t
                poses[im.name] = c2w
        return SfmResult(poses, {im.name: im.intrinsics for im in images}, np.zeros((0, 3)), np.zeros((0, 3), np.uint8),
                         np.zeros(0), {missing: "not registered"})

    monkeypatch.setattr(dense_reference, "run_sfm", fake_sfm)
    m = eval_main(EvalConfig(pose=["baseline"], reference="dense", **FAST), copy, log=lambda s: None)
    assert built == ["colmap-defaults"] and (copy / "reference" / "dense" / "reference.json").is_file()
    assert m["reference"]["registered"] == len(truth) - 1 and m["test_frames_with_gt"] == 2
    assert any("dense-SfM reference, not ground truth" in n for n in m["notes"])
    # the errors are the ground-truth ones in the reference's units: translations x 2.5
    got = {p["name"]: p for p in m["models"]["pose/baseline"]["per_frame"]}
    want = {p["name"]: p for p in metrics["models"]["pose/baseline"]["per_frame"]}
    assert set(got) == set(want) - {missing}
    for name, p in got.items():
        assert p["translation"] == pytest.approx(s * want[name]["translation"], rel=1e-6)
        assert p["rotation_deg"] == pytest.approx(want[name]["rotation_deg"], abs=1e-6)
    assert "ref. units" in (copy / "eval" / "report.html").read_text()
    assert "frames with the dense-SfM reference" in format_summary(m)
    # built once: a second evaluation reuses it
    eval_main(EvalConfig(pose=["baseline"], reference="dense", **FAST), copy, log=lambda s: None)
    assert built == ["colmap-defaults"]


def test_the_summary_says_plainly_when_the_baseline_beats_wscloc(complete_run):
    from wscloc.report import comparison

    _, metrics = complete_run
    m = json.loads(json.dumps(metrics))
    base, ws = m["models"]["pose/baseline"], m["models"]["pose/wscloc"]
    base["errors"].update(trans_median=1.46, rot_median_deg=10.0)
    ws["errors"].update(trans_median=1.87, rot_median_deg=12.0)
    m["best"] = "pose/baseline"
    text = format_summary(m)
    assert "The baseline beats WSCLoc on this run" in text and "1.46" in text and "1.87" in text
    assert "`wscloc localize` uses pose/baseline" in text and "label frame" in text
    ws["errors"].update(trans_median=1.0)
    m["best"] = "pose/wscloc"
    assert comparison(m).startswith("WSCLoc beats the baseline") and "localize" not in comparison(m)


# -- the report -------------------------------------------------------------------------------


class _Page(HTMLParser):
    def __init__(self):
        super().__init__()
        self.tables, self.imgs, self.links, self.headers, self.scripts = 0, [], [], [], 0
        self._in_th = False

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "table":
            self.tables += 1
        elif tag == "img":
            self.imgs.append(a.get("src", ""))
        elif tag in ("link", "a") and a.get("href"):
            self.links.append(a["href"])
        elif tag == "script":
            self.scripts += 1
        elif tag == "th":
            self._in_th = True

    def handle_endtag(self, tag):
        if tag == "th":
            self._in_th = False

    def handle_data(self, data):
        if self._in_th:
            self.headers.append(data)


def test_report_is_self_contained_with_tables_and_images(complete_run):
    from PIL import Image

    run, metrics = complete_run
    ev = run.stage_dir("eval")
    page = _Page()
    page.feed((ev / "report.html").read_text(encoding="utf-8"))
    assert page.tables == 6 and page.scripts == 0 and page.links == []  # with the two refinement tables
    for h in ("median t (m)", "mean r (deg)", "< 0.05 m, 5°", "< 5 m, 10°", "Sim(3) scale", "PSNR", "RVS", "IF"):
        assert h in page.headers, h
    figures = metrics["report"]["figures"]
    assert figures == ["trajectories.png", "error_cdf.png", "confidence.png", "renders_train.png", "renders_test.png",
                       "synthetic_views.png"]
    assert len(page.imgs) == len(figures)
    for src, name in zip(page.imgs, figures):
        assert src.startswith("data:image/png;base64,")
        png = base64.b64decode(src.split(",", 1)[1], validate=True)
        assert png == (ev / name).read_bytes()
        with Image.open(io.BytesIO(png)) as im:
            im.verify()
            assert im.size[0] > 200 and im.size[1] > 100
    md = (ev / "report.md").read_text()
    for name in figures:
        assert f"]({name})" in md
    assert "| WSCLoc (PoseNet) (main) | pose/wscloc |" in md and "| PoseNet on initial labels | pose/baseline |" in md


def _chromium() -> str | None:
    for c in ("/usr/bin/chromium", "/usr/bin/chromium-browser", "/usr/bin/google-chrome"):
        if Path(c).is_file():
            return c
    return None


@pytest.mark.skipif(_chromium() is None, reason="needs headless Chromium (apt-get install -y chromium)")
def test_report_renders_in_headless_chromium(complete_run, tmp_path):
    from PIL import Image

    run, _ = complete_run
    page = run.stage_dir("eval") / "report.html"
    shot = tmp_path / "report.png"
    base = [_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
            f"--user-data-dir={tmp_path / 'profile'}", "--window-size=1280,2400"]
    subprocess.run(base + [f"--screenshot={shot}", page.as_uri()], check=True, capture_output=True, timeout=120)
    dom = subprocess.run(base + ["--dump-dom", page.as_uri()], check=True, capture_output=True, timeout=120,
                         text=True).stdout
    assert dom.count("<table") == 6 and dom.count("data:image/png;base64,") == 6
    with Image.open(shot) as im:
        px = np.asarray(im.convert("L"), dtype=np.float64)
    assert px.shape == (2400, 1280) and px.std() > 10  # a page with content, not a blank or error page
