"""`wscloc run`: every stage in order on the built-in scene (at a test-sized preset), stages that
are complete are skipped, a second regressor joins an existing run, an interrupted stage leaves
the finished ones intact and resumes, bad input stops before any work."""

from __future__ import annotations

import json

import pytest

from wscloc.errors import WsclocError
from wscloc.stages import run as run_stage
from wscloc.stages.run import RunOptions, run_all

# The smallest run that goes through every stage: the tiny synthetic scene, every 2nd frame,
# a few WFT-NeRF and regressor steps.
TEST_PRESET = dict(
    scene="tiny",
    synth=dict(),
    every=2,
    nerf=dict(preset="tiny", backend="grid", steps=20, checkpoint_every=10, eval_max_frames=2),
    pose=dict(backbone="mobilenet_v3_small", hidden_dim=64, dropout=0.0, input_width=24, batch_size=4, steps=3,
              val_fraction=0.0, if_pairs=1, if_matches=16, if_start=0.0),
)


@pytest.fixture(autouse=True)
def _test_preset(monkeypatch):
    monkeypatch.setitem(run_stage.PRESETS, "test", TEST_PRESET)


def opts(run, **kw) -> RunOptions:
    return RunOptions(run=str(run), preset="test", init="noisy", device="cpu", progress=False, **kw)


def test_run_builtin_scene_all_stages_then_skips_and_adds_a_model(tmp_path, capsys):
    run = tmp_path / "wscloc-run"
    metrics = run_all(opts(run))
    out = capsys.readouterr()
    assert (tmp_path / "wscloc-run.scene" / "synth.json").is_file()  # the built-in scene beside RUN
    for part in ("prepare/config.json", "labels/initial/labels.json", "labels/refined/labels.json",
                 "pose/baseline/model.json", "pose/wscloc/model.json", "eval/metrics.json", "eval/report.html"):
        assert (run / part).is_file(), part
    assert set(metrics["models"]) == {"pose/baseline", "pose/wscloc"}
    assert metrics["models"]["pose/baseline"]["labels"] == "initial" and not metrics["models"]["pose/baseline"]["rvs"]
    assert metrics["models"]["pose/wscloc"]["labels"] == "refined" and metrics["models"]["pose/wscloc"]["interframe"]
    for m in metrics["models"].values():
        assert m["errors"]["trans_median"] >= 0 and m["errors"]["count"] == metrics["test_frames"]
    # the closing table: label errors before / after, one row per model, where the report is
    assert "WSCLoc run summary" in out.out and "label error" in out.out and "report:" in out.out
    assert "baseline" in out.out and "wscloc" in out.out
    on_disk = json.loads((run / "eval" / "metrics.json").read_text())
    assert on_disk["models"]["pose/wscloc"]["errors"] == pytest.approx(metrics["models"]["pose/wscloc"]["errors"])

    # again, with DFNet added: finished stages are skipped, DFNet trains beside PoseNet
    mtime = (run / "pose" / "wscloc" / "model.json").stat().st_mtime_ns
    metrics = run_all(opts(run, models=("posenet", "dfnet"), backbone="mobilenet_v3_small"))
    err = capsys.readouterr().err
    for stage in ("synth", "prepare", "label", "nerf", "pose (baseline)", "pose (wscloc)"):
        assert f"run: {stage}: complete, skipped" in err
    assert "run: pose (dfnet-wscloc) ..." in err
    assert (run / "pose" / "wscloc" / "model.json").stat().st_mtime_ns == mtime
    assert set(metrics["models"]) == {"pose/baseline", "pose/wscloc", "pose/dfnet-baseline", "pose/dfnet-wscloc"}
    assert metrics["models"]["pose/dfnet-wscloc"]["model"] == "dfnet"


def test_run_interrupted_stage_resumes_and_keeps_finished_ones(tmp_path, monkeypatch):
    run = tmp_path / "run"
    import wscloc.pose.train as pose_train

    real = pose_train.train_pose

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(pose_train, "train_pose", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run_all(opts(run))
    refined = run / "labels" / "refined" / "labels.json"
    assert refined.is_file() and not (run / "pose" / "baseline" / "model.json").exists()
    mtime = refined.stat().st_mtime_ns
    monkeypatch.setattr(pose_train, "train_pose", real)
    metrics = run_all(opts(run))
    assert refined.stat().st_mtime_ns == mtime  # the NeRF stage was not redone
    assert set(metrics["models"]) == {"pose/baseline", "pose/wscloc"}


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
