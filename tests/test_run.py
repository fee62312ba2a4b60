"""`wscloc run`: every stage in order on the built-in scene (at a test-sized preset), stages that
are complete are skipped, a second regressor joins an existing run, an interrupted stage leaves
the finished ones intact and resumes, bad input stops before any work."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from wscloc.pose.train import PoseTrainer
from wscloc import presets
from wscloc.errors import WsclocError
from wscloc.geometry import align_poses_sim3, pose_errors
from wscloc.formats.hloc import read_hloc
from wscloc.run_dir import RunDir
from wscloc.stages.run import RunOptions, builtin_scene_path, run_all

# The smallest run that goes through every stage: the tiny synthetic scene, every 2nd frame,
# a few WFT-NeRF and regressor steps.
TEST_PRESET = dict(
    synth="tiny",
    prepare=dict(every=2),
    nerf=dict(preset="tiny", backend="grid", steps=20, checkpoint_every=10, eval_max_frames=2),
    pose=dict(backbone="mobilenet_v3_small", hidden_dim=64, dropout=0.0, input_width=24, batch_size=4, steps=3,
              val_fraction=0.0, if_pairs=1, if_matches=16, if_start=0.0),
)


@pytest.fixture(autouse=True)
def _test_preset(monkeypatch):
    monkeypatch.setitem(presets.PRESETS["run"], "test", TEST_PRESET)


def opts(run, **kw) -> RunOptions:
    return RunOptions(run=None if run is None else str(run), preset="test", init="noisy", device="cpu", progress=False, **kw)


def assert_test_errors_follow_from_the_predictions(run, metrics) -> None:
    """Each model's test-split errors, recomputed from its predictions file, the Sim(3) eval
    reports for it and the ground truth of the test frames."""
    gt = {f.name: f.gt_c2w for f in RunDir(run).frames("test")}
    for name, m in metrics["models"].items():
        names, c2w = read_hloc(run / "eval" / m["predictions"])
        assert sorted(names) == sorted(gt), name
        a = m["alignment"]
        aligned = align_poses_sim3(c2w, a["scale"], np.asarray(a["rotation"]), np.asarray(a["translation"]))
        trans, rot = pose_errors(aligned, np.stack([gt[n] for n in names]))
        e = m["errors"]
        assert e["count"] == len(gt) == metrics["test_frames"], name
        assert e["trans_median"] == pytest.approx(np.median(trans), rel=1e-6), name
        assert e["rot_median_deg"] == pytest.approx(np.median(rot), rel=1e-6, abs=1e-9), name


@pytest.fixture
def two_torch_threads():
    n = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(n)


def test_run_builtin_scene_all_stages_then_skips_and_adds_a_model(tmp_path, capfd, two_torch_threads):
    run = tmp_path / "wscloc-run"
    metrics = run_all(opts(run))
    out = capfd.readouterr()
    # with two threads the baseline trains in a second process (its log lines carry its name)
    # beside the field, and this process has both threads back afterwards
    assert "run: pose (baseline) ... beside the other stages, in a process of its own (1 of 2 torch threads" in out.err
    assert "[baseline] pose: " in out.err and "run: pose (baseline): done in" in out.err
    assert out.err.index("run: nerf ...") < out.err.index("run: pose (baseline): done in") < out.err.index("run: pose (wscloc) ...")
    assert "beside the others" in out.out and torch.get_num_threads() == 2
    assert (tmp_path / "wscloc-run.scene" / "synth.json").is_file()  # the built-in scene beside RUN
    for part in ("prepare/config.json", "labels/initial/labels.json", "labels/refined/labels.json",
                 "pose/baseline/model.json", "pose/wscloc/model.json", "eval/metrics.json", "eval/report.html"):
        assert (run / part).is_file(), part
    assert set(metrics["models"]) == {"pose/baseline", "pose/wscloc"}
    assert metrics["models"]["pose/baseline"]["labels"] == "initial" and not metrics["models"]["pose/baseline"]["rvs"]
    assert metrics["models"]["pose/wscloc"]["labels"] == "refined" and metrics["models"]["pose/wscloc"]["interframe"]
    assert_test_errors_follow_from_the_predictions(run, metrics)
    # --init noisy: every initial label is off by the label stage's default 0.1 m; the Sim(3)
    # fitted to a few frames takes a little of that up
    assert 0.05 < metrics["labels"]["initial"]["errors"]["trans_median"] < 0.12
    # the closing table: label errors before / after, one row per model, where the report is
    assert "WSCLoc run summary" in out.out and "label error" in out.out and "report:" in out.out
    assert "baseline" in out.out and "wscloc" in out.out
    on_disk = json.loads((run / "eval" / "metrics.json").read_text())
    assert on_disk["models"]["pose/wscloc"]["errors"] == pytest.approx(metrics["models"]["pose/wscloc"]["errors"])

    # again, with DFNet added: finished stages are skipped, DFNet trains beside PoseNet
    mtime = (run / "pose" / "wscloc" / "model.json").stat().st_mtime_ns
    metrics = run_all(opts(run, models=("posenet", "dfnet"), backbone="mobilenet_v3_small"))
    err = capfd.readouterr().err
    for stage in ("synth", "prepare", "label", "nerf", "pose (baseline)", "pose (wscloc)"):
        assert f"run: {stage}: complete, skipped" in err
    assert "run: pose (dfnet-wscloc) ..." in err
    assert (run / "pose" / "wscloc" / "model.json").stat().st_mtime_ns == mtime
    assert set(metrics["models"]) == {"pose/baseline", "pose/wscloc", "pose/dfnet-baseline", "pose/dfnet-wscloc"}
    assert metrics["models"]["pose/dfnet-wscloc"]["model"] == "dfnet"
    assert_test_errors_follow_from_the_predictions(run, metrics)


def test_run_interrupted_stage_resumes_and_keeps_finished_ones(tiny_preset_run, tmp_path, monkeypatch, capsys):
    # from a run whose scene and prepare stage are done (what this preset's run makes of them)
    run = tmp_path / "run"
    shutil.copytree(tiny_preset_run.parent / "data", builtin_scene_path(run))
    shutil.copytree(tiny_preset_run, run)
    real = PoseTrainer.train

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(PoseTrainer, "train", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run_all(opts(run))
    err = capsys.readouterr().err
    assert "run: synth: complete, skipped" in err and "run: prepare: complete, skipped" in err
    refined = run / "labels" / "refined" / "labels.json"
    assert refined.is_file() and not (run / "pose" / "baseline" / "model.json").exists()
    mtime = refined.stat().st_mtime_ns
    monkeypatch.setattr(PoseTrainer, "train", real)
    metrics = run_all(opts(run))
    assert refined.stat().st_mtime_ns == mtime  # the NeRF stage was not redone
    assert set(metrics["models"]) == {"pose/baseline", "pose/wscloc"}
    assert_test_errors_follow_from_the_predictions(run, metrics)


def test_run_a_baseline_failing_beside_the_field_stops_the_run_with_its_error(tiny_preset_run, tmp_path,
                                                                            two_torch_threads):
    run = tmp_path / "run"
    shutil.copytree(tiny_preset_run.parent / "data", builtin_scene_path(run))
    shutil.copytree(tiny_preset_run, run)
    with pytest.raises(WsclocError, match=r"pose \(baseline\), trained beside the other stages: unknown backbone"):
        run_all(opts(run, backbone="nosuchnet"))
    # the field went on beside it and is kept; the threads are back
    assert (run / "labels" / "refined" / "labels.json").is_file() and not (run / "pose" / "baseline" / "model.json").exists()
    assert torch.get_num_threads() == 2


def test_lent_threads_come_back_when_the_work_beside_ends():
    from wscloc import threads

    n = torch.get_num_threads()
    ended = []
    threads.lend(1, lambda: bool(ended))
    try:
        assert torch.get_num_threads() == 1 and threads.lent()
        assert not threads.reclaim() and torch.get_num_threads() == 1
        ended.append(True)
        assert threads.reclaim() and torch.get_num_threads() == n and not threads.lent()
        assert not threads.reclaim()  # nothing lent any more
    finally:
        threads.reclaim(now=True)
        torch.set_num_threads(n)


def test_run_on_data_without_a_test_split_reports_held_out_frames_and_keeps_its_data(tiny_preset_run, tmp_path,
                                                                                       capsys, monkeypatch):
    from wscloc.formats import load_scene, write_scene
    from wscloc.scene import Scene

    # the tiny dataset's training frames alone, as a COLMAP project (ground-truth poses, no test split)
    tiny = load_scene(tiny_preset_run.parent / "data")
    project = tmp_path / "my_scene"
    write_scene(Scene(frames=tiny.train, source_format="7scenes"), project, "colmap")
    monkeypatch.chdir(tmp_path)
    metrics = run_all(opts(None, data=str(project)))  # no RUN: named after the dataset
    run = tmp_path / "my_scene-run"
    assert (run / "eval" / "report.html").is_file() and not (tmp_path / "wscloc-run").exists()
    held = RunDir(run).frames("test")
    assert held and metrics["test_frames"] == len(held) and metrics["test_split"].startswith("held out")
    assert not {f.name for f in held} & {f.name for f in RunDir(run).frames("train")}
    assert_test_errors_follow_from_the_predictions(run, metrics)  # held-out frames keep their ground truth
    assert "evaluation frames: held out" in capsys.readouterr().out

    # the same RUN on other data: refused before any work, naming both datasets
    other = tiny_preset_run.parent / "data"
    with pytest.raises(WsclocError, match="prepared from .*my_scene.*not from .*data.*new RUN") as e:
        run_all(opts(run, data=str(other)))
    assert "wscloc run" in str(e.value)
    # the same data again: every stage is skipped
    run_all(opts(run, data=str(project)))
    assert "run: nerf: complete, skipped" in capsys.readouterr().err


def test_default_run_name_follows_the_dataset(tmp_path):
    from wscloc.stages.run import default_run_name

    (tmp_path / "kitchen photos").mkdir()
    (tmp_path / "clip.mp4").write_bytes(b"")
    (tmp_path / "lab").mkdir()
    (tmp_path / "lab" / "transforms.json").write_text("{}")
    assert default_run_name(None) == default_run_name("builtin") == "wscloc-run"
    assert default_run_name(str(tmp_path / "kitchen photos")) == "kitchen_photos-run"
    assert default_run_name(str(tmp_path / "clip.mp4")) == "clip-run"
    assert default_run_name(str(tmp_path / "lab" / "transforms.json")) == "lab-run"


def test_run_bad_input_stops_before_any_work(tmp_path):
    with pytest.raises(WsclocError, match="unknown pose model 'nosuchnet'"):
        run_all(opts(tmp_path / "a", models=("nosuchnet",)))
    assert not (tmp_path / "a").exists() and not (tmp_path / "a.scene").exists()
    with pytest.raises(WsclocError, match="dataset not found"):
        run_all(RunOptions(data=str(tmp_path / "missing"), run=str(tmp_path / "b"), preset="test", progress=False))
    assert not (tmp_path / "b").exists()
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "notes.txt").write_text("not a dataset")
    with pytest.raises(WsclocError):
        run_all(RunOptions(data=str(tmp_path / "junk"), run=str(tmp_path / "c"), preset="test", progress=False))
    assert not (tmp_path / "c").exists()


@pytest.mark.parametrize("preset", ["quick", "standard", "paper"])
def test_each_stage_command_builds_the_config_run_uses(preset):
    """`wscloc nerf RUN --preset P` and `wscloc pose RUN --preset P` train what `wscloc run
    --preset P` trains (and `wscloc nerf RUN` alone what the default `wscloc run` trains)."""
    from wscloc import presets as registry
    from wscloc.cli import build_parser
    from wscloc.nerf.config import make_config
    from wscloc.stages import nerf as nerf_stage
    from wscloc.stages import pose as pose_stage
    from wscloc.stages.run import POSE_RUNS, pose_config

    parse = lambda argv: build_parser(argv).parse_args(argv)  # noqa: E731
    from_run = make_config(preset, seed=0)
    assert nerf_stage._config(parse(["nerf", "R", "--preset", preset])) == from_run
    assert from_run.preset in registry.names("nerf")
    assert nerf_stage._config(parse(["nerf", "R"])) == make_config("standard", seed=0)
    assert make_config("standard").backend == "grid" and make_config("standard").test_views == 8

    captured = {}
    original = pose_stage.main
    try:
        pose_stage.main = lambda config, run, **kw: captured.setdefault("cfg", config)
        for model in ("posenet", "dfnet"):
            captured.clear()
            argv = ["pose", "R", "--preset", preset, "--model", model, "--name", "wscloc", "--labels", "refined"]
            args = parse(argv)
            args.func(args)
            assert captured["cfg"] == pose_config(model, preset, POSE_RUNS["wscloc"], name="wscloc", seed=0)
    finally:
        pose_stage.main = original


def test_the_field_background_is_sky_for_the_built_in_street_and_the_users_choice_otherwise():
    from wscloc.stages.run import RunOptions, _background

    assert _background(RunOptions(scene="street")) == "sky"
    assert _background(RunOptions(data="builtin", scene="street-tiny")) == "sky"
    assert _background(RunOptions(scene="street", background="none")) == "none"
    assert _background(RunOptions()) is None  # room: enclosed
    assert _background(RunOptions(scene="object")) is None
    assert _background(RunOptions(data="photos/")) is None
    assert _background(RunOptions(data="photos/", background="sky")) == "sky"


def test_pose_models_of_a_run_render_each_synthetic_view_once(tiny_room, tmp_path):
    from wscloc.pose.config import RVSConfig
    from wscloc.pose.rvs import ViewSynthesizer

    poses = tiny_room.trajectory(3)
    names = [f"f{k}" for k in range(3)]
    K = tiny_room.intrinsics.scaled(16, 12)
    store = tmp_path / "pose" / "rvs-views"

    def synthesizer(model: str, renderer, cfg=RVSConfig(render_batch=2), intrinsics=K):
        return ViewSynthesizer(renderer, names, poses, [intrinsics] * 3, cfg, 2, 1.0, tmp_path / "pose" / model / "rvs",
                               identity=renderer.identity, store_dir=store)

    first = tiny_room.renderer()
    views = synthesizer("wscloc", first).views(0)
    assert sum(len(c[2]) for c in first.rgb_calls) == 6
    # another model with the same poses (other training settings) renders nothing
    second = tiny_room.renderer()
    shared = synthesizer("dfnet-wscloc", second, RVSConfig(render_batch=2, refresh_epochs=5)).views(0)
    assert second.rgb_calls == [] and np.array_equal(shared.images, views.images)
    # a view missing from the store (an interrupted render) is the only one rendered again
    sorted(store.rglob("*.png"))[0].unlink()
    third = tiny_room.renderer()
    again = synthesizer("other", third)
    assert np.array_equal(again.views(0).images, views.images) and again.rendered == 1
    # other poses or another camera are other views; another field renders everything again
    next_round = synthesizer("x", tiny_room.renderer())
    next_round.render(1)
    assert next_round.rendered == 6
    other_camera = synthesizer("y", tiny_room.renderer(), intrinsics=tiny_room.intrinsics.scaled(20, 15))
    other_camera.render(0)
    assert other_camera.rendered == 6
    retrained = tiny_room.renderer()
    retrained.identity = "synthetic-tiny, retrained"
    fresh = synthesizer("z", retrained)
    fresh.render(0)
    assert fresh.rendered == 6 and [p.name for p in store.iterdir()] == [fresh.store.name]
