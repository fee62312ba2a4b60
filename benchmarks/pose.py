"""Benchmark of stage 4 (WFT-Pose) on the built-in synthetic `room` scene.

For each sparse setting (every 10th training frame = 10 %, every 5th = 20 %):

* baseline: PoseNet trained on the raw SfM labels (`--labels initial --no-rvs --no-if`);
* WSCLoc:   PoseNet trained on the WFT-NeRF refined labels with TE-based view synthesis and
            the inter-frame loss (`wscloc nerf`, then `wscloc pose` with its defaults).

Both are evaluated on the full test split (two held-out sequences): predictions in the label
frame are mapped to ground truth with the one Sim(3) estimated from the kept training frames'
labels (Umeyama on camera centres, stored in RUN/pose/model.json), never from test
predictions; median / mean translation (m) and rotation (deg) errors.

Every stage runs through the `wscloc` command line; the exact commands and their run times are
printed and saved to WORK/results.json.  Both models live in one run directory per setting
(RUN/pose/baseline/, RUN/pose/wscloc/); outputs are reused when present (delete WORK/runK to
recompute).  Usage:

    python benchmarks/pose.py [--work /tmp/wscloc-bench-pose] [--every 10 5] [--steps 3000]
                              [--backbone mobilenet_v3_small] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def sh(cmd: list[str], log: list[dict], what: str) -> float:
    print("$ " + shlex.join(cmd), flush=True)
    t = time.time()
    subprocess.run(cmd, check=True)
    dt = time.time() - t
    log.append({"what": what, "command": shlex.join(cmd), "seconds": round(dt, 1)})
    print(f"  ({dt:.1f} s)", flush=True)
    return dt


def evaluate(run_dir: Path, name: str) -> dict:
    """Test-split errors of the pose model RUN/pose/NAME, in metres and degrees after the
    training-frame Sim(3)."""
    from wscloc.geometry import align_poses_sim3, pose_errors, summarize_errors
    from wscloc.pose.localize import Localizer
    from wscloc.run_dir import RunDir

    run = RunDir(run_dir)
    test = run.frames("test")
    loc = Localizer.from_run(run, name=name)
    t0 = time.time()
    res = loc.localize([run.image_path(f) for f in test], batch_size=64)
    infer_s = time.time() - t0
    sim3 = loc.meta["label_to_gt"]
    if sim3 is None:
        raise SystemExit(f"{run.pose_dir(name)}: no Sim(3) from labels to ground truth in model.json")
    est = align_poses_sim3(res.c2w, sim3["scale"], np.asarray(sim3["rotation"]), np.asarray(sim3["translation"]))
    gt = np.stack([f.gt_c2w for f in test])
    t, r = pose_errors(est, gt)
    out = summarize_errors(t, r)
    out.update({"test_frames": len(test), "inference_seconds": round(infer_s, 2),
                "train_fit_label_units": loc.meta["train_fit"], "val_label_units": loc.meta["val"]})
    return out


def label_quality(run_dir: Path, kind: str) -> dict | None:
    """Errors of the training labels of ``kind`` after their Sim(3) to ground truth."""
    from wscloc.geometry import align_poses_sim3, pose_errors, summarize_errors, umeyama
    from wscloc.pose.data import frame_label, load_labels
    from wscloc.run_dir import RunDir

    run = RunDir(run_dir)
    try:
        labels = load_labels(run, kind)
    except Exception:
        return None
    frames = [f for f in run.frames("train") if frame_label(labels, f) is not None]
    est = np.stack([frame_label(labels, f) for f in frames])
    gt = np.stack([f.gt_c2w for f in frames])
    s, R, t = umeyama(est[:, :3, 3], gt[:, :3, 3])
    te, re = pose_errors(align_poses_sim3(est, s, R, t), gt)
    return summarize_errors(te, re)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", default="/tmp/wscloc-bench-pose")
    ap.add_argument("--scene", default="room", help="synthetic preset (tiny: a smoke run of the whole script)")
    ap.add_argument("--every", type=int, nargs="+", default=[10, 5])
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--backbone", default="mobilenet_v3_small",
                    help="PoseNet backbone (the paper's resnet34 is ~8x slower on 2 CPU cores)")
    ap.add_argument("--width", type=int, default=160, help="regressor input width")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--nerf-args", default="", help="extra arguments for `wscloc nerf`")
    ap.add_argument("--pose-args", default="", help="extra arguments for both `wscloc pose` runs")
    args = ap.parse_args()

    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    log: list[dict] = []
    data = work / args.scene
    wscloc = [sys.executable, "-m", "wscloc.cli"]
    if not (data / "synth.json").is_file():
        sh(wscloc + ["synth", str(data), "--preset", args.scene], log, f"synth {args.scene}")
    common = ["--model", "posenet", "--backbone", args.backbone, "--width", str(args.width), "--steps", str(args.steps),
              "--threads", str(args.threads), "--quiet", *shlex.split(args.pose_args)]
    results = {}
    for every in args.every:
        run = work / f"run{every}"
        if not (run / "labels" / "initial").is_dir():
            shutil.rmtree(run, ignore_errors=True)
            sh(wscloc + ["prepare", str(data), str(run), "--every", str(every)], log, f"prepare every {every}")
            sh(wscloc + ["label", str(run)], log, f"label every {every}")
        if not (run / "pose" / "baseline" / "model.json").is_file():
            sh(wscloc + ["pose", str(run), "--name", "baseline", "--labels", "initial", "--no-rvs", "--no-if", *common],
               log, f"pose baseline every {every}")
        if not (run / "labels" / "refined").is_dir():
            sh(wscloc + ["nerf", str(run), *shlex.split(args.nerf_args)], log, f"nerf every {every}")
        if not (run / "pose" / "wscloc" / "model.json").is_file():
            sh(wscloc + ["pose", str(run), "--name", "wscloc", *common], log, f"pose wscloc every {every}")
        res = {
            "baseline": evaluate(run, "baseline"), "wscloc": evaluate(run, "wscloc"),
            "labels_initial": label_quality(run, "initial"), "labels_refined": label_quality(run, "refined"),
        }
        b, w = res["baseline"], res["wscloc"]
        res["ratio_median_translation"] = w["trans_median"] / b["trans_median"]
        res["ratio_median_rotation"] = w["rot_median_deg"] / b["rot_median_deg"]
        results[f"every_{every}"] = res
        print(f"every {every}: baseline {b['trans_median']:.3f} m / {b['rot_median_deg']:.2f} deg, "
              f"WSCLoc {w['trans_median']:.3f} m / {w['rot_median_deg']:.2f} deg "
              f"(ratios {res['ratio_median_translation']:.2f} / {res['ratio_median_rotation']:.2f})", flush=True)
    out = {"settings": vars(args), "commands": log, "results": results}
    (work / "results.json").write_text(json.dumps(out, indent=2) + "\n")
    print(f"results in {work / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
