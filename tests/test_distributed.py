"""Data-parallel training under torchrun: two gloo processes on the CPU against one process.

Both ways draw the same global batch from the same seed; with two processes each trains on
half of it and DistributedDataParallel averages the gradients.  The pose regressor (no
dropout, GroupNorm) then follows the one-process trajectory up to float rounding.  The
field's sample positions along each ray come from a generator of each rank's own, so its
losses agree within the noise of those positions: on this scene the one- and two-process
runs differ by 0.2 % in loss and 3 mm in the refined labels, where another seed differs by
12 % and 3 cm; the tolerances below sit between the two.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from wscloc import distributed
from wscloc.cli import main
from wscloc.errors import WsclocError
from wscloc.formats.colmap import read_colmap_poses
from wscloc.pose.models import load_model

REPO = Path(__file__).resolve().parents[1]
TORCHRUN = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
LOSS_REL_TOL = 0.02
LABEL_TOL = 0.01  # refined camera centres, GT units (metres)

NERF_ARGS = ["--preset", "tiny", "--steps", "20", "--quiet", "--threads", "1", "--max-test-views", "1",
             "--set", "log_every=5", "--set", "checkpoint_every=10", "--set", "keep_checkpoints=2",
             "--set", "eval_max_frames=1"]
POSE_ARGS = ["--model", "posenet", "--backbone", "mobilenet_v3_small", "--labels", "refined", "--no-rvs", "--no-if",
             "--width", "24", "--steps", "16", "--batch-size", "4", "--val-fraction", "0", "--quiet", "--threads", "1",
             "--set", "hidden_dim=64", "--set", "dropout=0.0", "--set", "checkpoint_every=8"]


def _run_two_processes(args: list[str]) -> str:
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    for key in ("WORLD_SIZE", "RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(key, None)
    proc = subprocess.run(args, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    return proc.stderr


def _history(run: Path) -> list[dict]:
    return json.loads((run / "nerf" / "history.json").read_text())


def _centres(run: Path) -> dict[str, np.ndarray]:
    return {name: c2w[:3, 3] for name, (_, c2w) in read_colmap_poses(run / "labels" / "refined").items()}


def _assert_close_labels(a: Path, b: Path) -> None:
    ca, cb = _centres(a), _centres(b)
    assert set(ca) == set(cb)
    worst = max(float(np.linalg.norm(ca[n] - cb[n])) for n in ca)
    assert worst < LABEL_TOL, worst


def _one_and_two_processes(tiny_room, root: Path, frames: int, labels: str, command: str, args: list[str]):
    """Two copies of one tiny run, trained with ``command`` by one process (here) and by two
    under torchrun: (the first, the second, the second's stderr)."""
    base, _ = tiny_room.make_run(root / "base", n=frames, labels=(labels,))
    one, two = root / "one", root / "two"
    shutil.copytree(base.path, one)
    shutil.copytree(base.path, two)
    assert main([command, str(one), *args]) == 0
    return one, two, _run_two_processes([*TORCHRUN, "-m", "wscloc", command, str(two), *args])


@pytest.fixture(scope="module")
def nerf_runs(tiny_room, tmp_path_factory):
    return _one_and_two_processes(tiny_room, tmp_path_factory.mktemp("ddp_nerf"), 6, "initial", "nerf", NERF_ARGS)


def test_two_processes_train_the_field_as_one_does_and_rank_0_alone_writes(nerf_runs):
    one, two, log = nerf_runs
    h1, h2 = _history(one), _history(two)
    assert [r["step"] for r in h1] == [r["step"] for r in h2] == [5, 10, 15, 20]
    for a, b in zip(h1, h2):
        assert abs(a["loss"] - b["loss"]) < LOSS_REL_TOL * a["loss"], (a, b)
    _assert_close_labels(one, two)
    metrics = json.loads((two / "nerf" / "metrics.json").read_text())
    assert metrics["processes"] == 2 and metrics["steps"] == 20
    # one writer: one TensorBoard event file, each log line once, the checkpoints of one run
    assert len(list((two / "nerf" / "tb").glob("events.out.tfevents.*"))) == 1
    assert log.count("nerf: training-view PSNR") == 1
    assert sorted(p.name for p in (two / "nerf" / "checkpoints").iterdir()) == \
        ["step_0000010.safetensors", "step_0000020.safetensors"]


def test_a_two_process_checkpoint_resumes_in_one_process(nerf_runs, tmp_path, capsys):
    _, two, _ = nerf_runs
    run = tmp_path / "run"
    shutil.copytree(two, run)
    (run / "nerf" / "checkpoints" / "step_0000020.safetensors").unlink()  # as if stopped after step 10
    assert main(["nerf", str(run), *NERF_ARGS]) == 0
    assert "(step 10)" in capsys.readouterr().err
    metrics = json.loads((run / "nerf" / "metrics.json").read_text())
    assert metrics["resumed"] and metrics["steps"] == 20 and metrics["processes"] == 1
    last, expected = _history(run)[-1], _history(two)[-1]
    assert last["step"] == 20 and abs(last["loss"] - expected["loss"]) < LOSS_REL_TOL * expected["loss"]
    _assert_close_labels(run, two)


def test_two_processes_train_the_pose_regressor_as_one_does(tiny_room, tmp_path):
    one, two, log = _one_and_two_processes(tiny_room, tmp_path, 8, "refined", "pose", POSE_ARGS)
    fit1 = json.loads((one / "pose" / "model.json").read_text())["train_fit"]
    fit2 = json.loads((two / "pose" / "model.json").read_text())["train_fit"]
    # the same batches and averaged gradients: the same weights up to float rounding
    assert fit2["mean_translation"] == pytest.approx(fit1["mean_translation"], rel=1e-3)
    assert fit2["mean_rotation_deg"] == pytest.approx(fit1["mean_rotation_deg"], rel=1e-3)
    assert len(list((two / "pose" / "tensorboard").glob("events.out.tfevents.*"))) == 1
    # the model as one process saves it (no DistributedDataParallel wrapping in its names)
    assert load_model(two / "pose")[0].state_dict().keys() == load_model(one / "pose")[0].state_dict().keys()
    assert log.count("pose: training fit") == 1


def test_nproc_starts_the_command_under_torchrun_without_the_option(monkeypatch, tmp_path):
    started = []
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    monkeypatch.setattr(subprocess, "call", lambda cmd: started.append(cmd) or 0)
    assert main(["pose", str(tmp_path), "--nproc", "2", "--steps", "3"]) == 0
    assert main(["nerf", str(tmp_path), "--nproc=3"]) == 0
    assert started == [
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m", "wscloc", "pose",
         str(tmp_path), "--steps", "3"],
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=3", "-m", "wscloc", "nerf",
         str(tmp_path)]]
    assert not list(tmp_path.iterdir())  # the launcher itself writes nothing


def test_under_torchrun_only_the_trainers_run(monkeypatch, tmp_path, capsys):
    monkeypatch.setenv("WORLD_SIZE", "2")
    assert main(["eval", str(tmp_path)]) == 2
    assert "only nerf and pose train in parallel" in capsys.readouterr().err


def test_several_processes_refuse_a_gpu_named_for_all_of_them(monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("LOCAL_RANK", "0")
    with pytest.raises(WsclocError, match="names one GPU, but 2 processes need one each"):
        distributed.start(torch.device("cuda", 1))
