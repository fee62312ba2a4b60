"""Benchmark of stage 4 (WFT-Pose) on the built-in synthetic `room` scene (issue 5).

For each sparse setting (every 10th training frame = 10 %, every 5th = 20 %), PoseNet as the
paper's baseline (raw SfM labels, no view synthesis, no inter-frame loss) vs WSCLoc (refined
labels, TE-based view synthesis, inter-frame loss), median test-split errors after the one
Sim(3) from the label frame to ground truth fitted on the kept training frames.  Target:
WSCLoc at most 0.7 times the baseline's median translation and rotation errors at 10 %.

The runs are those of benchmarks/paper.py (one `wscloc run` per setting at the `standard`
preset), so with the same WORK both scripts share them:

    python benchmarks/pose.py [--work /tmp/wscloc-paper] [--every 10 5] [--preset standard]
                              [--update-docs]

Results: WORK/pose.json and, with --update-docs, the "pose" section of docs/BENCHMARKS.md.

The regressor sweep, on one run directory whose stages up to `nerf` are done (e.g. a `wscloc
run`): one factor at a time around the `standard` preset's regressor (input width 80 / 120 /
160; steps 500 / 2000 / 5000; backbone and its normalisation; rotation representation:
quaternion, 6D, DFNet's 3x3 + SVD; loss weighting: fixed beta or learned), each point trained as
RUN/pose/sweep-NAME, then one `wscloc eval` of them all:

    python benchmarks/pose.py --sweep RUN [--points NAME ...] [--mode plain|wscloc]
                              [--pose-args ARGS] [--update-docs]

`--mode plain` (default) trains the regressor alone on the refined labels (no view synthesis,
no inter-frame loss: minutes a point on a CPU); `--mode wscloc` with both.  Each point reports
the median test error, the share of test frames more than 45 deg off, and its training time.
Results: RUN/pose_sweep.json and, with --update-docs, the "pose_sweep" section of
docs/BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

import paper
from _docs import update_section


def _secs(model: dict) -> str:
    s = model.get("train_seconds")
    return "-" if not s else f"{s:.0f}"


# The sweep: point name -> `wscloc pose` switches on top of the preset (one factor at a time).
SWEEP_POINTS = {
    "standard": [],
    "width-120": ["--width", "120"],
    "width-160": ["--width", "160"],
    "steps-2000": ["--steps", "2000"],
    "steps-5000": ["--steps", "5000"],
    "scratch-group": ["--pretrained", "none", "--norm", "group"],
    "scratch-batch": ["--pretrained", "none", "--norm", "batch"],
    "imagenet-group": ["--pretrained", "imagenet", "--norm", "group"],
    "resnet34": ["--backbone", "resnet34"],
    "mobilenet-v3-small": ["--backbone", "mobilenet_v3_small"],
    "rotation-6d": ["--rotation", "6d"],
    "rotation-svd": ["--rotation", "svd"],
    "learned-weights": ["--loss-weighting", "learned"],
}
SWEEP_MODES = {"plain": ["--labels", "refined", "--no-rvs", "--no-if"], "wscloc": ["--labels", "refined"]}
GROSS_DEG = 45.0


def _sweep_point(model: dict) -> dict:
    rot = np.array([p["rotation_deg"] for p in model.get("per_frame", [])])
    e = model["errors"]
    return {"median_m": e["trans_median"], "median_deg": e["rot_median_deg"],
            "gross_share": float(np.mean(rot > GROSS_DEG)) if len(rot) else None,
            "train_seconds": model.get("train_seconds"), "weights": model.get("weights"),
            "backbone": model.get("backbone"), "input_size": model.get("input_size"), "steps": model.get("steps")}


def sweep(args) -> int:
    """Train every chosen point into RUN/pose/sweep-NAME (finished ones are reused), evaluate
    them together, report and optionally write docs/BENCHMARKS.md's pose_sweep section."""
    from paper import machine, wscloc

    run = Path(args.sweep).resolve()
    points = args.points or list(SWEEP_POINTS)
    unknown = [p for p in points if p not in SWEEP_POINTS]
    if unknown:
        raise SystemExit(f"pose.py: unknown sweep point(s) {', '.join(unknown)}; known: {', '.join(SWEEP_POINTS)}")
    commands = []
    for name in points:
        # the point's own switches come last: they win over --pose-args for the factor they vary
        cmd = wscloc("pose", str(run), "--preset", args.preset, "--name", f"sweep-{name}", *SWEEP_MODES[args.mode],
                     *shlex.split(args.pose_args), *SWEEP_POINTS[name], "--quiet")
        shown = shlex.join(["wscloc", *cmd[3:]]).replace(str(run), "RUN")
        print(f"$ {shown}", flush=True)
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True)
        commands.append({"point": name, "command": shown, "seconds": round(time.perf_counter() - t0, 1)})
    subprocess.run(wscloc("eval", str(run), "--partial", "--no-report"), check=True)
    models = json.loads((run / "eval" / "metrics.json").read_text())["models"]
    results = {name: _sweep_point(models[f"pose/sweep-{name}"]) for name in points}
    out = {"run": str(run), "mode": args.mode, "preset": args.preset, "machine": machine(), "commands": commands,
           "points": results}
    (run / "pose_sweep.json").write_text(json.dumps(out, indent=2) + "\n")
    rows = []
    for name, r in results.items():
        gross = "-" if r["gross_share"] is None else f"{100 * r['gross_share']:.0f} %"
        secs = "-" if not r["train_seconds"] else f"{r['train_seconds']:.0f}"
        rows.append(f"| {name} | {' '.join(SWEEP_POINTS[name]) or '(preset)'} | {r['weights']} | "
                    f"{r['median_m']:.3f} / {r['median_deg']:.1f} | {gross} | {secs} |")
        print(f"{name}: median {r['median_m']:.3f} m / {r['median_deg']:.1f} deg, > {GROSS_DEG:g} deg: {gross}, "
              f"{secs} s ({r['weights']})")
    if args.update_docs:
        update_section("pose_sweep", "\n".join([
            "## Stage 4: where the regressor's accuracy comes from (`benchmarks/pose.py --sweep`)", "",
            f"Command: `python benchmarks/pose.py --sweep RUN --mode {args.mode} --preset {args.preset} --points "
            f"{' '.join(points)}"
            + (f" --pose-args {shlex.quote(args.pose_args)}" if args.pose_args else "")
            + f" --update-docs` (RUN: {args.sweep_note or 'a finished `wscloc run`'}), which runs per point:", "",
            *[f"    {c['command']}" for c in commands], "",
            f"Machine: {machine()}. Mode {args.mode}: {' '.join(SWEEP_MODES[args.mode])}. Errors: medians over "
            "the full test split after eval's Sim(3) from the label frame to ground truth; gross: share of test "
            f"frames more than {GROSS_DEG:g} deg off; time: training only.", "",
            "| point | switches | initial weights | median m / deg | gross (> 45 deg) | training s |",
            "| --- | --- | --- | --- | --- | --- |", *rows]))
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data", nargs="?", default=None, help="dataset (default: the built-in synthetic room scene)")
    ap.add_argument("--work", default="/tmp/wscloc-paper")
    ap.add_argument("--every", type=int, nargs="+", default=[10, 5])
    ap.add_argument("--preset", default="standard")
    ap.add_argument("--update-docs", action="store_true")
    ap.add_argument("--sweep", metavar="RUN", help="run the regressor sweep on this run directory instead")
    ap.add_argument("--points", nargs="+", metavar="NAME", help=f"sweep points (default all: {', '.join(SWEEP_POINTS)})")
    ap.add_argument("--mode", choices=sorted(SWEEP_MODES), default="plain", help="sweep: regressor alone or WSCLoc")
    ap.add_argument("--sweep-note", default="", metavar="TEXT", help="sweep: what RUN is, for the docs")
    ap.add_argument("--pose-args", default="", metavar="ARGS",
                    help="sweep: more `wscloc pose` switches for every point, e.g. '--steps 200 --threads 1' for a "
                         "scaled-down sweep (a point's own switches win)")
    args = ap.parse_args(argv)
    if args.sweep:
        return sweep(args)

    work = Path(args.work).resolve()
    paper.main(([args.data] if args.data else []) + [
        "--work", str(work), "--every", *map(str, args.every), "--models", "posenet", "--preset", args.preset,
        "--no-ablations", "--docs", ""])
    commands = {c["what"]: c for c in json.loads((work / "paper.json").read_text())["commands"]}
    rows, results = [], {}
    for every in sorted(args.every, reverse=True):
        m = json.loads((work / f"run{every}" / "eval" / "metrics.json").read_text())
        b, w = m["models"]["pose/baseline"], m["models"]["pose/wscloc"]
        eb, ew = b["errors"], w["errors"]
        rt, rr = ew["trans_median"] / eb["trans_median"], ew["rot_median_deg"] / eb["rot_median_deg"]
        results[f"every_{every}"] = {"baseline": eb, "wscloc": ew, "ratio_translation": rt, "ratio_rotation": rr,
                                     "goal_0.7": rt <= 0.7 and rr <= 0.7}
        cov = m.get("test_coverage") or {}
        results[f"every_{every}"]["test_coverage"] = cov
        reach = (f"{cov['nearest_m']:.2f} / {cov['nearest_deg']:.1f} | {cov['retrieval_m']:.2f} / {cov['retrieval_deg']:.1f}"
                 if cov else "- | -")
        rows.append(f"| {paper.percent(every)} | {len(b.get('per_frame', []))} | {reach} | {eb['trans_median']:.3f} / "
                    f"{eb['rot_median_deg']:.2f} | {ew['trans_median']:.3f} / {ew['rot_median_deg']:.2f} | "
                    f"{rt:.2f} / {rr:.2f} | {_secs(b)} / {_secs(w)} |")
        print(f"{paper.percent(every)}: baseline {eb['trans_median']:.3f} m / {eb['rot_median_deg']:.2f} deg, WSCLoc "
              f"{ew['trans_median']:.3f} m / {ew['rot_median_deg']:.2f} deg (ratios {rt:.2f} / {rr:.2f})")
    (work / "pose.json").write_text(json.dumps(results, indent=2) + "\n")
    if args.update_docs:
        cmds = "\n".join(f"    {commands[k]['command'].replace(str(work), 'WORK')}" for k in commands
                         if k in {f"run {paper.percent(e)} posenet" for e in args.every})
        update_section("pose", "\n".join([
            "## Stage 4: PoseNet baseline vs WSCLoc (`benchmarks/pose.py`)", "",
            f"Command: `python benchmarks/pose.py --work WORK --every {' '.join(map(str, args.every))} --preset "
            f"{args.preset} --update-docs`, which runs (stages already in WORK are reused):", "", cmds, "",
            f"Machine: {paper.machine()}. Built-in `room` scene; errors are medians over the full test split "
            "(metres / degrees) after the one Sim(3) from the label frame to ground truth fitted on the kept "
            "training frames. Ratio = WSCLoc / baseline (target at 10 %: at most 0.7 in both). Reach: how far "
            "the test views are from the kept frames (ground truth, eval's `test_coverage`): median distance / "
            "angle to the nearest kept frame, and the error of the best kept pose given as the answer.", "",
            "| kept | test frames | reach: nearest kept | reach: best kept pose | PoseNet, raw SfM labels | "
            "WSCLoc (PoseNet) | ratio t / r | training s (baseline / WSCLoc; - = resumed) |",
            "| --- | --- | --- | --- | --- | --- | --- | --- |", *rows]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
