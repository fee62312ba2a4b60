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

sys.path.insert(0, str(Path(__file__).resolve().parent))

from beside import fresh_copy  # noqa: E402

from wscloc._pycolmap import import_pycolmap  # noqa: E402
from wscloc.formats.colmap import read_colmap_flags, read_colmap_poses, write_colmap_text  # noqa: E402
from wscloc.formats.common import read_sidecar  # noqa: E402
from wscloc.geometry.align import umeyama  # noqa: E402
from wscloc.io import atomic_write_json, read_json  # noqa: E402


def complete_labels(src: Path, dst: Path, model: str) -> list[str]:
    """Copy ``src`` into ``dst`` with the frames SfM left out labelled from ground truth; returns
    their names."""
    run = fresh_copy(src, dst)
    shutil.copytree(src / model, dst / model)
    frames = {f.name: f for f in run.frames("train")}
    labels_dir = dst / "labels" / "initial"
    meta = read_json(labels_dir / "labels.json")
    status = {f["name"]: f["status"] for f in meta["frames"]}
    poses = read_colmap_poses(labels_dir)
    registered = [n for n in poses if status.get(n) == "registered" and frames[n].gt_c2w is not None]
    s, R, t = umeyama(np.stack([poses[n][1][:3, 3] for n in registered]),
                      np.stack([frames[n].gt_c2w[:3, 3] for n in registered]))
    left = [n for n in poses if status.get(n) != "registered" and frames[n].gt_c2w is not None]
    for name in left:  # the inverse of the Sim(3) gt = s R x + t
        gt = frames[name].gt_c2w
        c2w = np.eye(4)
        c2w[:3, :3] = R.T @ gt[:3, :3]
        c2w[:3, 3] = R.T @ (gt[:3, 3] - t) / s
        poses[name] = (poses[name][0], c2w)
    rec = import_pycolmap().Reconstruction(str(labels_dir))
    points = [p for _, p in sorted(rec.points3D.items())]
    sidecar = read_sidecar(labels_dir)
    flags = {n: v for n, v in read_colmap_flags(labels_dir).items() if n not in left}
    sidecar.pop("flags", None)
    write_colmap_text(labels_dir, [(n, intr, c2w) for n, (intr, c2w) in poses.items()],
                      np.array([p.xyz for p in points]).reshape(-1, 3),
                      colors=np.array([p.color for p in points], np.uint8).reshape(-1, 3), flags=flags or None,
                      sidecar=sidecar)
    for f in meta["frames"]:
        if f["name"] in left:
            f["status"] = "registered"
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
