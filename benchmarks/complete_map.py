"""How far test-time refinement gets when the map covers the whole scene.

The frames SfM left out of a run (interpolated, oriented) get their ground-truth poses, mapped
into the run's label frame by the Sim(3) of its registered frames, and count as registered; then
a new field is trained on those labels and the run's pose model is refined against it.  The
difference from the run's own refinement is what completing those frames (label completion)
would be worth; the figures are an upper bound, not a result of the method.

    python benchmarks/complete_map.py RUN --work WORK [--model pose/wscloc] [--threads N]

RUN: a finished run with ground truth (e.g. `wscloc run builtin RUN`); WORK/RUN-NAME gets the
copy (prepare, the initial labels edited, the pose model), then `wscloc nerf` and `wscloc eval
--pose MODEL` run on it with the run's preset.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from wscloc.geometry.align import umeyama
from wscloc.io import atomic_write_json, atomic_write_text, read_json
from wscloc.run_dir import RUN_JSON, RunDir


def _read_images_txt(path: Path) -> tuple[list[str], dict[str, tuple[int, np.ndarray]]]:
    """COLMAP images.txt: its lines and, per image name, (line index, camera-to-world)."""
    lines = path.read_text().split("\n")
    poses = {}
    for i, line in enumerate(lines):
        v = line.split()
        if len(v) == 10 and not line.startswith("#"):
            qw, qx, qy, qz, tx, ty, tz = (float(x) for x in v[1:8])
            w2c = np.eye(4)
            w2c[:3, :3] = Rotation.from_quat([qx, qy, qz, qw]).as_matrix()
            w2c[:3, 3] = (tx, ty, tz)
            poses[v[9]] = (i, np.linalg.inv(w2c))
    return lines, poses


def complete_labels(src: Path, dst: Path, model: str) -> list[str]:
    """Copy ``src`` into ``dst`` with the frames SfM left out labelled from ground truth; returns
    their names."""
    shutil.rmtree(dst, ignore_errors=True)
    dst.mkdir(parents=True)
    shutil.copytree(src / "prepare", dst / "prepare")
    shutil.copy(src / RUN_JSON, dst / RUN_JSON)
    shutil.copytree(src / "labels" / "initial", dst / "labels" / "initial")
    shutil.copytree(src / model, dst / model)
    run = RunDir(dst)
    frames = {f.name: f for f in run.frames("train")}
    labels_dir = dst / "labels" / "initial"
    meta = read_json(labels_dir / "labels.json")
    status = {f["name"]: f["status"] for f in meta["frames"]}
    lines, poses = _read_images_txt(labels_dir / "images.txt")
    registered = [n for n in poses if status.get(n) == "registered" and frames[n].gt_c2w is not None]
    s, R, t = umeyama(np.stack([poses[n][1][:3, 3] for n in registered]),
                      np.stack([frames[n].gt_c2w[:3, 3] for n in registered]))
    left = [n for n in poses if status.get(n) != "registered" and frames[n].gt_c2w is not None]
    for name in left:
        gt = frames[name].gt_c2w
        c2w = np.eye(4)
        c2w[:3, :3] = R.T @ gt[:3, :3]
        c2w[:3, 3] = R.T @ (gt[:3, 3] - t) / s
        w2c = np.linalg.inv(c2w)
        qx, qy, qz, qw = Rotation.from_matrix(w2c[:3, :3]).as_quat()
        v = lines[poses[name][0]].split()
        lines[poses[name][0]] = " ".join([v[0], *(f"{x:.17g}" for x in (qw, qx, qy, qz, *w2c[:3, 3])), v[8], v[9]])
    for f in meta["frames"]:
        if f["name"] in left:
            f["status"] = "registered"
    atomic_write_text(labels_dir / "images.txt", "\n".join(lines))
    atomic_write_json(labels_dir / "labels.json", meta)
    return left


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path, help="a finished run with ground truth")
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--model", default="pose/wscloc", help="the pose model to refine (default pose/wscloc)")
    ap.add_argument("--preset", default="standard", help="the run's preset (default standard)")
    ap.add_argument("--threads", type=int, default=0)
    args = ap.parse_args()
    dst = args.work / f"{args.run.name}-complete"
    left = complete_labels(args.run, dst, args.model)
    print(f"{len(left)} frames SfM left out labelled from ground truth: {', '.join(left)}", flush=True)
    threads = ["--threads", str(args.threads)] if args.threads else []
    wscloc = [sys.executable, "-m", "wscloc"]
    subprocess.run([*wscloc, "nerf", str(dst), "--preset", args.preset, "--quiet", *threads], check=True)
    subprocess.run([*wscloc, "eval", str(dst), "--pose", args.model, "--quiet", *threads], check=True)
    metrics = json.loads((dst / "eval" / "metrics.json").read_text())
    own = json.loads((args.run / "eval" / "metrics.json").read_text()) if (args.run / "eval" / "metrics.json").is_file() else {}
    for title, m in (("the run", own), ("the completed map", metrics)):
        r = (m.get("refinement") or {}).get(args.model)
        if not r:
            continue
        e, th, c = r["errors"], r.get("thresholds", {}), r.get("confidence", {})
        print(f"{title}: refinement median {e['trans_median']:.4g} / {e['rot_median_deg']:.3g} deg, "
              f"{r['refined']} of {r['frames']} refined, within thresholds {th}, "
              f"far answers {c.get('far_frames')} (flagged {c.get('far_flagged')}); test-view PSNR {m.get('test_psnr')}")


if __name__ == "__main__":
    main()
