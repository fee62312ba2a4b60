"""Stage 3, ``wscloc nerf RUN``: WFT-NeRF trained jointly with one sim(3) correction per kept
frame, from the initial labels; writes RUN/nerf/ and RUN/labels/refined/.

RUN/nerf/ holds config.json (the `NerfConfig`), checkpoints/ (the last ``keep_checkpoints``,
see `wscloc.nerf.checkpoint`; resumed automatically), tb/ (TensorBoard), history.json (the
logged training records) and metrics.json (final training / test PSNR, label quality, time,
memory).  RUN/labels/refined/ is a COLMAP text model of the refined labels in the frame of
the initial ones, with wscloc.json (per-frame sim(3) scales), labels.json (the per-frame
status) and, when ground truth is known, quality.json.

The parser is generated from `NerfConfig`; ``--preset`` takes a NeRF preset or a run preset
(default ``standard``: the NeRF ``wscloc run`` trains).
"""

from __future__ import annotations

import resource
import shutil
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from .. import distributed
from ..config import Option, StageCommand, add_training_processes, apply_torch_threads, nest, overrides_from_args
from ..device import pick_device
from ..formats.colmap import write_colmap_text
from ..io import atomic_directory, atomic_write_json
from ..metrics import ROTATION_ONLY_STATUSES, format_quality, label_quality
from ..nerf.checkpoint import checkpoints_dir
from ..nerf.config import DEFAULT_PRESET, NerfConfig, make_config
from ..nerf.data import load_training_data
from ..nerf.evaluation import read_test_image, test_view_psnr, trainer_renderer, training_view_psnr
from ..nerf.trainer import Trainer
from ..run_dir import LABELS_JSON, QUALITY_JSON, RunDir

def main(config: NerfConfig, run: str | Path | RunDir, *, overwrite: bool = False, progress: bool = True,
         log=None) -> dict:
    """Train (or resume) WFT-NeRF on a run; write RUN/nerf/ and RUN/labels/refined/; returns
    RUN/nerf/metrics.json.  ``overwrite`` discards the checkpoints and starts over.

    Under torchrun every rank trains its share of each batch (`wscloc.distributed`); rank 0
    alone logs and writes, and the other ranks return {} once training is done."""
    log = log or (lambda m: print(m, file=sys.stderr, flush=True))
    cfg = config
    device = distributed.start(pick_device(cfg.device))
    if not distributed.is_main():
        log, progress = (lambda m: None), False
    run = run if isinstance(run, RunDir) else RunDir(run)
    run.check()
    data = load_training_data(run, log=log)
    out_dir = run.nerf_dir
    if overwrite and out_dir.exists():
        distributed.on_main(_discard_training, out_dir)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        tr = Trainer(data, cfg, out_dir=out_dir, device=device, log=log)
    resumed = tr.resume()
    if distributed.is_main():
        atomic_write_json(run.nerf_config_json, cfg.to_dict())
    n = tr.norm
    log(f"nerf: {len(data.names)} frames, backend {cfg.backend}, preset {cfg.preset}, device {device}; "
        f"scene centre {np.round(n.centre, 3).tolist()}, scale {n.scale:.4g}, near {n.near:.3g}, far {n.far:.3g} "
        f"(normalised; from {n.source})")
    if tr.epipolar_matches:
        pairs = data.match_pairs or []
        cross = sum(1 for i, j, _, _ in pairs if data.sequences[i] != data.sequences[j])
        log(f"nerf: epipolar loss on {tr.epipolar_matches} verified matches of {len(pairs)} frame pairs "
            f"({cross} across sequences)")
    if tr.step >= cfg.steps:
        log(f"nerf: already trained ({tr.step} steps); re-evaluating")
    t0 = time.perf_counter()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    try:
        tr.train(progress_bar=progress)
    finally:
        tr.close()
        if distributed.is_main():
            atomic_write_json(run.nerf_history_json, tr.history)
    if not distributed.is_main():
        return {}
    seconds = time.perf_counter() - t0
    metrics = {"steps": tr.step, "resumed": resumed, "train_seconds": seconds, "device": str(device),
               "processes": distributed.world_size(),
               "normalization": tr.norm.to_dict(), "poses": tr.poses.update_size()}
    metrics["peak_memory_mb"] = _peak_memory_mb(device)
    write_refined_labels(run, tr, metrics, log)
    r = trainer_renderer(tr)
    tv = training_view_psnr(r, data, cfg.eval_max_frames, cfg.eval_width)
    metrics["train_views"] = tv
    log(f"nerf: training-view PSNR {tv['psnr_mean']:.2f} dB (static only {tv['psnr_static_mean']:.2f} dB) "
        f"on {len(tv['frames'])} frames")
    tests = test_view_psnr(r, data, cfg.test_views, cfg.test_pose_steps, read=lambda v: read_test_image(run, v),
                           width=cfg.eval_width)
    if tests is not None:
        metrics["test_views"] = tests
        msg = f"nerf: test-view PSNR {tests['psnr_mean']:.2f} dB on {len(tests['views'])} views at aligned GT poses"
        if "psnr_optimised_mean" in tests:
            msg += f", {tests['psnr_optimised_mean']:.2f} dB after {cfg.test_pose_steps} pose steps"
        log(msg)
    atomic_write_json(run.nerf_metrics_json, metrics)
    return metrics


def _discard_training(out_dir: Path) -> None:
    for sub in (checkpoints_dir(out_dir), out_dir / "tb"):
        shutil.rmtree(sub, ignore_errors=True)


def _peak_memory_mb(device: torch.device) -> float:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2 ** 20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kB


def refined_status(tr: Trainer) -> tuple[dict[str, str], list[dict]]:
    """Each kept frame's refined status (its initial one, or "completed" when render-and-match
    placed it), and the frames dropped: never placed, so never trained on, with the reason.  A
    rotation-only frame (`ROTATION_ONLY_STATUSES`) the field did not place keeps its status:
    its rotation is still a label for the regressor."""
    status, dropped = {}, []
    for i, n in enumerate(tr.data.names):
        if n in tr.placements:
            status[n] = "completed"
        elif bool(tr.active[i]) or tr.data.flags.get(n) in ROTATION_ONLY_STATUSES:
            status[n] = tr.data.flags.get(n, "given")
        else:
            why = tr.failed_placements.get(n, {}).get("reason") or "render-and-match was not tried (complete_at is empty)"
            dropped.append({"name": n, "reason": f"interpolated label, not placed by the radiance field: {why}"})
    return status, dropped


def write_refined_labels(run: RunDir, tr: Trainer, metrics: dict, log=print) -> None:
    """RUN/labels/refined: COLMAP text model + wscloc.json + labels.json (+ quality.json)."""
    data = tr.data
    status, dropped = refined_status(tr)
    keep = [i for i, n in enumerate(data.names) if n in status]
    names = [data.names[i] for i in keep]
    refined = tr.refined_c2w()[keep]
    # a rotation-only frame the field never trained on keeps its initial label (same frame)
    for k, i in enumerate(keep):
        if not bool(tr.active[i]) and status[data.names[i]] in ROTATION_ONLY_STATUSES:
            refined[k] = data.init_c2w[i]
    scales = tr.refined_scales()[keep]
    with atomic_directory(run.labels_dir("refined"), overwrite=True) as tmp:
        write_colmap_text(tmp, list(zip(names, [data.intrinsics[i] for i in keep], refined)), None,
                          sidecar={"init": "nerf", "refined_from": "initial",
                                   "sim3_scale": {n: float(s) for n, s in zip(names, scales)}})
        atomic_write_json(tmp / LABELS_JSON, {
            "init": "nerf", "refined_from": "initial", "steps": tr.step,
            "frames": [{"name": data.names[i], "sequence": data.sequences[i], "time_index": int(data.time_indices[i]),
                        "status": status[data.names[i]], "sim3_scale": float(sc),
                        **({"placement": tr.placements[data.names[i]]} if data.names[i] in tr.placements else {})}
                       for i, sc in zip(keep, scales)],
            "dropped": dropped})
        counts = {s: sum(1 for v in status.values() if v == s) for s in sorted(set(status.values()))}
        metrics["label_status"] = {**counts, "dropped": len(dropped)}
        if tr.placements or dropped:
            log(f"nerf: {len(tr.placements)} frame(s) SfM left out placed by render-and-match, {len(dropped)} dropped"
                + (f" (e.g. {dropped[0]['name']}: {dropped[0]['reason']})" if dropped else ""))
        if data.gt_c2w is not None:
            gt = dict(zip(data.names, data.gt_c2w))
            q = label_quality(dict(zip(names, refined)), gt, status=status)
            q0 = label_quality(dict(zip(data.names, data.init_c2w)), gt, status=data.flags)
            q["init"] = "nerf"
            q["initial"] = q0.get("errors")
            atomic_write_json(tmp / QUALITY_JSON, q)
            metrics["label_quality"] = {"initial": q0.get("errors"), "refined": q.get("errors")}
            log(format_quality(q, units="GT units").replace("label error", "refined label error"))
            if q0.get("errors"):
                e = q0["errors"]
                log(f"  (initial labels: median {e['trans_median']:.4f} / {e['rot_median_deg']:.3f} deg)")


def _config(args) -> NerfConfig:
    """The preset (``make_config``: its field options belong to its backend), then the flags
    (the ablation switches among them), then --set."""
    return make_config(args.preset, **nest(overrides_from_args(args)))


def _command(args) -> int:
    apply_torch_threads(args)
    main(_config(args), args.run, overwrite=args.overwrite, progress=not args.quiet)
    return 0


OPTIONS = (
    Option("--backend", "backend", "field backend: mlp (paper-faithful) or grid (fast) (default: the preset's)",
           type=str),
    Option("--steps", "steps", "training steps (default: the preset's)", type=int),
    Option("--near", "near", "near z-depth in normalised scene units (default: derived)", type=float),
    Option("--far", "far", "far z-depth in normalised scene units (default: derived)", type=float),
    Option("--seed", "seed", "random seed", type=int),
    Option("--background", "background", "sky: a learned colour behind the volume for rays that leave the scene "
           "(outdoor scenes with sky); none: every ray ends on a surface (default: the preset's)",
           choices=("none", "sky"), type=str),
    Option("--device", "device", "auto (cuda if available), cpu, cuda, cuda:1 ...", type=str),
    Option("--max-test-views", "test_views", "test views rendered for the test PSNR (0 = all) (default: the "
           "preset's)", type=int),
    # the paper's ablations, one switch each
    Option("--no-scale", "use_scale", "ablation: SE(3) corrections only (no per-frame scale)", const=False),
    Option("--no-time", "time_encoding", "ablation: no explicit time encoding", const="none"),
    Option("--no-c2f", "coarse_to_fine", "ablation: full positional encoding from the first step (no "
           "coarse-to-fine)", const=False),
    Option("--no-transient", "transient", "ablation: no transient head (plain MSE loss)", const=False),
    Option("--uniform-rays", "uniform_rays", "ablation: uniform rays only (no SIFT-keypoint rays; implies no "
           "reprojection loss)", const=True),
    Option("--no-match", "match_weight", "ablation: no keypoint reprojection loss (beyond the paper; the paper "
           "preset has none)", const=0.0),
    Option("--no-epipolar", "epipolar_weight", "ablation: no epipolar loss of the verified matches (beyond the "
           "paper; the paper preset has none)", const=0.0),
)


COMMAND = StageCommand(
    name="nerf", description="Train the WFT-NeRF radiance field jointly with one sim(3) correction per kept frame, starting "
                "from RUN/labels/initial.  Resumes from the last checkpoint in RUN/nerf/checkpoints.  Writes the "
                "refined labels (COLMAP text) to RUN/labels/refined with quality.json when ground truth is known, "
                "and RUN/nerf/metrics.json (training / test-view PSNR).  TensorBoard logs: RUN/nerf/tb.  Presets: "
                "the run presets (quick, standard = the NeRF of `wscloc run`), or a NeRF preset: paper (DFNet "
                "NeRF-H scale, GPU), small (MLP at CPU size), fast (grid backend), tiny (tests).  --set takes any "
                "key of wscloc/nerf/config.py NerfConfig, e.g. --set lr_phi=5e-4 --set field_options.width=128.",
    config=NerfConfig, options=OPTIONS, run=_command,
    preset_kind="nerf", default_preset=DEFAULT_PRESET,
    overwrite_help="discard existing checkpoints and start over",
    extra=add_training_processes,
)
register = COMMAND.register
