"""Per-step figures of the paper preset's two trainers on a GPU, from a finished run.

WFT-NeRF (``nerf --preset paper``) and WFT-Pose (``pose --preset paper``, the WSCLoc model:
refined labels, view synthesis, inter-frame loss) each take ``--warmup`` untimed steps, then
``--steps`` timed ones on the run's frames: steps/s, rays/s (NeRF), images/s (pose), peak
GPU memory, and the wall time a full paper-preset run of that stage projects to.  Nothing is
written into RUN: the NeRF trains in memory, the pose model into a temporary copy.

    python benchmarks/gpu_steps.py RUN --out gpu_steps.json     # RUN: e.g. a quick-preset run

benchmarks/gpu_check.sh runs it after a quick-preset run on CUDA.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import torch

from wscloc.device import pick_device
from wscloc.nerf.config import make_config
from wscloc.nerf.data import load_training_data
from wscloc.nerf.trainer import Trainer
from wscloc.pose.train import PoseTrainer
from wscloc.run_dir import RunDir
from wscloc.stages.run import POSE_RUNS, pose_config


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _peak_mb(device: torch.device) -> float | None:
    return torch.cuda.max_memory_allocated(device) / 2 ** 20 if device.type == "cuda" else None


def _reset_peak(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)


def time_nerf(run: RunDir, device: torch.device, warmup: int, steps: int) -> dict:
    full = make_config("paper")
    cfg = make_config("paper", device=str(device))
    tr = Trainer(load_training_data(run, log=lambda m: None), cfg, out_dir=None, device=device, tensorboard=False)
    for _ in range(warmup):
        tr.train_step()
    _sync(device)
    _reset_peak(device)
    t0 = time.perf_counter()
    for _ in range(steps):
        tr.train_step()
    _sync(device)
    seconds = (time.perf_counter() - t0) / steps
    return {"steps_per_s": 1 / seconds, "rays_per_s": cfg.rays_per_step / seconds, "rays_per_step": cfg.rays_per_step,
            "samples_per_ray": cfg.n_coarse + cfg.n_fine, "peak_memory_mb": _peak_mb(device),
            "paper_steps": full.steps, "projected_hours": full.steps * seconds / 3600}


def time_pose(run: RunDir, device: torch.device, warmup: int, steps: int) -> dict:
    full = pose_config("posenet", "paper", POSE_RUNS["wscloc"])
    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / "run"
        shutil.copytree(run.path, copy, ignore=shutil.ignore_patterns("pose", "eval"))
        cfg = pose_config("posenet", "paper", {**POSE_RUNS["wscloc"], "if_start": 0.0}, device=str(device),
                          name="gpu-steps")
        trainer = PoseTrainer(copy, cfg, log=lambda m: None, progress=False)
        st = trainer._setup()  # the trainer's own set-up and step, without its checkpoints and logs
        for step in range(warmup):
            trainer._step(st, step)
        _sync(device)
        _reset_peak(device)
        t0 = time.perf_counter()
        for step in range(warmup, warmup + steps):
            trainer._step(st, step)
        _sync(device)
        seconds = (time.perf_counter() - t0) / steps
    images = cfg.batch_size + 2 * cfg.if_pairs
    return {"steps_per_s": 1 / seconds, "images_per_s": images / seconds, "images_per_step": images,
            "input_size": [st.width, st.height], "peak_memory_mb": _peak_mb(device), "paper_steps": full.steps,
            "projected_hours_per_model": full.steps * seconds / 3600}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="a finished run (labels/initial, labels/refined and nerf/)")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--out", type=Path, default=None, help="JSON file of the figures")
    args = ap.parse_args(argv)
    device = pick_device(args.device)
    run = RunDir(args.run)
    figures = {"device": str(device), "card": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
               "torch": torch.__version__, "run": str(args.run), "timed_steps": args.steps,
               "nerf": time_nerf(run, device, args.warmup, args.steps),
               "pose": time_pose(run, device, args.warmup, args.steps)}
    n, p = figures["nerf"], figures["pose"]
    figures["projected_paper_run_hours"] = n["projected_hours"] + 2 * p["projected_hours_per_model"]
    print(f"{figures['card']}: nerf (paper) {n['steps_per_s']:.2f} steps/s, {n['rays_per_s']:.0f} rays/s, peak "
          f"{n['peak_memory_mb'] or 0:.0f} MB, {n['paper_steps']} steps = {n['projected_hours']:.2f} h; pose (paper) "
          f"{p['steps_per_s']:.2f} steps/s, {p['images_per_s']:.0f} images/s, peak {p['peak_memory_mb'] or 0:.0f} MB, "
          f"{p['paper_steps']} steps = {p['projected_hours_per_model']:.2f} h per model; a paper-preset run (NeRF + "
          f"baseline + WSCLoc regressors, the baseline at the WSCLoc model's step time: an upper bound) projects to "
          f"{figures['projected_paper_run_hours']:.2f} h")
    if args.out:
        args.out.write_text(json.dumps(figures, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
