"""Benchmark of stage 3 (WFT-NeRF pose refinement) on the built-in synthetic `room` scene.

Issue 4's target: at 10 % (every 10th training frame) with `--init noisy` (0.1 m, 5 deg),
the refined median label errors are at most one third of the initial ones in translation and
in rotation, and the training-view PSNR is at least 20 dB.  The run time and peak memory are
reported.  With ``--ablations`` each ablation switch of `wscloc nerf` runs once on a copy of
the same labelled run (our version of the paper's Table 3 right column / Table 5 left half).

Every stage runs through the `wscloc` command line; the exact commands, their run times and
the results are printed and saved to WORK/results.json (and a Markdown table to
WORK/results.md).  Outputs are reused when present (delete WORK/run* to recompute).

    python benchmarks/nerf.py [--work /tmp/wscloc-bench-nerf] [--preset fast] [--backend mlp]
                              [--steps N] [--width W] [--threads 2] [--ablations] [--update-docs]
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

from wscloc.metrics import read_error_summary

ABLATIONS = ["no-scale", "no-time", "no-c2f", "no-transient", "uniform-rays", "no-match", "no-epipolar"]


def sh(cmd: list[str], log: list) -> float:
    print("$ " + " ".join(shlex.quote(c) for c in cmd), flush=True)
    t = time.perf_counter()
    subprocess.run(cmd, check=True)
    dt = time.perf_counter() - t
    log.append({"command": " ".join(shlex.quote(c) for c in cmd), "seconds": round(dt, 1)})
    return dt


def wscloc(*args: str) -> list[str]:
    return [sys.executable, "-m", "wscloc.cli", *args]


def read_metrics(run: Path) -> dict:
    m = json.loads((run / "nerf" / "metrics.json").read_text())
    q = m.get("label_quality", {})
    ini, ref = read_error_summary(q.get("initial")) or {}, read_error_summary(q.get("refined")) or {}
    return {
        "initial_t": ini.get("trans_median"), "initial_r": ini.get("rot_median_deg"),
        "refined_t": ref.get("trans_median"), "refined_r": ref.get("rot_median_deg"),
        "train_psnr": m["train_views"]["psnr_mean"], "train_psnr_static": m["train_views"]["psnr_static_mean"],
        "test_psnr": (m.get("test_views") or {}).get("psnr_mean"), "seconds": m["train_seconds"],
        "peak_memory_mb": m["peak_memory_mb"], "steps": m["steps"], "device": m["device"],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", default="/tmp/wscloc-bench-nerf")
    ap.add_argument("--every", type=int, default=10)
    ap.add_argument("--preset", default="fast", help="trainer preset (default fast: the grid field, as `wscloc run`)")
    ap.add_argument("--backend", default=None)
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--width", type=int, default=None,
                    help="working width of prepare (default: prepare's own, 320 for the room scene, as `wscloc run`)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--max-test-views", type=int, default=10)
    ap.add_argument("--ablations", action="store_true", help="every ablation switch once")
    ap.add_argument("--variants", nargs="+", default=None, metavar="NAME", help=f"only these ablations (of {ABLATIONS})")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="passed to wscloc nerf")
    ap.add_argument("--update-docs", action="store_true", help="write the results into docs/BENCHMARKS.md (section nerf)")
    args = ap.parse_args(argv)

    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    log: list = []
    data = work / "room"
    if not (data / "synth.json").is_file():
        sh(wscloc("synth", str(data), "--preset", "room", "--quiet"), log)
    base = work / f"run{args.every}"
    if not (base / "labels" / "initial" / "images.txt").is_file():
        shutil.rmtree(base, ignore_errors=True)
        width = ["--width", str(args.width)] if args.width else []
        sh(wscloc("prepare", str(data), str(base), "--every", str(args.every), *width, "--quiet"), log)
        sh(wscloc("label", str(base), "--init", "noisy", "--noise-t", "0.1", "--noise-r", "5"), log)

    nerf_args = ["--preset", args.preset, "--threads", str(args.threads), "--quiet",
                 "--max-test-views", str(args.max_test_views)]
    if args.backend:
        nerf_args += ["--backend", args.backend]
    if args.steps:
        nerf_args += ["--steps", str(args.steps)]
    for s in args.set:
        nerf_args += ["--set", s]

    results = {}
    chosen = args.variants if args.variants else (ABLATIONS if args.ablations else [])
    unknown = sorted(set(chosen) - set(ABLATIONS))
    if unknown:
        raise SystemExit(f"nerf.py: unknown variants {unknown}; choose from {ABLATIONS}")
    variants = [("full", [])] + [(a, ["--" + a]) for a in chosen]
    planned = []  # the command of every variant in the table, run now or earlier
    for name, extra in variants:
        run = base if name == "full" else work / f"run{args.every}-{name}"
        if name != "full" and not (run / "labels" / "initial").is_dir():
            shutil.rmtree(run, ignore_errors=True)
            run.mkdir(parents=True)
            for part in ("run.json", "prepare", "labels/initial"):
                src, dst = base / part, run / part
                dst.parent.mkdir(parents=True, exist_ok=True)
                (shutil.copytree if src.is_dir() else shutil.copy2)(src, dst)
        planned.append(" ".join(["wscloc", "nerf", str(run), *nerf_args, *extra]))
        if not (run / "nerf" / "metrics.json").is_file():
            sh(wscloc("nerf", str(run), *nerf_args, *extra), log)
        results[name] = read_metrics(run)
        r = results[name]
        print(f"{name}: label error {r['initial_t']:.4f} m / {r['initial_r']:.3f} deg -> {r['refined_t']:.4f} m / "
              f"{r['refined_r']:.3f} deg; train PSNR {r['train_psnr']:.2f} dB; test PSNR {r['test_psnr']}; "
              f"{r['seconds']:.0f} s, peak {r['peak_memory_mb']:.0f} MB", flush=True)

    full = results["full"]
    goal = {"translation_third": full["refined_t"] <= full["initial_t"] / 3,
            "rotation_third": full["refined_r"] <= full["initial_r"] / 3, "psnr_20": full["train_psnr"] >= 20.0}
    out = {"settings": vars(args), "commands": log, "results": results, "goal": goal}
    (work / "results.json").write_text(json.dumps(out, indent=2) + "\n")
    lines = ["| variant | init t (m) | init r (deg) | refined t (m) | refined r (deg) | train PSNR | test PSNR | time (s) | peak MB |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        tp = "-" if r["test_psnr"] is None else f"{r['test_psnr']:.2f}"
        lines.append(f"| {name} | {r['initial_t']:.4f} | {r['initial_r']:.3f} | {r['refined_t']:.4f} | {r['refined_r']:.3f} | "
                     f"{r['train_psnr']:.2f} | {tp} | {r['seconds']:.0f} | {r['peak_memory_mb']:.0f} |")
    (work / "results.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print("goal:", goal)
    if args.update_docs:
        import platform

        from _docs import update_section

        prep = [c["command"] for c in log if " nerf " not in c["command"]]
        shown = "\n".join("    " + c.replace(sys.executable + " -m wscloc.cli", "wscloc").replace(str(work), "WORK")
                          for c in prep + planned)
        update_section("nerf", "\n".join([
            "## Stage 3: WFT-NeRF pose refinement (`benchmarks/nerf.py`)", "",
            f"Command: `python benchmarks/nerf.py --work WORK --preset {args.preset}"
            + (f" --backend {args.backend}" if args.backend else "") + (f" --steps {args.steps}" if args.steps else "")
            + (" --ablations" if args.ablations else "") + (" --variants " + " ".join(chosen) if args.variants else "") + " --update-docs`; the commands behind each row "
            "(outputs already in WORK are reused; `synth`, `prepare" + (f" --width {args.width}" if args.width else "")
            + "` and `label --init noisy --noise-t 0.1 --noise-r 5` made WORK/run10 first):", "", shown or "    (all reused)", "",
            f"Machine: {platform.machine()}, {os.cpu_count()} cores, device {full['device']}, Python "
            f"{platform.python_version()}. Built-in `room` scene, every {args.every}th training frame, initial labels "
            "= ground truth + noise (0.1 m, 5 deg; `wscloc label --init noisy`). Label errors: median over the kept "
            "frames after one Sim(3) to ground truth (metres / degrees); training-view PSNR on 4 full training images; "
            f"test PSNR on {args.max_test_views} test views at aligned ground-truth poses; time = training only.", "",
            *lines, "",
            f"Target (full model): refined errors at most 1/3 of the initial ones in translation "
            f"({'met' if goal['translation_third'] else 'NOT met'}) and rotation "
            f"({'met' if goal['rotation_third'] else 'NOT met'}), training-view PSNR at least 20 dB "
            f"({'met' if goal['psnr_20'] else 'NOT met'})."]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
