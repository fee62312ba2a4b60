"""`wscloc run A B ... [--jobs N]`: which arguments are datasets and which a run directory, each
scene in its own run (one after another or in processes of their own), a failing scene
reported beside the others, and the table over them all.  The per-scene runner is replaced
by a stand-in here: what one scene runs is `run_all`, which tests/test_run.py covers."""

from __future__ import annotations

import os
import time
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from wscloc.cli import main
from wscloc.errors import WsclocError
from wscloc.run_dir import RunDir
from wscloc.stages import run as run_stage
from wscloc.stages.run import RunOptions, plan_runs, run_scene, run_scenes, scene_log_path, scenes_table


def _dataset(path: Path) -> str:
    path.mkdir(parents=True)
    (path / "frame.png").write_bytes(b"")
    return str(path)


def _metrics(t_initial: float, models: dict[str, tuple[float, float]]) -> dict:
    return {"labels": {"initial": {"errors": {"trans_median": t_initial}},
                       "refined": {"errors": {"trans_median": t_initial / 4}}},
            "models": {name: {"errors": {"trans_median": t, "rot_median_deg": r}} for name, (t, r) in models.items()},
            "report": "R/eval/report.html"}


def stand_in_runner(opts: RunOptions, log_file: Path | None = None) -> dict:
    """A scene that 'runs' by writing its process id and torch threads where its output would go;
    in a process of its own it then waits for its sibling's, which only scenes running at once
    both get to."""
    if log_file is not None:
        Path(log_file).write_text(f"{os.getpid()} {torch.get_num_threads()}")
        deadline = time.monotonic() + 120
        while len(list(Path(log_file).parent.glob("*-run.log"))) < 2:
            assert time.monotonic() < deadline, "the other scene did not run at the same time"
            time.sleep(0.05)
    return {"data": opts.data, "run": opts.run or run_stage.default_run_name(opts.data), "seconds": 1.0,
            "metrics": _metrics(0.1, {"pose/wscloc": (0.05, 2.0)})}


def test_the_arguments_name_one_dataset_and_its_run_or_several_datasets(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    a, b, c = (_dataset(tmp_path / n) for n in ("a", "b", "c"))
    assert plan_runs([]) == [(None, None)]
    assert plan_runs([a]) == [(a, None)]
    assert plan_runs([a, "new-run"]) == [(a, "new-run")]  # RUN not made yet
    RunDir.write_run_json(tmp_path / "old-run", "x")
    (tmp_path / "empty").mkdir()
    assert plan_runs([a, str(tmp_path / "old-run")]) == [(a, str(tmp_path / "old-run"))]  # an existing run
    assert plan_runs([a, str(tmp_path / "empty")]) == [(a, str(tmp_path / "empty"))]  # a folder made for it
    assert plan_runs(["builtin", "r"]) == [("builtin", "r")]
    assert plan_runs([a, b]) == [(a, None), (b, None)]
    assert plan_runs([a, b, c, "builtin"]) == [(a, None), (b, None), (c, None), ("builtin", None)]
    with pytest.raises(WsclocError, match="missing: no such dataset"):
        plan_runs([a, b, "missing"])
    other_a = _dataset(tmp_path / "elsewhere" / "a")
    with pytest.raises(WsclocError, match="would both run into a-run"):
        plan_runs([a, other_a])


def test_scenes_run_in_order_one_after_another_or_in_processes_of_their_own(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    scenes = [RunOptions(data=_dataset(tmp_path / n)) for n in ("a", "b")]
    rows = run_scenes(scenes, jobs=1, runner=stand_in_runner)
    assert [r["run"] for r in rows] == ["a-run", "b-run"]
    assert not scene_log_path(scenes[0]).exists()  # in this process, output as usual
    rows = run_scenes(scenes, jobs=2, runner=stand_in_runner, threads=1)
    assert [r["run"] for r in rows] == ["a-run", "b-run"]
    written = [scene_log_path(o).read_text().split() for o in scenes]
    pids = {int(pid) for pid, _ in written}
    assert all(threads == "1" for _, threads in written)
    assert (tmp_path / "a-run.log").is_file() and len(pids) == 2 and os.getpid() not in pids


def test_a_failing_scene_is_a_row_not_an_exception(tmp_path):
    row = run_scene(RunOptions(data=str(tmp_path / "missing"), run=str(tmp_path / "r")))
    assert row["data"] == str(tmp_path / "missing") and "dataset not found" in row["error"]
    assert not (tmp_path / "r").exists()


def test_the_table_covers_every_scene_and_model_and_names_failures():
    rows = [{"data": "a", "run": "a-run", "seconds": 61.0,
             "metrics": _metrics(0.2, {"pose/baseline": (0.3, 9.0), "pose/wscloc": (0.1, 3.0)})},
            {"data": "b", "run": "b-run", "seconds": 5.0, "error": "b: dataset not found"},
            {"data": "c", "run": "c-run", "seconds": 30.0, "metrics": _metrics(0.4, {"pose/dfnet-wscloc": (0.2, 4.0)})}]
    text = scenes_table(rows)
    lines = text.splitlines()
    assert "3 scenes, 2 finished" in text
    head = next(line for line in lines if line.strip().startswith("scene"))
    assert "pose/baseline" in head and "pose/wscloc" in head and "pose/dfnet-wscloc" in head
    row_a = next(line for line in lines if line.strip().startswith("a "))
    assert "0.2 -> 0.05" in row_a and "0.3 / 9" in row_a and "0.1 / 3" in row_a and "61 s" in row_a
    row_b = next(line for line in lines if line.strip().startswith("b "))
    assert "failed" in row_b
    assert "b: b: dataset not found" in text and "a: report R/eval/report.html" in text


def test_the_command_runs_each_dataset_and_fails_when_one_did(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    a, b = _dataset(tmp_path / "a"), _dataset(tmp_path / "b")
    ran = []

    def runner(opts, log_file=None):
        ran.append(opts)
        return stand_in_runner(opts) if opts.data == a else {**stand_in_runner(opts), "error": "broken"}

    monkeypatch.setattr(run_stage, "run_scene", runner)
    assert main(["run", a, b, "--preset", "quick", "--seed", "3", "--quiet"]) == 2
    assert [o.data for o in ran] == [a, b] and all(o.preset == "quick" and o.seed == 3 and not o.progress for o in ran)
    out = capsys.readouterr().out
    assert "2 scenes, 1 finished" in out and f"{b}: broken" in out
    ran.clear()
    monkeypatch.setattr(run_stage, "run_scene", lambda opts, log_file=None: ran.append(opts) or stand_in_runner(opts))
    assert main(["run", a, b]) == 0 and len(ran) == 2
    assert replace(ran[0], data=None) == replace(ran[1], data=None)  # the same settings for every scene
