"""The scene suite: weak labels and WFT-NeRF's refinement of them on every scene, not one.

For each dataset and keep rate it prepares one run, then makes the initial labels three or
more ways and trains WFT-NeRF from each, on the same kept frames:

* ``sfm``: `wscloc label --init sfm` (COLMAP through pycolmap; frames it leaves out are
  interpolated in time, and the NeRF stage completes them by render-and-match or drops them);
* ``noisy-S``: ground truth with controlled noise of level S (``--init noisy``): every camera
  centre moved by t and every rotation turned by r.  Levels ``low`` = 0.1 m / 5 deg and
  ``high`` = 0.3 m / 15 deg on metric scenes; on a ring of views (dino, phone) t is 5 % / 15 %
  of the ring's radius instead, since its units are not metres.

Each row reports the initial and refined label errors after one Sim(3) alignment to ground
truth (median and 90th percentile, translation in ground-truth units, rotation in degrees),
the frames registered / interpolated / completed / dropped, and the time of each stage.

Datasets: the built-in synthetic scenes (``room``, ``street``, ``object``: `wscloc synth
--preset NAME`), ``dino`` (the Middlebury dino ring, gantry calibration as ground truth) and
``phone`` (a real phone orbit; its reference is COLMAP on all 71 frames, so its "ground
truth" is a dense-SfM reference), both read from the workplace's shared data folder when it
is there.

    python benchmarks/suite.py --work /tmp/wscloc-suite --update-docs
    python benchmarks/suite.py --datasets room street --every 10 --labels sfm noisy-low

Runs are cached in WORK (a finished row is not rerun; delete its run folder to redo it).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from _docs import update_section
from labels import DINO, machine, make_dino, wscloc

PHONE = DINO.parent / "phone_video_beer"
SYNTH = ("room", "street", "object")
RINGS = ("dino", "phone")  # noise scaled to the ring's radius
LEVELS = {"low": (0.1, 5.0), "high": (0.3, 15.0)}
LABELS = ("sfm", "noisy-low", "noisy-high")
DEFAULT_DATASETS = ("room", "street", "object", "dino", "phone")
# what `wscloc run` sets for a built-in scene (wscloc.stages.run): the open street's rays that
# leave the volume see the sky
NERF_ARGS = {"street": ["--background", "sky"]}


def make_phone(out: Path) -> None:
    """The phone orbit as a COLMAP project whose model (COLMAP on all frames) is the reference."""
    from wscloc.formats.colmap import read_colmap_poses, write_colmap_text

    poses = read_colmap_poses(PHONE / "sparse" / "0")
    tmp = out.with_name(out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "images").mkdir(parents=True)
    for name in poses:
        shutil.copy2(PHONE / "images" / name, tmp / "images" / name)
    entries = [(n, poses[n][0], poses[n][1]) for n in sorted(poses)]
    write_colmap_text(tmp / "sparse" / "0", entries, sidecar={"poses": "gt"})
    os.replace(tmp, out)


def dataset(work: Path, name: str) -> Path | None:
    out = work / "data" / name
    if out.exists():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    if name in SYNTH:
        wscloc("synth", str(out), "--preset", name)
    elif name == "dino":
        if not DINO.is_dir():
            return None
        make_dino(out)
    elif name == "phone":
        if not PHONE.is_dir():
            return None
        make_phone(out)
    else:
        raise SystemExit(f"unknown dataset {name!r} (known: {', '.join(DEFAULT_DATASETS)})")
    return out


def noise_levels(name: str, run: Path) -> dict[str, tuple[float, float]]:
    """Noise (t, r deg) per level: metres on metric scenes, a share of the ring radius on rings."""
    if name not in RINGS:
        return LEVELS
    from wscloc.run_dir import RunDir

    c = np.stack([f.gt_c2w[:3, 3] for f in RunDir(run).frames("train")])
    radius = float(np.median(np.linalg.norm(c - c.mean(0), axis=1)))
    return {"low": (0.05 * radius, 5.0), "high": (0.15 * radius, 15.0)}


def _errors(per_frame: list[dict] | None, names=None) -> dict:
    """Median and 90th percentile of a quality.json's per-frame errors (of ``names`` only)."""
    rows = [e for e in per_frame or [] if names is None or e["name"] in names]
    if not rows:
        return {}
    t = np.array([e["translation"] for e in rows])
    r = np.array([e["rotation_deg"] for e in rows])
    return {"t_med": float(np.median(t)), "t_p90": float(np.percentile(t, 90)),
            "r_med": float(np.median(r)), "r_p90": float(np.percentile(r, 90)), "count": int(len(t))}


def _read(path: Path):
    return json.loads(path.read_text()) if path.is_file() else None


def _robust(q: dict | None) -> dict:
    """The robust-fit summary of a quality.json: how many frames fit one Sim(3), and the errors
    of all frames after that fit."""
    rob = (q or {}).get("robust") or {}
    e = rob.get("errors")
    if not e:
        return {}
    return {"consistent": rob["fit_frames"], "of": q["alignment"]["fit_frames"],
            "t_med": e["trans_median"], "r_med": e["rot_median_deg"]}


def one_row(work: Path, name: str, every: int, labels: str, nerf_args: list[str] | None) -> dict:
    """One suite row; ``nerf_args`` None measures the initial labels alone."""
    base = work / "runs" / f"{name}-every{every}"
    if not (base / "prepare" / "frames.json").is_file():
        shutil.rmtree(base, ignore_errors=True)
        wscloc("prepare", str(dataset(work, name)), str(base), "--every", str(every), "--quiet")
    run = work / "runs" / (f"{name}-every{every}-{labels}" + ("-labels-only" if nerf_args is None else ""))
    done = run / "suite.json"
    if done.is_file():
        return json.loads(done.read_text())
    shutil.rmtree(run, ignore_errors=True)
    run.mkdir(parents=True)
    for part in ("prepare", "run.json"):
        src = base / part
        (shutil.copytree if src.is_dir() else shutil.copy2)(src, run / part)
    row = {"dataset": name, "every": every, "labels": labels}
    t0 = time.perf_counter()
    if labels == "sfm":
        args = ["--init", "sfm"]
    else:
        t, r = noise_levels(name, base)[labels.split("-", 1)[1]]
        args = ["--init", "noisy", "--noise-t", f"{t:.6g}", "--noise-r", f"{r:g}"]
        row["noise"] = [t, r]
    try:
        wscloc("label", str(run), *args, "--quiet")
    except subprocess.CalledProcessError as e:
        row.update(error=f"label failed ({e.returncode})", label_seconds=time.perf_counter() - t0)
        return row
    row["label_seconds"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    if nerf_args is not None:
        try:
            wscloc("nerf", str(run), "--quiet", *nerf_args)
        except subprocess.CalledProcessError as e:
            row.update(error=f"nerf failed ({e.returncode})", nerf_seconds=time.perf_counter() - t0)
            return row
        row["nerf_seconds"] = time.perf_counter() - t0
    q0 = _read(run / "labels" / "initial" / "quality.json")
    q1 = _read(run / "labels" / "refined" / "quality.json")
    p0, p1 = (q0 or {}).get("per_frame"), (q1 or {}).get("per_frame")
    row["initial"], row["refined"] = _errors(p0), _errors(p1)
    row["initial_robust"], row["refined_robust"] = _robust(q0), _robust(q1)
    if q0:
        row["frames"] = q0.get("frames")
        row["registered"] = q0.get("registered", 0)
        row["interpolated"] = q0.get("interpolated", 0) + q0.get("oriented", 0)  # oriented: interpolated centre
        row["oriented"] = q0.get("oriented", 0)
    refined = _read(run / "labels" / "refined" / "labels.json") or {}
    row["completed"] = sum(1 for f in refined.get("frames", []) if f.get("status") == "completed")
    row["dropped"] = len(refined.get("dropped", []))
    if labels == "sfm" and p0:
        # SfM's registered frames alone, before and after: refinement must not make them worse;
        # the frames SfM left out, after completion, against the registered ones' median
        reg = {e["name"] for e in p0 if e["status"] == "registered"}
        row["initial_registered"], row["refined_registered"] = _errors(p0, reg), _errors(p1, reg)
        row["refined_left_out"] = _errors(p1, {e["name"] for e in p0} - reg)
    done.write_text(json.dumps(row, indent=2))
    return row


def _e(e: dict) -> str:
    if not e:
        return "-"
    return f"{e['t_med']:.3f} / {e['r_med']:.2f} ({e['t_p90']:.3f} / {e['r_p90']:.1f})"


def _r(e: dict) -> str:
    if not e:
        return "-"
    return f"{e['consistent']}/{e['of']}: {e['t_med']:.3f} / {e['r_med']:.2f}"


def table(rows: list[dict]) -> str:
    lines = ["| dataset | kept | labels | frames: reg. / interp. -> completed / dropped | initial median t / R (p90) "
             "| refined median t / R (p90) | SfM-registered only: initial -> refined | SfM left out, refined "
             "| robust fit, initial -> refined | label + nerf (s) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        kept = f"{100 // r['every']} %"
        if "error" in r:
            lines.append(f"| {r['dataset']} | {kept} | {r['labels']} | {r['error']} | | | | | | |")
            continue
        counts = (f"{r.get('registered', 0)} / {r.get('interpolated', 0)} -> {r.get('completed', 0)} / "
                  f"{r.get('dropped', 0)}" + (f" ({r['oriented']} oriented)" if r.get("oriented") else "")
                  if r["labels"] == "sfm" else f"{r.get('frames', '-')} given")
        reg = (f"{_e(r.get('initial_registered', {}))} -> {_e(r.get('refined_registered', {}))}"
               if r["labels"] == "sfm" else "")
        left = _e(r.get("refined_left_out", {})) if r["labels"] == "sfm" else ""
        secs = f"{r.get('label_seconds', 0):.0f} + {r.get('nerf_seconds', 0):.0f}"
        rob = f"{_r(r.get('initial_robust', {}))} -> {_r(r.get('refined_robust', {}))}"
        lines.append(f"| {r['dataset']} | {kept} | {r['labels']} | {counts} | {_e(r.get('initial', {}))} | "
                     f"{_e(r.get('refined', {}))} | {reg} | {left} | {rob} | {secs} |")
    return "\n".join(lines)


def section_text(md: str, cmd: str) -> str:
    return f"""## The scene suite (`benchmarks/suite.py`)

Command: `{cmd}`, on {machine()}. Errors after one Sim(3) alignment of each label set to ground truth
(fitted on the SfM-registered or given frames only): median (90th percentile), translation in
ground-truth units (metres on the synthetic scenes), rotation in degrees. "frames" counts the kept
frames SfM registered and interpolated, and what the NeRF stage did with the interpolated ones
(placed by render-and-match, or dropped from the refined labels). Noise levels: low = 0.1 m / 5 deg,
high = 0.3 m / 15 deg (rings: 5 % / 15 % of the ring radius). "robust fit": how many of the fit
frames one Sim(3) maps onto ground truth within a quarter of the scene radius and 30 deg (RANSAC,
`wscloc.geometry.align.consistent_frames`), and the median errors of all frames after that fit; it
differs from the plain fit only where a block of frames (of the labels, or of a reference) is placed
grossly wrong.

{md}
"""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/wscloc-suite"), help="cache and scratch folder")
    ap.add_argument("--datasets", nargs="+", default=list(DEFAULT_DATASETS))
    ap.add_argument("--every", nargs="+", type=int, default=[10, 5], help="keep rates (every K-th frame)")
    ap.add_argument("--labels", nargs="+", default=list(LABELS), choices=LABELS)
    ap.add_argument("--nerf-preset", default="standard", help="the NeRF the rows train (a run or NeRF preset)")
    ap.add_argument("--labels-only", action="store_true", help="measure the initial labels, train no NeRF")
    ap.add_argument("--threads", type=int, default=0, help="torch threads of each NeRF (default: torch's own)")
    ap.add_argument("--update-docs", action="store_true", help="write the table into docs/BENCHMARKS.md")
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "2")
    args.work.mkdir(parents=True, exist_ok=True)
    rows = []
    t_all = time.perf_counter()
    for name in args.datasets:
        if dataset(args.work, name) is None:
            print(f"skipping {name}: its data is not on this machine")
            continue
        for every in args.every:
            for labels in args.labels:
                print(f"[{name} every {every}] {labels} ...", flush=True)
                nerf_args = None if args.labels_only else ["--preset", args.nerf_preset, *NERF_ARGS.get(name, [])]
                if nerf_args and args.threads:
                    nerf_args += ["--threads", str(args.threads)]
                rows.append(one_row(args.work, name, every, labels, nerf_args))
                print("    " + table(rows[-1:]).splitlines()[-1], flush=True)
    md = table(rows)
    print(md)
    print(f"total {time.perf_counter() - t_all:.0f} s on {machine()}")
    cmd = "python benchmarks/suite.py " + " ".join(argv if argv is not None else sys.argv[1:])
    (args.work / "results.json").write_text(json.dumps({"command": cmd, "machine": machine(), "rows": rows}, indent=2))
    if args.update_docs:
        update_section("suite", section_text(md, cmd))
    return 0


if __name__ == "__main__":
    sys.exit(main())
