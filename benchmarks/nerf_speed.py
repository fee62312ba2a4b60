"""Fast grid backend vs the paper-faithful MLP field, side by side (issue 7).

On the built-in ``room`` scene at 10 % with noisy initial labels (0.1 m, 5 deg), in one run on
one machine:

1. **end to end** -- each backend trains with its preset in its own subprocess (so peak
   memory is its own): wall time, training throughput (rays and field samples per second per
   training step), peak memory, final training-view PSNR (``wscloc.nerf.evaluation.
   training_view_psnr``: full images, 4 frames, static + transient composite) and label
   error (median translation / rotation after one Sim(3) to ground truth).  The fast backend
   is evaluated every ``--eval-every`` steps (evaluation time excluded from its clock) to
   find when it first reaches the MLP's final PSNR *and* label accuracy.
2. **the cheap wins** on the fast backend (and threads / bf16 on the MLP), each timed
   against the same trained state: intra-op threads 1 vs 2, bf16 autocast of the MLPs (with
   the render difference it causes), ``torch.compile`` of the MLPs (compile time and step
   time), atlas vs native 3-D lookups, occupancy skipping / early termination / hierarchical
   refinement switched off, and vectorised ray batching (one batched render call vs chunks).
3. **the NeRF stage** (``wscloc.stages.nerf.main``, training + refined labels +
   evaluation) with the fast preset, timed as ``wscloc run`` runs it.

    python benchmarks/nerf_speed.py --workdir /tmp/nerf_speed          # everything
    python benchmarks/nerf_speed.py --run RUN --skip-e2e                # cheap wins only
    python benchmarks/nerf_speed.py --run RUN --inference --threads 2   # rendering a trained field

The scene, ``prepare --every 10`` and ``label --init noisy`` are made in ``--workdir`` unless
``--run`` names a prepared, labelled run.  Results: ``--out`` (JSON) and a summary on stdout;
docs/BENCHMARKS.md ("nerf_speed") records a run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve()


# -- the data ------------------------------------------------------------------------------------


def ensure_run(workdir: Path, threads: int) -> Path:
    """workdir/room (wscloc synth --preset room) and workdir/run10 (prepare --every 10, label
    --init noisy 0.1 m / 5 deg); reused when present."""
    from wscloc.cli import main as wscloc

    workdir.mkdir(parents=True, exist_ok=True)
    data, run = workdir / "room", workdir / "run10"
    if not (data / "synth.json").is_file():
        _check(wscloc(["synth", str(data), "--preset", "room"]), "synth")
    if not (run / "labels" / "initial" / "labels.json").is_file():
        if run.exists():
            shutil.rmtree(run)
        _check(wscloc(["prepare", str(data), str(run), "--every", "10", "--quiet", "--threads", str(threads)]), "prepare")
        _check(wscloc(["label", str(run), "--init", "noisy", "--noise-t", "0.1", "--noise-r", "5"]), "label")
    return run


def _check(rc: int, what: str) -> None:
    if rc:
        raise SystemExit(f"nerf_speed: wscloc {what} failed (exit {rc})")


# -- configurations ------------------------------------------------------------------------------


def mlp_config(steps: int | None):
    """The paper-faithful MLP field at the CPU ("small") preset of the trainer."""
    from wscloc.nerf.config import make_config

    over = {} if steps is None else {"steps": steps}
    return make_config("small", backend="mlp", **over)


def fast_config(steps: int | None):
    """The fast backend with the trainer's ``fast`` preset (what `wscloc run` uses)."""
    from wscloc.nerf.config import make_config

    over = {} if steps is None else {"steps": steps}
    return make_config("fast", **over)


# -- worker: one training run in this process ------------------------------------------------------


def _rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _field_samples(tr, rays: int) -> tuple[int, int]:
    """(field evaluations with gradient, density-only queries) of the last training step."""
    field = tr.model.field
    occ = getattr(field, "occupancy", None)
    if occ is not None:
        st = occ.last_stats
        return int(st.get("samples", 0)), int(st.get("proposals", 0))
    c = tr.cfg
    # hierarchical renderer: base network on n_coarse samples, fine networks on n_coarse + n_fine
    return rays * (c.n_coarse + c.n_coarse + c.n_fine), 0


def evaluate(tr, frames: int) -> dict:
    import torch

    from wscloc.nerf.evaluation import trainer_renderer, training_view_psnr
    from wscloc.metrics import aligned_pose_errors

    with torch.no_grad():
        tv = training_view_psnr(trainer_renderer(tr), tr.data, frames)
    e = aligned_pose_errors(tr.refined_c2w(), tr.data.gt_c2w)["summary"]
    return {"step": tr.step, "psnr": tv["psnr_mean"], "psnr_static": tv["psnr_static_mean"],
            "label_t": e["trans_median"], "label_r": e["rot_median_deg"]}


def worker(args) -> dict:
    import warnings

    import numpy as np
    import torch

    torch.set_num_threads(args.threads)
    from wscloc.nerf.data import load_training_data
    from wscloc.metrics import aligned_pose_errors
    from wscloc.nerf.trainer import Trainer
    from wscloc.run_dir import RunDir

    cfg = mlp_config(args.steps) if args.worker == "mlp" else fast_config(args.steps)
    data = load_training_data(RunDir(args.run), log=lambda s: None)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        tr = Trainer(data, cfg, out_dir=None, tensorboard=False)
    rss_before = _rss_mb()
    e0 = aligned_pose_errors(tr.refined_c2w(), data.gt_c2w)["summary"]
    out = {"backend": cfg.backend, "config": cfg.to_dict(), "threads": args.threads,
           "initial_label_t": e0["trans_median"], "initial_label_r": e0["rot_median_deg"],
           "rss_before_training_mb": rss_before}
    if cfg.backend == "grid":
        from wscloc.nerf.grid_field import describe

        out["field"] = describe(tr.model.field)
    step_times, samples, proposals, curve = [], [], [], []
    train_clock = 0.0
    while tr.step < cfg.steps:
        t = time.perf_counter()
        tr.train_step()
        dt = time.perf_counter() - t
        train_clock += dt
        step_times.append(dt)
        s, p = _field_samples(tr, cfg.rays_per_step)
        samples.append(s)
        proposals.append(p)
        if args.eval_every and tr.step % args.eval_every == 0 and tr.step < cfg.steps:
            ev = evaluate(tr, args.eval_frames)
            ev["train_seconds"] = train_clock
            curve.append(ev)
            print(f"  [{cfg.backend}] step {tr.step}: {train_clock:.0f} s, PSNR {ev['psnr']:.2f}, labels "
                  f"{ev['label_t']:.4f} / {ev['label_r']:.2f} deg", flush=True)
    final = evaluate(tr, args.eval_frames)
    final["train_seconds"] = train_clock
    curve.append(final)
    st = np.asarray(step_times)
    sa = np.asarray(samples, dtype=np.float64)
    tail = slice(int(0.8 * len(st)), None)
    out.update({
        "steps": int(tr.step), "train_seconds": train_clock, "final": final, "curve": curve,
        "step_ms_mean": float(st.mean() * 1e3), "step_ms_last20pct": float(st[tail].mean() * 1e3),
        "rays_per_s": float(cfg.rays_per_step / st.mean()),
        "rays_per_s_last20pct": float(cfg.rays_per_step / st[tail].mean()),
        "samples_per_step_mean": float(sa.mean()), "samples_per_step_last20pct": float(sa[tail].mean()),
        "samples_per_s": float(sa.sum() / st.sum()), "samples_per_s_last20pct": float(sa[tail].sum() / st[tail].sum()),
        "proposal_queries_per_step_mean": float(np.mean(proposals)),
        "peak_rss_mb": _rss_mb(),
    })
    if torch.cuda.is_available() and tr.device.type == "cuda":
        out["peak_cuda_mb"] = torch.cuda.max_memory_allocated() / 2 ** 20
    return out


# -- cheap wins ------------------------------------------------------------------------------------


def _time_steps(tr, n: int) -> float:
    """Mean seconds per training step over n steps (after one untimed step), then the
    trainer's state is left where it ended (each variant starts from the same checkpoint)."""
    tr.train_step()
    t = time.perf_counter()
    for _ in range(n):
        tr.train_step()
    return (time.perf_counter() - t) / n


def wins(args) -> dict:
    import contextlib
    import warnings

    import torch

    from wscloc.nerf.checkpoint import strip_prefix, trainer_tensors
    from wscloc.nerf.losses import psnr
    from wscloc.nerf.data import load_training_data
    from wscloc.nerf.trainer import Trainer
    from wscloc.run_dir import RunDir

    torch.set_num_threads(1)
    data = load_training_data(RunDir(args.run), log=lambda s: None)
    res: dict = {"warm_steps": args.wins_warm, "timed_steps": args.wins_steps}

    def make(cfg):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            return Trainer(data, cfg, out_dir=None, tensorboard=False)

    # a trained state of the fast backend, restored before every variant
    cfg = fast_config(None)
    tr = make(cfg)
    for _ in range(args.wins_warm):
        tr.train_step()
    snap = {k: v.clone() for k, v in trainer_tensors(tr).items()}
    step0 = tr.step
    field = tr.model.field
    occ = field.occupancy
    res["occupied_fraction"] = occ.occupied_fraction()

    def restore():
        tr.model.load_state_dict(strip_prefix(snap, "model."))
        tr.poses.load_state_dict(strip_prefix(snap, "poses."))
        tr.generator.set_state(snap["rng.sample"])
        tr.step = step0

    def variant(name, setup=None, teardown=None, threads=1, ctx=contextlib.nullcontext):
        restore()
        torch.set_num_threads(threads)
        if setup:
            setup()
        with ctx():
            sec = _time_steps(tr, args.wins_steps)
        if teardown:
            teardown()
        torch.set_num_threads(1)
        res.setdefault("fast", {})[name] = {"step_ms": sec * 1e3,
                                            "samples_per_step": occ.last_stats.get("samples", 0)}
        print(f"  fast / {name}: {sec * 1e3:.0f} ms per step", flush=True)

    oc = occ.cfg
    variant("baseline (1 thread, fp32, atlas, occupancy + termination + refinement)")
    variant("2 threads", threads=2)
    variant("bf16 MLPs", setup=lambda: setattr(field.cfg, "mlp_dtype", "bfloat16"),
            teardown=lambda: setattr(field.cfg, "mlp_dtype", "float32"))
    variant("native 3-D grid_sample", setup=lambda: setattr(field.cfg, "interpolation", "native"),
            teardown=lambda: setattr(field.cfg, "interpolation", "auto"))
    term = oc.termination
    variant("no early termination", setup=lambda: setattr(oc, "termination", 0.0),
            teardown=lambda: setattr(oc, "termination", term))
    fine = oc.fine_samples
    variant("no hierarchical refinement (strided proposals only)", setup=lambda: setattr(oc, "fine_samples", 0),
            teardown=lambda: setattr(oc, "fine_samples", fine))
    saved_field_occ = field.occupancy

    def no_occ():
        field.occupancy = None

    def back():
        field.occupancy = saved_field_occ

    variant(f"no occupancy grid (hierarchical renderer, {cfg.n_coarse} + {cfg.n_fine} samples)", setup=no_occ,
            teardown=back)

    # the trainer's per-parameter finiteness checks (gradients before the step, parameters after
    # it) vs one fused check, on the fast field's parameters
    restore()
    tr.train_step()
    params = [p for p in tr.model.parameters() if p.grad is not None]
    t = time.perf_counter()
    for _ in range(5):
        ok = all(bool(torch.all(torch.isfinite(p.grad))) for p in params)
        ok &= all(bool(torch.all(torch.isfinite(p))) for p in params)
    per_param = (time.perf_counter() - t) / 5
    t = time.perf_counter()
    for _ in range(5):
        ok2 = bool(torch.isfinite(torch.stack([p.grad.sum() for p in params] + [p.sum() for p in params])).all())
    fused = (time.perf_counter() - t) / 5
    res["finite_checks"] = {"per_parameter_ms": per_param * 1e3, "fused_sums_ms": fused * 1e3, "agree": ok == ok2,
                            "parameters": sum(p.numel() for p in params)}
    print(f"  trainer finiteness checks: {per_param * 1e3:.1f} ms per step (per parameter) vs "
          f"{fused * 1e3:.1f} ms (one fused sum check)", flush=True)

    # bf16 accuracy: one training-view render with fp32 and with bf16 MLPs
    restore()
    from wscloc.nerf.evaluation import trainer_renderer

    r = trainer_renderer(tr)
    name = data.names[0]
    P = r.refined_c2w(name)
    codes = r.codes_for_frame(name)
    gt = torch.from_numpy(data.images[0]).float() / 255
    with torch.no_grad():
        a = r.render(P, data.intrinsics[0], codes, with_transient=True).rgb[0]
        field.cfg.mlp_dtype = "bfloat16"
        b = r.render(P, data.intrinsics[0], codes, with_transient=True).rgb[0]
        field.cfg.mlp_dtype = "float32"
    a, b = torch.as_tensor(a).float(), torch.as_tensor(b).float()
    res["bf16_render"] = {"max_abs_diff": float((a - b).abs().max()), "mean_abs_diff": float((a - b).abs().mean()),
                          "psnr_fp32": psnr(a, gt), "psnr_bf16": psnr(b, gt)}
    print(f"  bf16 render: PSNR {res['bf16_render']['psnr_fp32']:.2f} (fp32) vs {res['bf16_render']['psnr_bf16']:.2f} "
          f"(bf16), max |diff| {res['bf16_render']['max_abs_diff']:.4f}", flush=True)

    # vectorised ray batching: one full image, rendered in chunks of different sizes
    from wscloc.nerf import api

    res["inference"] = {}
    for chunk in (256, 2048, 16384):
        tr.cfg.render_chunk = chunk
        r = trainer_renderer(tr)
        t = time.perf_counter()
        with torch.no_grad():
            r.render(P, data.intrinsics[0], codes)
        sec = time.perf_counter() - t
        n = data.intrinsics[0].width * data.intrinsics[0].height
        res["inference"][str(chunk)] = {"seconds": sec, "rays_per_s": n / sec}
        print(f"  fast / render 1 image in chunks of {chunk} rays: {sec:.2f} s ({n / sec:.0f} rays/s)", flush=True)
    _ = api

    # torch.compile of the MLPs (dynamic shapes)
    restore()
    try:
        plain = {k: field.__dict__[k] for k in ("_run_geo", "_run_colour", "_run_transient")}
        t = time.perf_counter()
        for k, v in plain.items():
            if v is not None:
                field.__dict__[k] = torch.compile(v, dynamic=True)
        tr.train_step()
        tr.train_step()  # shapes change from step to step: the second compiles the dynamic graph
        compile_s = time.perf_counter() - t
        restore()
        sec = _time_steps(tr, args.wins_steps)
        res["fast"]["torch.compile MLPs"] = {"step_ms": sec * 1e3, "compile_seconds": compile_s}
        print(f"  fast / torch.compile MLPs: {sec * 1e3:.0f} ms per step (+ {compile_s:.0f} s compiling)", flush=True)
        field.__dict__.update(plain)
    except Exception as e:  # a missing compiler toolchain must not end the benchmark
        res["fast"]["torch.compile MLPs"] = {"error": f"{type(e).__name__}: {str(e).splitlines()[0][:200]}"}
        print(f"  fast / torch.compile failed: {e}", flush=True)

    # the MLP backend: threads and bf16 autocast
    mtr = make(mlp_config(None))
    for _ in range(3):
        mtr.train_step()
    res["mlp"] = {}
    for name, threads, ctx in (("1 thread, fp32", 1, contextlib.nullcontext),
                               ("2 threads, fp32", 2, contextlib.nullcontext),
                               ("1 thread, bf16 autocast", 1, lambda: torch.autocast("cpu", dtype=torch.bfloat16))):
        torch.set_num_threads(threads)
        with ctx():
            sec = _time_steps(mtr, max(3, args.wins_steps // 4))
        torch.set_num_threads(1)
        res["mlp"][name] = {"step_ms": sec * 1e3}
        print(f"  mlp / {name}: {sec * 1e3:.0f} ms per step", flush=True)
    return res


# -- the NeRF stage as `wscloc run` runs it -------------------------------------------------------------


def nerf_stage(args) -> dict:
    import torch

    from wscloc.stages.nerf import main as nerf_main

    torch.set_num_threads(args.threads)
    tmp = Path(args.workdir) / "stage_run"
    if tmp.exists():
        shutil.rmtree(tmp)
    shutil.copytree(args.run, tmp, ignore=shutil.ignore_patterns("nerf", "refined", "pose", "eval"))
    cfg = fast_config(None)
    t = time.perf_counter()
    metrics = nerf_main(cfg, tmp, progress=False, log=lambda s: print("  " + s, flush=True))
    sec = time.perf_counter() - t
    return {"stage_seconds": sec, "train_seconds": metrics["train_seconds"], "steps": metrics["steps"],
            "train_view_psnr": metrics["train_views"]["psnr_mean"],
            "test_view_psnr": (metrics.get("test_views") or {}).get("psnr_mean"),
            "peak_memory_mb": metrics["peak_memory_mb"]}


# -- driver ------------------------------------------------------------------------------------------


def _subprocess(args, mode: str, extra: list[str]) -> dict:
    out = Path(args.workdir) / f"result_{mode}.json"
    cmd = [sys.executable, str(HERE), "--run", str(args.run), "--workdir", str(args.workdir), "--threads",
           str(args.threads), "--eval-frames", str(args.eval_frames), "--worker", mode, "--result", str(out)] + extra
    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads))
    subprocess.run(cmd, check=True, env=env)
    return json.loads(out.read_text())


# -- inference: rendering a trained field ----------------------------------------------------------


def _matmul_gflops(threads: int, seconds: float = 3.0) -> float:
    """The reference workload: float32 1024 x 1024 matrix products for ``seconds``, GFLOP/s
    (the machine's practical peak for dense float32 work at this thread count)."""
    import torch

    torch.set_num_threads(threads)
    a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
    torch.mm(a, b)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        torch.mm(a, b)
        n += 1
    return n * 2 * 1024 ** 3 / (time.perf_counter() - t0) / 1e9


def _mlp_flops_per_sample(field) -> tuple[int, int]:
    """(FLOPs of a density-only query, FLOPs of a full colour query) of the grid field's
    MLPs, 2 per multiply-add (the per-ray part of the first colour layer left out)."""
    import torch

    def flops(layers, skip_first_inputs: int = 0):
        total = 0
        for i, m in enumerate(x for x in layers if isinstance(x, torch.nn.Linear)):
            inputs = skip_first_inputs if i == 0 and skip_first_inputs else m.in_features
            total += 2 * inputs * m.out_features
        return total

    geo = flops(field.geo)
    return geo, geo + flops(field.colour, field.cfg.geo_features)


def inference(args) -> dict:
    """Rays and field samples per second of rendering the run's trained field (``NerfRenderer.
    render``, what view synthesis, the report and render-and-match call) at the test views'
    aligned ground-truth poses, and the test-view PSNR (the nerf stage's measure), for two
    samplings in alternating rounds: ``as trained`` (the training renderer, proposals queried
    from the field) and ``inference`` (the grid's inference sampling: proposals from the baked
    lattice).  ``--occupancy`` options apply to both."""
    import torch

    import wscloc.nerf.occupancy as occupancy
    import wscloc.nerf.proposal as proposal
    from wscloc.nerf.api import NerfRenderer
    from wscloc.nerf.data import load_training_data
    from wscloc.nerf.evaluation import read_test_image, test_view_psnr, training_view_psnr
    from wscloc.run_dir import RunDir

    torch.set_num_threads(args.threads)
    run = RunDir(args.run)
    renderer = NerfRenderer.load(run, device="cpu")
    field = renderer.model.field
    occ = getattr(field, "occupancy", None)
    if occ is None:
        raise SystemExit("nerf_speed: --inference needs a field with an occupancy grid (the grid backend)")
    for item in args.occupancy:  # another sampling budget for these renders (KEY=VALUE)
        key, _, value = item.partition("=")
        if not hasattr(occ.cfg, key):
            raise SystemExit(f"nerf_speed: --occupancy {item}: the field has no occupancy option {key!r}")
        setattr(occ.cfg, key, type(getattr(occ.cfg, key))(value))
    resolution = occ.cfg.proposal_resolution
    data = load_training_data(run, log=lambda _: None)
    counts = {"rays": 0, "samples": 0, "proposals": 0, "lattice_reads": 0}
    originals = (occupancy.render_rays_occupancy, proposal.render_rays_baked)

    def counting(fn):
        def counted(*a, **kw):
            stats: dict = {}
            out = fn(*a, **kw, stats=stats)
            for k in counts:
                counts[k] += stats.get(k, 0)
            return out
        return counted

    occupancy.render_rays_occupancy, proposal.render_rays_baked = (counting(f) for f in originals)
    res: dict = {"threads": args.threads, "occupancy": list(args.occupancy),
                 "reference_gflops": _matmul_gflops(args.threads), "modes": {}}
    t0 = time.perf_counter()
    if resolution:
        proposal.baked_density(field, renderer.progress, resolution)
    res["bake_seconds"] = time.perf_counter() - t0
    modes = {"as trained": 0, "inference": resolution}
    dens, full = _mlp_flops_per_sample(field) if hasattr(field, "geo") else (0, 0)
    try:
        for rnd in range(args.inference_rounds):
            for mode, res_mode in (modes.items() if rnd % 2 == 0 else reversed(modes.items())):
                occ.cfg.proposal_resolution = res_mode
                for width in args.inference_widths:
                    counts.update(rays=0, samples=0, proposals=0, lattice_reads=0)
                    t0, c0 = time.perf_counter(), time.process_time()
                    tv = test_view_psnr(renderer, data, args.inference_views,
                                        read=lambda v: read_test_image(run, v), width=width)
                    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
                    # rays per CPU second: what a loaded machine cannot spoil as much as the wall clock
                    r = {"views": len(tv["views"]), "seconds": seconds, "cpu_seconds": cpu, **counts,
                         "rays_per_s": counts["rays"] / seconds, "rays_per_cpu_s": counts["rays"] / cpu,
                         "samples_per_s": counts["samples"] / seconds, "psnr_mean": tv["psnr_mean"],
                         "psnr": tv["psnr"]}
                    r["mlp_gflops"] = (counts["samples"] * full + counts["proposals"] * dens) / seconds / 1e9
                    r["share_of_reference"] = r["mlp_gflops"] / res["reference_gflops"]
                    if args.inference_training_views > 0 and rnd == 0:  # untimed: PSNR only
                        tr = training_view_psnr(renderer, data, args.inference_training_views, width=width)
                        r["training_psnr_mean"] = tr["psnr_mean"]
                    res["modes"].setdefault(mode, {}).setdefault(f"width_{width}", []).append(r)
    finally:
        occupancy.render_rays_occupancy, proposal.render_rays_baked = originals
        occ.cfg.proposal_resolution = resolution
    res["reference_gflops_after"] = _matmul_gflops(args.threads)
    res["load_average"] = os.getloadavg()
    return res


def inference_summary(res: dict) -> str:
    lines = [f"inference, {res['threads']} thread(s), occupancy {' '.join(res['occupancy']) or 'as configured'}; "
             f"reference matmul {res['reference_gflops']:.1f} / {res['reference_gflops_after']:.1f} GFLOP/s "
             f"(before / after); lattice bake {res['bake_seconds']:.2f} s"]
    for mode, widths in res["modes"].items():
        for key, rounds in widths.items():
            r = rounds[0]
            rays = max(r["rays"], 1)
            per_s = ", ".join("%.0f" % x["rays_per_s"] for x in rounds)
            per_cpu = ", ".join("%.0f" % x["rays_per_cpu_s"] for x in rounds)
            lines.append(f"  {mode:10s} {key[6:]:>4s} px, {r['views']} test views: rays/s "
                         f"{per_s} "
                         f"(per CPU second {per_cpu}); per ray "
                         f"{r['samples'] / rays:.1f} samples, {r['proposals'] / rays:.1f} proposal queries, "
                         f"{r['lattice_reads'] / rays:.1f} lattice reads; MLPs "
                         f"{100 * max(x['share_of_reference'] for x in rounds):.1f} % of the reference at best; "
                         f"PSNR {r['psnr_mean']:.3f} dB"
                         + (f", training views {r['training_psnr_mean']:.3f} dB" if "training_psnr_mean" in r else ""))
    return "\n".join(lines)


def machine() -> dict:
    import torch

    info = {"python": platform.python_version(), "torch": torch.__version__, "cpu_count": os.cpu_count(),
            "platform": platform.platform(), "cuda": torch.cuda.is_available()}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                info["cpu"] = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    info["load_average_start"] = os.getloadavg()
    return info


def time_to_target(fast: dict, mlp: dict) -> dict:
    """When the fast backend first reached the MLP's final PSNR and label accuracy."""
    tgt = mlp["final"]
    for ev in fast["curve"]:
        if ev["psnr"] >= tgt["psnr"] and ev["label_t"] <= tgt["label_t"] and ev["label_r"] <= tgt["label_r"]:
            return {"reached": True, "step": ev["step"], "train_seconds": ev["train_seconds"],
                    "fraction_of_mlp_time": ev["train_seconds"] / mlp["train_seconds"]}
    return {"reached": False}


def summary(res: dict) -> str:
    lines = []
    m, f = res.get("mlp"), res.get("fast")
    if m and f:
        lines.append(f"{'':28s} {'MLP (small)':>14s} {'grid (fast)':>14s}")
        for key, label, fmt in (("steps", "steps", "{:.0f}"), ("train_seconds", "train time (s)", "{:.0f}"),
                                ("step_ms_mean", "ms / step", "{:.0f}"), ("rays_per_s", "rays / s", "{:.0f}"),
                                ("samples_per_step_mean", "field samples / step", "{:.0f}"),
                                ("samples_per_s", "field samples / s", "{:.0f}"), ("peak_rss_mb", "peak RSS (MB)", "{:.0f}")):
            lines.append(f"{label:28s} {fmt.format(m[key]):>14s} {fmt.format(f[key]):>14s}")
        for key, label in (("psnr", "train-view PSNR (dB)"), ("label_t", "label median t"), ("label_r", "label median R (deg)")):
            lines.append(f"{label:28s} {m['final'][key]:>14.4f} {f['final'][key]:>14.4f}")
        lines.append(f"initial labels: {m['initial_label_t']:.4f} / {m['initial_label_r']:.3f} deg")
        tt = res["time_to_target"]
        lines.append("fast reaches the MLP's final PSNR and labels: " +
                     (f"step {tt['step']}, {tt['train_seconds']:.0f} s = {tt['fraction_of_mlp_time']:.3f} of the MLP's time"
                      if tt["reached"] else "not within its run"))
    if "stage" in res:
        s = res["stage"]
        lines.append(f"NeRF stage (fast preset, the nerf stage): {s['stage_seconds']:.0f} s total, {s['train_seconds']:.0f} s training")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workdir", default="/tmp/nerf_speed", help="where the scene, run and results go")
    ap.add_argument("--run", default=None, help="a prepared and labelled run (default: make one in --workdir)")
    ap.add_argument("--threads", type=int, default=1, help="intra-op threads of the training runs (default 1)")
    ap.add_argument("--mlp-steps", type=int, default=None, help="MLP training steps (default: its preset's)")
    ap.add_argument("--fast-steps", type=int, default=None, help="fast-backend training steps (default: its preset's)")
    ap.add_argument("--eval-every", type=int, default=100, help="fast backend: evaluate every N steps")
    ap.add_argument("--eval-frames", type=int, default=4, help="training frames in each PSNR evaluation")
    ap.add_argument("--wins-warm", type=int, default=300, help="cheap wins: fast-backend steps before timing")
    ap.add_argument("--wins-steps", type=int, default=20, help="cheap wins: timed steps per variant")
    ap.add_argument("--skip-e2e", action="store_true")
    ap.add_argument("--skip-wins", action="store_true")
    ap.add_argument("--skip-stage", action="store_true")
    ap.add_argument("--out", default=None, help="results JSON (default: WORKDIR/nerf_speed.json)")
    ap.add_argument("--update-docs", action="store_true", help="write the results into docs/BENCHMARKS.md (nerf_speed)")
    ap.add_argument("--inference", action="store_true",
                    help="only measure rendering of the trained field of --run (rays/s, samples/s, test-view PSNR)")
    ap.add_argument("--inference-views", type=int, default=8, help="inference: test views rendered per width")
    ap.add_argument("--inference-rounds", type=int, default=2,
                    help="inference: rounds of both samplings, in alternating order")
    ap.add_argument("--inference-training-views", type=int, default=0,
                    help="inference: also the PSNR of this many training views (rendered with the transient head, "
                         "as trained; untimed, first round only)")
    ap.add_argument("--inference-widths", type=int, nargs="+", default=[160, 80],
                    help="inference: render widths in pixels (default 160, the nerf stage's evaluation width, and "
                         "80, the pose stage's view-synthesis width)")
    ap.add_argument("--occupancy", nargs="*", default=[], metavar="KEY=VALUE",
                    help="inference: render with these occupancy-sampling options instead of the trained field's "
                         "(e.g. max_samples=16 fine_samples=16)")
    # internal: one worker run
    ap.add_argument("--worker", choices=("mlp", "fast", "wins", "stage"), help=argparse.SUPPRESS)
    ap.add_argument("--steps", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--result", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    args.workdir = str(Path(args.workdir).resolve())

    if args.worker:
        fn = {"mlp": worker, "fast": worker, "wins": wins, "stage": nerf_stage}[args.worker]
        if args.worker in ("mlp", "fast"):
            args.eval_every = args.eval_every if args.worker == "fast" else 0
        res = fn(args)
        Path(args.result).write_text(json.dumps(res, indent=1))
        return 0

    import torch

    if args.inference:
        if not args.run:
            raise SystemExit("nerf_speed: --inference needs --run RUN with a trained radiance field")
        res = {"machine": machine(), "command": " ".join([Path(sys.executable).name] + sys.argv),
               "inference": inference(args)}
        print(inference_summary(res["inference"]))
        if args.out:
            Path(args.out).write_text(json.dumps(res, indent=1))
        return 0
    torch.set_num_threads(args.threads)
    args.run = str(Path(args.run).resolve()) if args.run else str(ensure_run(Path(args.workdir), args.threads))
    res = {"machine": machine(), "command": " ".join([Path(sys.executable).name] + sys.argv), "run": args.run,
           "commit": _git_commit()}
    t0 = time.perf_counter()
    if not args.skip_e2e:
        print("nerf_speed: MLP backend (small preset)", flush=True)
        res["mlp"] = _subprocess(args, "mlp", [] if args.mlp_steps is None else ["--steps", str(args.mlp_steps)])
        print("nerf_speed: fast backend", flush=True)
        res["fast"] = _subprocess(args, "fast", ["--eval-every", str(args.eval_every)] +
                                  ([] if args.fast_steps is None else ["--steps", str(args.fast_steps)]))
        res["time_to_target"] = time_to_target(res["fast"], res["mlp"])
    if not args.skip_wins:
        print("nerf_speed: cheap wins", flush=True)
        res["wins"] = _subprocess(args, "wins", ["--wins-warm", str(args.wins_warm), "--wins-steps", str(args.wins_steps)])
    if not args.skip_stage:
        print("nerf_speed: NeRF stage with the fast preset", flush=True)
        res["stage"] = _subprocess(args, "stage", [])
    res["machine"]["load_average_end"] = os.getloadavg()
    res["wall_seconds"] = time.perf_counter() - t0
    out = Path(args.out) if args.out else Path(args.workdir) / "nerf_speed.json"
    out.write_text(json.dumps(res, indent=1))
    print(summary(res))
    print(f"nerf_speed: results in {out}")
    if args.update_docs:
        from _docs import update_section

        update_section("nerf_speed", docs_section(res))
    return 0


def _flat(v, digits=4) -> str:
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    if isinstance(v, dict):
        return ", ".join(f"{k} ({_flat(x, digits)})" if isinstance(x, dict) else f"{k} {_flat(x, digits)}"
                         for k, x in v.items() if not isinstance(x, list))
    return str(v)


def docs_section(res: dict) -> str:
    """The nerf_speed section of docs/BENCHMARKS.md: command, machine and the side-by-side
    summary (the cheap wins and the rest stay in the JSON; the prose below the section reads them)."""
    m = res["machine"]
    lines = ["## Stage 3 speed: fast grid backend vs the paper-faithful MLP (`benchmarks/nerf_speed.py`)", "",
             f"Command: `{res['command'].replace(res['run'], 'RUN')} --update-docs` (RUN: the built-in `room` scene, "
             "`prepare --every 10`, `label --init noisy --noise-t 0.1 --noise-r 5`), "
             f"{res['wall_seconds'] / 60:.0f} min in all; every measurement is in its JSON.", "",
             f"Machine: {_flat(m)}.", "", "```", summary(res), "```"]
    return "\n".join(lines) + "\n"


def _git_commit() -> str:
    try:
        return subprocess.run(["git", "-C", str(HERE.parent), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return ""


if __name__ == "__main__":
    sys.exit(main())
