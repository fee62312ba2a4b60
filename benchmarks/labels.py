"""Benchmark of stage 2's SfM labels (our version of the paper's Table 3, left column).

For each dataset and keep rate (--every 1 / 5 / 10 = 100 / 20 / 10 %) it prepares a run and
reconstructs the kept training frames with COLMAP (pycolmap) several ways, on the same
frames: COLMAP's defaults, then our steps switched on one after the other (the ladder), then
the whole `wscloc label --init sfm` stage (which also interpolates frames SfM left out).  For
each: frames registered, label error after one Sim(3) alignment to ground truth (registered
frames; for the stage: all labelled frames), run time.

Datasets: the built-in ``room`` scene with capture degradations (``room``) and without
(``room-clean``), rendered with ``wscloc synth``; ``dino``: the Middlebury dino ring in
../shared/data/middlebury_dino_ring (48 views, gantry calibration as ground truth), converted
here to a COLMAP model with ground-truth poses (no reader in wscloc.formats reads its
dino_par.txt).

Usage (results go to WORK/results.json and, with --update-docs, to docs/BENCHMARKS.md):

    python benchmarks/labels.py --work /tmp/wscloc-bench-labels --update-docs

Rendered scenes and prepared runs are cached in WORK; delete it to start over.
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

import numpy as np
from _docs import update_section

REPO = Path(__file__).resolve().parents[1]
DINO = REPO.parent / "shared" / "data" / "middlebury_dino_ring"

# The ladder: each entry adds one step to the previous one (SfmOptions overrides on top of
# the colmap-defaults preset).  The last rung equals the `sparse` preset.
LADDER = [
    ("COLMAP defaults", {}),
    ("+ intrinsics fixed", {"refine_intrinsics": False}),
    ("+ capture-order pairs, loop filter", {"sequence_pairs": True, "exhaustive_max_images": 80, "loop_filter": True}),
    ("+ relaxed thresholds", {"relaxed": True}),
    ("+ register leftovers", {"register_leftovers": True}),
    ("+ merge models", {"merge_models": True}),
    ("+ pose check", {"check_poses": True}),
    ("+ relative poses (= ours)", {"link_leftovers": True}),
]
# What runs by default: dataset -> keep rates (every K).  The clean room at 100 % is left out
# to keep the whole benchmark within about a quarter of an hour on 2 cores.
PLAN = {"room": [10, 5, 1], "room-clean": [10, 5], "dino": [10, 5, 1]}


def wscloc(*args: str) -> None:
    cmd = [sys.executable, "-m", "wscloc.cli", *args]
    print("$ wscloc " + " ".join(args), flush=True)
    subprocess.run(cmd, check=True, cwd=REPO)


def make_dino(out: Path) -> None:
    """The dino ring as a COLMAP project (images/ + sparse/0 with ground-truth poses)."""
    from wscloc.formats.colmap import write_colmap_text
    from wscloc.geometry import pose_from_rt, pose_inverse
    from wscloc.geometry.camera import Intrinsics

    entries = []
    for line in (DINO / "dino_par.txt").read_text().splitlines()[1:]:
        tok = line.split()
        if len(tok) != 22 or not (DINO / "images" / tok[0]).is_file():
            continue
        v = np.array(tok[1:], dtype=np.float64)
        K, R, t = v[:9].reshape(3, 3), v[9:18].reshape(3, 3), v[18:21]
        c2w = pose_inverse(pose_from_rt(R, t))  # the file gives world-to-camera K [R | t]
        # Pixel convention of the calibration: taken as OpenCV's (centre of the top-left
        # pixel at 0); at fx = 3310 a half-pixel shift is 0.01 degrees.
        entries.append((tok[0], Intrinsics(640, 480, K[0, 0], K[1, 1], K[0, 2], K[1, 2]), c2w))
    tmp = out.with_name(out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "images").mkdir(parents=True)
    for name, _, _ in entries:
        shutil.copy2(DINO / "images" / name, tmp / "images" / name)
    write_colmap_text(tmp / "sparse" / "0", entries, sidecar={"poses": "gt"})
    os.replace(tmp, out)


def dataset(work: Path, name: str) -> Path:
    out = work / "data" / name
    if out.exists():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    if name == "room":
        wscloc("synth", str(out), "--preset", "room")
    elif name == "room-clean":
        wscloc("synth", str(out), "--preset", "room", "--no-degrade")
    elif name == "dino":
        make_dino(out)
    else:
        raise SystemExit(f"unknown dataset {name}")
    return out


def prepared(work: Path, name: str, every: int) -> Path:
    run = work / "runs" / f"{name}-every{every}"
    if not (run / "prepare" / "frames.json").is_file():
        shutil.rmtree(run, ignore_errors=True)
        wscloc("prepare", str(dataset(work, name)), str(run), "--every", str(every))
    return run


def kept_frames(run: Path) -> list:
    from wscloc.run_dir import RunDir

    return RunDir(run).frames("train")


def sfm_variant(run: Path, options, work: Path) -> dict:
    """Run SfM with ``options`` on the run's kept frames; registered count, errors, time."""
    from wscloc.metrics import label_quality
    from wscloc.run_dir import RunDir
    from wscloc.sfm import run_sfm
    from wscloc.stages.label import sfm_inputs

    rd = RunDir(run)
    frames = rd.frames("train")
    images, features, matches = sfm_inputs(rd, frames, options.features)
    scratch = work / "scratch"
    shutil.rmtree(scratch, ignore_errors=True)
    t0 = time.perf_counter()
    try:
        res = run_sfm(images, rd.images_dir, scratch, options, features=features, matches=matches)
    except Exception as e:  # a variant that builds no model is a result, not a crash
        return {"registered": 0, "frames": len(frames), "error": str(e)[:200], "seconds": time.perf_counter() - t0}
    seconds = time.perf_counter() - t0
    out = {"registered": len(res.poses), "frames": len(frames), "seconds": seconds, "models": res.model_sizes}
    gt = {f.name: f.gt_c2w for f in frames}
    if len(res.poses) >= 3:
        q = label_quality(res.poses, gt, {n: "registered" for n in res.poses}, total=len(frames))
        out.update(t_med=q["errors"]["trans_median"], r_med=q["errors"]["rot_median_deg"],
                   t_mean=q["errors"]["trans_mean"], r_mean=q["errors"]["rot_mean_deg"],
                   scale=q["alignment"]["scale"])
    return out


def label_stage(run: Path) -> dict:
    """The whole stage, `wscloc label RUN --init sfm`, timed; its quality.json."""
    t0 = time.perf_counter()
    try:
        wscloc("label", str(run), "--init", "sfm", "--min-registered", "0")
    except subprocess.CalledProcessError:  # e.g. COLMAP built no model: a result, reported as such
        n = len(kept_frames(run))
        return {"registered": 0, "interpolated": 0, "labelled": 0, "frames": n, "seconds": time.perf_counter() - t0,
                "error": "no model"}
    seconds = time.perf_counter() - t0
    q = json.loads((run / "labels" / "initial" / "quality.json").read_text())
    out = {"registered": q["registered"], "interpolated": q["interpolated"], "labelled": q["labelled"],
           "frames": q["frames"], "seconds": seconds}
    if "errors" in q:
        out.update(t_med=q["errors"]["trans_median"], r_med=q["errors"]["rot_median_deg"],
                   t_mean=q["errors"]["trans_mean"], r_mean=q["errors"]["rot_mean_deg"],
                   scale=q["alignment"]["scale"])
    return out


def machine() -> str:
    try:
        import pycolmap

        colmap = f"pycolmap {pycolmap.__version__}"
    except ImportError:  # pragma: no cover
        colmap = "no pycolmap"
    return f"{platform.machine()}, {os.cpu_count()} cores, no GPU used, Python {platform.python_version()}, {colmap}"


def fmt(r: dict) -> tuple[str, str, str]:
    reg = f"{r['registered']}/{r['frames']} ({100 * r['registered'] / max(r['frames'], 1):.0f} %)"
    if "interpolated" in r:
        reg += f" + {r['interpolated']} interp."
    err = (f"{r['t_med']:.3f} / {r['r_med']:.2f}" + f" ({r['t_mean']:.3f} / {r['r_mean']:.2f})") if "t_med" in r else "-"
    return reg, err, f"{r['seconds']:.0f}"


def table(results: list[dict]) -> str:
    lines = ["| dataset | kept | method | registered | median t (GT units) / R (deg) (mean) | time (s) |",
             "| --- | --- | --- | --- | --- | --- |"]
    for r in results:
        reg, err, sec = fmt(r["result"])
        lines.append(f"| {r['dataset']} | {r['kept']} | {r['method']} | {reg} | {err} | {sec} |")
    return "\n".join(lines)


def update_docs(section: str) -> None:
    update_section("labels", section)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/wscloc-bench-labels"), help="cache and scratch folder")
    ap.add_argument("--datasets", nargs="+", default=list(PLAN), choices=list(PLAN))
    ap.add_argument("--every", nargs="+", type=int, default=None,
                    help="keep rates for every dataset (default: " + "; ".join(f"{k}: {v}" for k, v in PLAN.items()) + ")")
    ap.add_argument("--ladder", nargs="+", default=["room:10", "room:5", "dino:5"], metavar="DATASET:EVERY",
                    help="runs that get the full ladder (the others: COLMAP defaults and ours only)")
    ap.add_argument("--update-docs", action="store_true", help="write the results into docs/BENCHMARKS.md")
    ap.add_argument("--append", action="store_true", help="add to WORK/results.json instead of replacing it")
    ap.add_argument("--from-results", action="store_true",
                    help="do not run anything: format WORK/results.json (with --update-docs: into the docs)")
    args = ap.parse_args(argv)
    if args.from_results:
        saved = json.loads((args.work / "results.json").read_text())
        if isinstance(saved, list):  # written by an earlier version: results only
            saved = {"results": saved, "command": command(["--work", str(args.work)]),
                     "seconds": sum(r["result"]["seconds"] for r in saved)}
        md = table(saved["results"])
        print(md)
        if args.update_docs:
            update_docs(section_text(md, saved["command"], saved["seconds"]))
        return 0

    os.environ.setdefault("OMP_NUM_THREADS", "2")
    from wscloc.sfm import SfmOptions

    work = args.work
    work.mkdir(parents=True, exist_ok=True)
    results: list[dict] = []
    t_all = time.perf_counter()
    previous = None
    if args.append and (work / "results.json").is_file():
        previous = json.loads((work / "results.json").read_text())
        if isinstance(previous, list):
            previous = {"results": previous, "command": command(["--work", str(work)]),
                        "seconds": sum(r["result"]["seconds"] for r in previous)}
        results = list(previous["results"])
    for name in args.datasets:
        if name == "dino" and not DINO.is_dir():
            print(f"skipping dino: {DINO} not found")
            continue
        for every in args.every or PLAN[name]:
            run = prepared(work, name, every)
            kept = f"{100 // every} % (every {every})"
            if f"{name}:{every}" in args.ladder:
                rungs, overrides = [], {}
                for label, step in LADDER:
                    overrides = {**overrides, **step}
                    rungs.append((label, overrides))
                rungs.append(("ours, prepare's SIFT + matches", {**overrides, "features": "prepare"}))
            elif len(kept_frames(run)) > 80:
                # Hundreds of frames: exhaustive matching would take hours on 2 cores, so the
                # baseline gets our pairs (capture order + keyframes), everything else default.
                rungs = [("COLMAP defaults (capture-order + keyframe pairs)",
                          {"exhaustive_max_images": 80, "sequence_pairs": True}),
                         ("ours", None)]
            else:
                rungs = [("COLMAP defaults", {}), ("ours", None)]
            for label, ov in rungs:
                opts = SfmOptions.from_preset("sparse") if ov is None else SfmOptions.from_preset("colmap-defaults", **ov)
                print(f"[{name} {kept}] {label} ...", flush=True)
                r = sfm_variant(run, opts, work)
                print(f"    {fmt(r)}", flush=True)
                results.append({"dataset": name, "kept": kept, "method": label, "result": r})
            r = label_stage(run)
            print(f"    {fmt(r)}", flush=True)
            results.append({"dataset": name, "kept": kept, "method": "`wscloc label --init sfm` (ours + interpolation)",
                            "result": r})
            save(work, results, argv, time.perf_counter() - t_all, previous)
    total = time.perf_counter() - t_all
    save(work, results, argv, total, previous)
    if previous:
        total += previous["seconds"]
    md = table(results)
    print(md)
    print(f"total {total:.0f} s on {machine()}")
    if args.update_docs:
        update_docs(section_text(md, json.loads((work / "results.json").read_text())["command"], total))
    return 0


def command(argv: list[str] | None) -> str:
    return "python benchmarks/labels.py " + " ".join(argv if argv is not None else sys.argv[1:])


def save(work: Path, results: list[dict], argv, seconds: float, previous: dict | None = None) -> None:
    cmd = command(argv)
    if previous:  # several invocations: list every command, add up the time
        cmd, seconds = f"{previous['command']}` and `{cmd}", previous["seconds"] + seconds
    data = {"command": cmd, "machine": machine(), "seconds": seconds, "results": results}
    (work / "results.json").write_text(json.dumps(data, indent=2))


def section_text(md: str, cmd: str, total: float) -> str:
    """The generated part of the labels section of docs/BENCHMARKS.md (notes on reading the
    numbers are kept by hand below its end marker)."""
    return f"""## Stage 2: SfM label quality (`benchmarks/labels.py`)

Our version of the paper's Table 3, left column. Command: `{cmd}` ({total / 60:.0f} min, on
{machine()}).

Datasets: `room` = `wscloc synth --preset room` (4 training sequences x 80 frames, 320 x 240, motion
blur, exposure changes, noise, rolling shutter), `room-clean` = the same with `--no-degrade`,
`dino` = ../shared/data/middlebury_dino_ring (48 views on a ring, gantry calibration as ground
truth, converted by the benchmark to a COLMAP model). Each row reconstructs the same kept training
frames of one prepared run. "registered": frames with an SfM pose; errors: median (mean) over those
frames after one Sim(3) alignment (Umeyama on camera centres) to ground truth, translation in
ground-truth units (metres), rotation in degrees. The ladder adds one step at a time to COLMAP's
defaults; the last row of each block is the whole stage, `wscloc label --init sfm`, whose labels also
include the frames interpolated in time (their errors count in that row).

{md}
"""


if __name__ == "__main__":
    sys.exit(main())
