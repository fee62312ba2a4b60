"""Where the NeRF's pose corrections start from given labels: as given, after rotation averaging,
and after the bundle adjustment of `wscloc.sfm.adjust` (no field trained).

    python benchmarks/adjust.py RUN [RUN ...] [--preset standard]

RUN: a run labelled with given labels and ground truth (`wscloc label RUN --init noisy ...`, or
the suite's noisy rows).  The starts come from the NeRF trainer itself (`Trainer.__init__` with
and without `bundle_adjustment`, corrections still zero), so they are what `wscloc nerf` starts
from.  Errors after one Sim(3) to ground truth fitted on all given frames: median (90th
percentile), ground-truth units / degrees.  One markdown row per run.
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

from wscloc.metrics import aligned_pose_errors
from wscloc.nerf.config import make_config
from wscloc.nerf.data import load_training_data
from wscloc.nerf.trainer import Trainer
from wscloc.run_dir import RunDir


def _errors(P: np.ndarray, gt: np.ndarray) -> str:
    a = aligned_pose_errors(P, gt)
    t, r = a["trans_err"], a["rot_err_deg"]
    return f"{np.median(t):.4g} / {np.median(r):.2f} ({np.percentile(t, 90):.3g} / {np.percentile(r, 90):.1f})"


def row(path: str, preset: str) -> str:
    run = RunDir(path)
    data = load_training_data(run, log=lambda _: None)
    if data.gt_c2w is None:
        raise SystemExit(f"{path}: no ground truth")
    logs: list[str] = []
    starts = {}
    seconds = 0.0
    for ba in (False, True):
        cfg = make_config(preset, bundle_adjustment=ba, device="cpu")
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            tr = Trainer(data, cfg, log=logs.append if ba else (lambda _: None), tensorboard=False)
        if ba:
            seconds = time.perf_counter() - t0
            placed = int(tr.bundle_adjusted.sum())
        starts[ba] = tr.refined_c2w()
    note = next((m.split(": ", 1)[1] for m in logs if "bundle adjustment" in m), "")
    return (f"| {run.path.name} | {len(data.names)} | {_errors(data.init_c2w, data.gt_c2w)} | "
            f"{_errors(starts[False], data.gt_c2w)} | {_errors(starts[True], data.gt_c2w)} | {placed} | "
            f"{seconds:.1f} | {note} |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--preset", default="standard", help="the NeRF preset whose trainer makes the starts")
    args = ap.parse_args(argv)
    print("| run | frames | given | rotation-averaged | bundle-adjusted | placed | trainer start (s) | log |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in args.runs:
        print(row(r, args.preset), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
