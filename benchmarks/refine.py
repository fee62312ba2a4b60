"""Test-time refinement on a finished run: accuracy, confidence and time per query.

For the test frames of RUN (every ``--every``-th), the run's pose model predicts, and
`wscloc.pose.refine` refines each prediction against the run's radiance field with its default
settings.  Reported:

* errors (after the model's own training-label Sim(3) to ground truth) of the regressor, of
  the refined pose and of the answer (the refined pose, or the regressor's when it fell back);
  the recalls at 5 cm / 5 deg, 25 cm / 2 deg and 50 cm / 5 deg;
* the share of frames whose refined pose is more than 0.5 m off that are flagged (fell back: a low confidence, or evidence outside the calibration's support);
* time per query with its breakdown (render, match: SIFT and matching, PnP), and the one-off
  set-up (stored views of the kept frames, the calibration) apart from it.

    python benchmarks/refine.py RUN [--model pose/wscloc] [--every 4] [--threads 2] [--out FILE]

The calibration is read from RUN/refine/ when there, else fitted and written there; use a
copy of a run you want to keep untouched.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from wscloc.geometry import align_poses_sim3, pose_errors
from wscloc.pose.localize import Localizer
from wscloc.pose.refine import RefineConfig, load_refiner, read_query
from wscloc.run_dir import RunDir

RECALLS = ((0.05, 5.0), (0.25, 2.0), (0.5, 5.0))


def _errors(c2w: np.ndarray, gt: np.ndarray, sim3: dict) -> tuple[np.ndarray, np.ndarray]:
    aligned = np.asarray(align_poses_sim3(c2w, sim3["scale"], np.asarray(sim3["rotation"]), np.asarray(sim3["translation"])))
    t, r = pose_errors(aligned, gt)
    return np.asarray(t, np.float64), np.asarray(r, np.float64)


def _summary(t: np.ndarray, r: np.ndarray) -> dict:
    return {"trans_median": float(np.median(t)), "rot_median_deg": float(np.median(r)),
            "recalls": {f"{a:g}m/{b:g}deg": float(np.mean((t < a) & (r < b))) for a, b in RECALLS}}


def map_alignment(run: RunDir) -> dict | None:
    """The Sim(3) to ground truth of the map's own labels (RUN/labels/refined/quality.json)."""
    path = run.labels_dir("refined") / "quality.json"
    return json.loads(path.read_text()).get("alignment") if path.is_file() else None


def measure(run: RunDir, model: str | None, every: int, cfg: RefineConfig, log, align: str = "model") -> dict:
    localizer = Localizer.from_run(run, device="cpu", name=model)
    sim3 = localizer.meta.get("label_to_gt") if align == "model" else map_alignment(run)
    if not sim3:
        raise SystemExit(f"{run.path}: no Sim(3) to ground truth ({align}); nothing to measure against")
    tick = time.perf_counter()
    refiner = load_refiner(run, localizer, cfg, device="cpu", log=log)
    setup = time.perf_counter() - tick
    test = [f for f in run.frames("test") if f.gt_c2w is not None][::every]
    images = [read_query(run.image_path(f), refiner.intrinsics) for f in test]
    pred = localizer.predict_images(images)
    answers = []
    for k, (im, P) in enumerate(zip(images, pred)):
        answers.append(refiner.refine(im, P))
        if (k + 1) % 10 == 0:
            log(f"refine: {k + 1} of {len(test)} queries")
    gt = np.stack([f.gt_c2w for f in test])
    rows = {"regressor": _errors(pred, gt, sim3), "refined pose": _errors(np.stack([a.refined_c2w for a in answers]), gt, sim3),
            "answer": _errors(np.stack([a.c2w for a in answers]), gt, sim3)}
    refined = np.array([a.refined for a in answers])
    far = rows["refined pose"][0] > 0.5
    seconds = {k: float(np.mean([a.seconds[k] for a in answers])) for k in ("total", "render", "match", "pnp")}
    return {
        "run": str(run.path), "model": localizer.meta.get("model_dir"), "queries": len(test), "every": every,
        "align": align,
        "config": asdict(cfg), "setup_seconds": setup, "threads": torch.get_num_threads(),
        "errors": {k: _summary(*v) for k, v in rows.items()},
        "refined": int(sum(a.refined for a in answers)),
        "far_frames": int(far.sum()),
        "far_flagged": float(np.mean(~refined[far])) if far.any() else None,
        "outside_support": int(sum(a.outside_support for a in answers)),
        "confident_but_off": int(np.sum(~far & refined & (rows["refined pose"][0] > 0.25))),
        "seconds_per_query": seconds,
        "per_frame": [{"name": f.name, "probability": a.probability, "refined": a.refined, "start": a.start,
                       "inliers": a.inliers, "agreeing_starts": a.agreeing_starts, "weaker": list(a.weaker),
                       "centre_spread_m": a.centre_spread_m,
                       "regressor": [float(rows["regressor"][0][i]), float(rows["regressor"][1][i])],
                       "refined_pose": [float(rows["refined pose"][0][i]), float(rows["refined pose"][1][i])]}
                      for i, (f, a) in enumerate(zip(test, answers))],
        "machine": f"{platform.machine()}, {platform.processor() or 'cpu'}, {torch.get_num_threads()} torch threads",
    }


def report(res: dict) -> str:
    lines = [f"{res['run']} ({res['model']}): {res['queries']} test queries (every {res['every']}th)"]
    for name, e in res["errors"].items():
        rec = ", ".join(f"{k} {100 * v:.0f}%" for k, v in e["recalls"].items())
        lines.append(f"  {name:13s} median {e['trans_median']:.3f} m / {e['rot_median_deg']:.2f} deg; {rec}")
    ff = res["far_flagged"]
    lines.append(f"  refined {res['refined']} of {res['queries']}; refined poses > 0.5 m off: {res['far_frames']}, "
                 f"flagged: {'-' if ff is None else f'{100 * ff:.0f}%'}; "
                 f"{res['outside_support']} fell back outside the calibration's support")
    s = res["seconds_per_query"]
    lines.append(f"  per query {s['total']:.2f} s (render {s['render']:.2f}, match {s['match']:.2f}, PnP {s['pnp']:.3f}); "
                 f"set-up {res['setup_seconds']:.1f} s; {res['machine']}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", metavar="RUN")
    ap.add_argument("--model", default=None, help="pose model (default: the run's main one)")
    ap.add_argument("--every", type=int, default=1, help="every N-th test frame")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--polish-rounds", type=int, default=None)
    ap.add_argument("--retrieved", type=int, default=None)
    ap.add_argument("--width", type=int, default=None, help="matching width (default: RefineConfig's)")
    ap.add_argument("--min-inliers", type=int, default=None, help="PnP inliers to accept a pose")
    ap.add_argument("--out", default=None, help="JSON results")
    ap.add_argument("--align", choices=("model", "map"), default="model",
                    help="the Sim(3) to ground truth: the pose model's training labels' (as eval), or the map's "
                         "refined labels' (for a map trained apart from the model's labels)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg = RefineConfig()
    if args.polish_rounds is not None:
        cfg.polish_rounds = args.polish_rounds
    if args.retrieved is not None:
        cfg.retrieved = args.retrieved
    if args.width is not None:
        cfg.match.width = args.width
    if args.min_inliers is not None:
        cfg.match.min_inliers = args.min_inliers
    res = measure(RunDir(args.run), args.model, args.every, cfg, lambda m: print(m, file=sys.stderr, flush=True),
                  args.align)
    print(report(res))
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
