"""``wscloc eval RUN``: the test split, every finished pose model of the run, and the report.

What it measures (docs/CONVENTIONS.md, "Evaluation"):

* per pose model, on the FULL test split: median / mean translation error (ground-truth units:
  metres for 7-Scenes, Cambridge and the built-in scene) and rotation error (degrees), and the
  fraction of test frames under each (translation, rotation) threshold (both must hold, strict
  ``<``).  Predictions live in the frame of the labels the model was trained on; they are mapped
  to ground truth by ONE Sim(3): Umeyama on the camera centres of those labels of the training
  frames the model saw (model.json's train + validation frames) against their ground truth.
  Test predictions never enter the alignment (BARF protocol);
* label quality of the initial and the refined labels (``wscloc.metrics.label_quality``,
  the function the label and nerf stages use);
* test-view PSNR of WFT-NeRF: RUN/nerf/metrics.json when the nerf stage computed it, else
  computed with the same function (``wscloc.nerf.evaluation.test_view_psnr``);
* per pose model with a radiance field (unless ``refine`` is off): its predictions refined
  against the field (``wscloc.pose.refine``; "WSCLoc + refinement", "baseline + refinement"),
  their errors after the refined labels' Sim(3), and each frame's calibrated confidence
  (metrics.json's "refinement", predictions_NAME_refined.txt);
* the test split's coverage (``wscloc.metrics.split_coverage``, ground truth only): median
  distance and angle from each test view to the nearest kept training frame, and the errors of
  the best kept pose given as the answer.  A regressor interpolates between its training
  poses, so this says how far the test split is within its reach.

Pose models are found generically: every directory RUN/X/ or RUN/X/Y/ that holds a finished
model of the pose stage (model.json + model.safetensors + config.json).  Its name is that
path relative to RUN ("pose", "pose-baseline", "pose/dfnet" ...).  The *main* model (the one
written to predictions.txt; the others go to predictions_<name>.txt) is ``main`` when given,
else the WSCLoc one (refined labels, view synthesis and inter-frame loss on), preferring the
one named "pose", else "pose", else the first by name.

Outputs, built in a temporary directory and renamed to RUN/eval/ on success: metrics.json,
predictions*.txt (hloc format, world-to-camera in the label frame, + .json notes with the
Sim(3) to ground truth), report.md with its PNG figures, and report.html (self-contained).

Python API (``wscloc run`` calls it)::

    metrics = main(EvalConfig(pose=None, main=None, device=None), "RUN")
    print(format_summary(metrics))
"""

from __future__ import annotations

import math
import re
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ..config import Option, StageCommand, add_torch_threads, apply_torch_threads, stage_config
from ..dense_reference import REFERENCES, build_dense_reference, reference_summary, with_reference
from ..device import pick_device
from ..errors import WsclocError
from ..formats.colmap import find_model, read_colmap_poses
from ..geometry import align_poses_sim3, pose_errors, umeyama
from ..io import atomic_directory, atomic_write_json, read_json
from ..metrics import (
    FIT_STATUSES,
    MIN_ALIGNMENT_FRAMES,
    alignment_mask,
    label_quality,
    label_status,
    split_coverage,
    summarize_errors,
    threshold_fractions,
)
from ..nerf.api import NerfRenderer
from ..nerf.checkpoint import latest_checkpoint
from ..nerf.data import load_training_data
from ..nerf.evaluation import read_test_image, test_view_psnr
from ..pose.data import load_labels
from ..pose.localize import Localizer, localization_note, write_hloc
from ..pose.models import load_model
from ..pose.refine import FieldMap, RefineConfig, load_refiner, read_query
from ..pose.run_models import PoseModel, best_model, find_pose_models, pick_main, resolve_model
from ..report import comparison, write_report
from ..report_data import report_data
from ..run_dir import METRICS_JSON, RunDir, RunFrame

# (translation in ground-truth units, rotation in degrees): the usual relocalization buckets
DEFAULT_THRESHOLDS: tuple[tuple[float, float], ...] = ((0.05, 5.0), (0.25, 2.0), (0.5, 5.0), (5.0, 10.0))


@dataclass
class EvalConfig:
    """Options of `evaluate` (all optional)."""

    pose: list[str] | None = None  # names of the pose models to evaluate (None: every finished one)
    main: str | None = None  # the model written to predictions.txt (None: the WSCLoc one)
    thresholds: tuple[tuple[float, float], ...] = DEFAULT_THRESHOLDS
    device: str | None = None  # None: cuda when available, else cpu
    batch_size: int = 32  # regressor inference batch
    partial: bool = False  # evaluate a run without a radiance field (no refinement, PSNR or renders)
    report: bool = True  # write report.md / report.html with figures
    render_frames: int = 3  # training frames and test frames (each) in the render grids; 0: no renders
    synthetic_views: int = 4  # synthetic views shown; 0: none
    render_width: int = 160  # renders at most this wide (working resolution when smaller)
    max_psnr_views: int = 20  # when the nerf stage left no test PSNR: test views rendered for it (0: all)
    seed: int = 0  # perturbations of the synthetic views rendered when none are cached
    # what the predictions are compared with: None, the dataset's ground truth; "dense", a
    # dense-SfM reference of every frame of the run, built once (`wscloc.dense_reference`)
    reference: str | None = None
    # refine every model's test predictions against the radiance field (rows "... + refinement")
    refine: bool = True

    def __post_init__(self) -> None:
        self.thresholds = tuple((float(t), float(r)) for t, r in self.thresholds)
        for t, r in self.thresholds:
            if not (t > 0 and r > 0):
                raise WsclocError(f"thresholds must be positive (translation, degrees), got ({t}, {r})")
        for name in ("batch_size", "render_width"):
            if getattr(self, name) < 1:
                raise WsclocError(f"{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if self.reference is not None and self.reference not in REFERENCES:
            raise WsclocError(f"--reference must be one of {', '.join(REFERENCES)}, got {self.reference!r}")
        for name in ("render_frames", "synthetic_views", "max_psnr_views"):
            if getattr(self, name) < 0:
                raise WsclocError(f"{name.replace('_', '-')} must be >= 0, got {getattr(self, name)}")


# -- the run's stages and pose models ----------------------------------------------------------


def check_stages(run: RunDir, partial: bool = False) -> dict:
    """Which stages the run has; raises a WsclocError naming the stage(s) to run when one that
    eval needs is missing.  Returns {"frames", "nerf": bool, "refined": bool}."""
    run.check()
    frames = run.frames()  # names `wscloc prepare` when it has not finished
    p = run.path
    missing = []
    if find_model(run.labels_dir("initial")) is None:
        missing.append(("label", f"`wscloc label {p}`"))
    nerf_dir = run.nerf_dir
    has_ckpt = latest_checkpoint(nerf_dir) is not None
    refined = find_model(run.labels_dir("refined")) is not None
    nerf_ok = has_ckpt and run.nerf_config_json.is_file() and refined
    if not nerf_ok and not partial:
        why = "has not finished" if nerf_dir.is_dir() else "has not run"
        missing.append(("nerf", f"`wscloc nerf {p}` (stage nerf {why}; or `wscloc eval --partial` to evaluate without it)"))
    models, unfinished = find_pose_models(run)
    if not models:
        if unfinished:
            missing.append(("pose", f"`wscloc pose {p}` to finish the interrupted training in {', '.join(unfinished)}"))
        else:
            missing.append(("pose", f"`wscloc pose {p}` (no finished pose model: no RUN/*/model.json)"))
    if missing:
        stages = ", ".join(s for s, _ in missing)
        raise WsclocError(f"{p}: cannot evaluate, stage{'s' if len(missing) > 1 else ''} {stages} missing; run "
                          + "; then ".join(h for _, h in missing))
    return {"frames": frames, "nerf": nerf_ok, "refined": refined, "models": models, "unfinished": unfinished}


# -- errors -------------------------------------------------------------------------------------


def label_to_gt_sim3(model: PoseModel, labels: dict[str, np.ndarray], train: dict[str, RunFrame],
                     interpolated: set[str] = frozenset()):
    """Sim(3) (s, R, t) with x_gt = s R x_label + t: Umeyama on the camera centres of the
    model's training labels (its train + validation frames, else every labelled training
    frame; the frames in ``interpolated`` left out by `wscloc.metrics.alignment_mask`, as in
    the label report) vs their ground truth.  Returns (s, R, t, fit frame names)."""
    names = list(model.meta.get("train_frames") or []) + list(model.meta.get("val_frames") or [])
    if not names:
        names = [n for n in train if n in labels]
    names = [n for n in names if n in labels and n in train and train[n].gt_c2w is not None]
    fit = alignment_mask([n not in interpolated for n in names])
    names = [n for n, keep in zip(names, fit) if keep]
    if len(names) < MIN_ALIGNMENT_FRAMES:
        raise WsclocError(f"only {len(names)} training frames of {model.name} have labels and ground truth; "
                          f"a Sim(3) needs 3")
    src = np.stack([labels[n][:3, 3] for n in names])
    dst = np.stack([train[n].gt_c2w[:3, 3] for n in names])
    s, R, t = umeyama(src, dst, with_scale=True, what=f"aligning the {model.labels} labels of {model.name} to ground truth")
    return float(s), np.asarray(R), np.asarray(t), names


def _label_quality(run: RunDir, kind: str, train: list[RunFrame]) -> dict | None:
    """label_quality of RUN/labels/KIND against ground truth, or None without labels / GT."""
    d = run.labels_dir(kind)
    if find_model(d) is None:
        return None
    poses = {n: c2w for n, (_, c2w) in read_colmap_poses(d).items()}
    gt = {f.name: f.gt_c2w for f in train if f.gt_c2w is not None}
    if not gt or any(n not in gt for n in poses):
        return None
    return label_quality(poses, gt, label_status(d), total=len(train))


def _test_errors(pred_c2w: np.ndarray, test: list[RunFrame], s, R, t, thresholds) -> dict:
    """Errors of the predictions of the test frames with ground truth after x -> s R x + t."""
    has = np.array([f.gt_c2w is not None for f in test])
    aligned = np.asarray(align_poses_sim3(pred_c2w[has], s, R, t))
    gt = np.stack([f.gt_c2w for f, h in zip(test, has) if h])
    tr, rot = pose_errors(aligned, gt)
    tr, rot = np.asarray(tr, np.float64), np.asarray(rot, np.float64)
    names = [f.name for f, h in zip(test, has) if h]
    return {
        "errors": summarize_errors(tr, rot),
        "thresholds": threshold_fractions(tr, rot, thresholds),
        "per_frame": [{"name": n, "translation": float(a), "rotation_deg": float(b)} for n, a, b in zip(names, tr, rot)],
    }


# -- the evaluation ------------------------------------------------------------------------------


@dataclass
class Evaluation:
    """What `evaluate` gathers on its way, step by step (the report is built from it)."""

    run: RunDir
    cfg: EvalConfig
    train: list[RunFrame]
    test: list[RunFrame]
    models: list[PoseModel]  # the main model first
    stem_of: dict[str, str]  # model name -> NAME of its predictions_NAME.txt
    device: object  # torch.device
    nerf: bool  # the run has a finished radiance field
    unfinished: list[str]  # pose models whose training was interrupted
    reference: dict | None = None  # what stands in for ground truth (reference.json), None: the dataset's
    metrics: dict = field(default_factory=dict)  # the metrics.json content so far
    quality: dict = field(default_factory=dict)  # label kind -> label_quality (None: not measurable)
    label_sets: dict = field(default_factory=dict)  # label kind -> frame name -> c2w
    predictions: dict = field(default_factory=dict)  # model name -> (M, 4, 4) label frame, test order
    aligned_pred: dict = field(default_factory=dict)  # model name -> (M, 4, 4) in ground truth
    refined_pred: dict = field(default_factory=dict)  # model name -> (M, 4, 4) its refined answers, label frame
    renderer: object = None  # the radiance field (wscloc.nerf.api.NerfRenderer) when there is one
    # refinement: one map for every model, and the kept-frame starts of each query, matched once
    shared_starts: dict = field(default_factory=dict)
    _field_map: object = None

    @property
    def field_map(self) -> FieldMap:
        if self._field_map is None:
            self._field_map = FieldMap(self.renderer)
        return self._field_map

    @property
    def main(self) -> PoseModel:
        return self.models[0]

    @property
    def test_split(self) -> str:
        """What the evaluation frames are (prepare's summary says)."""
        path = self.run.prepare_summary_json
        return (read_json(path).get("test_split") if path.is_file() else None) or "the dataset's test split"

    @property
    def gt_train(self) -> bool:
        """Enough training frames with ground truth (or reference poses) for the Sim(3)."""
        return sum(f.gt_c2w is not None for f in self.train) >= MIN_ALIGNMENT_FRAMES

    @property
    def test_gt(self) -> list[RunFrame]:
        return [f for f in self.test if f.gt_c2w is not None]


def main(config: EvalConfig, run: str | Path | RunDir, *, overwrite: bool = True, progress: bool = True,
         log: Callable[[str], None] | None = None) -> dict:
    """Evaluate every (or the chosen) finished pose model of a run on its test split, write
    RUN/eval/ (see the module docstring) and return the metrics.json content.  RUN/eval/ is
    always rebuilt (atomically): it is a function of the other stages' outputs, so there is
    nothing to keep (``overwrite`` and ``progress`` are the stage signature's)."""
    log = log or (lambda s: print(s, file=sys.stderr))
    t0 = time.perf_counter()
    ev = _setup(run if isinstance(run, RunDir) else RunDir(run), config, log)
    ev.metrics = _metrics_head(ev, _notes(ev))
    _label_metrics(ev)
    for m in ev.models:
        _model_metrics(ev, m, log)
    ev.metrics["best"] = best_model(ev.metrics["models"])
    if ev.nerf:
        ev.renderer = NerfRenderer.load(ev.run, device=str(ev.device))
        if ev.cfg.refine and ev.test:
            for m in ev.models:
                _refined_metrics(ev, m, log)
        ev.metrics["psnr"] = _psnr(ev.run, ev.renderer, ev.cfg, log)
        ev.metrics["test_psnr"] = ((ev.metrics["psnr"] or {}).get("test_views") or {}).get("psnr_mean")
    _write(ev, log, t0)
    if ev.device.type == "cuda":
        torch.cuda.empty_cache()
    out = ev.run.eval_dir
    log(f"eval: wrote {out}" + (f" (report: {out / 'report.html'})" if ev.cfg.report else ""))
    return _jsonable(ev.metrics)


def _setup(run: RunDir, cfg: EvalConfig, log) -> Evaluation:
    """The run's frames and the pose models to evaluate, the main one first."""
    stages = check_stages(run, partial=cfg.partial)
    frames: list[RunFrame] = stages["frames"]
    models: list[PoseModel] = stages["models"]
    if cfg.pose:
        chosen = [resolve_model(models, n) for n in cfg.pose]
        models = [m for m in models if any(m is c for c in chosen)]
    main = pick_main(models, cfg.main)
    models = [main] + [m for m in models if m is not main]
    stems = [m.file_stem() for m in models]
    if len(set(stems)) < len(stems):  # e.g. RUN/baseline and RUN/pose/baseline: use full paths
        stems = [re.sub(r"[^A-Za-z0-9._-]+", "_", m.name) for m in models]
    reference = None
    if cfg.reference is not None:
        frames = with_reference(frames, build_dense_reference(run, log))
        reference = {**reference_summary(run, cfg.reference),
                     "units": "the dense-SfM reference's own units (arbitrary), not metres"}
    test = [f for f in frames if f.split == "test"]
    return Evaluation(run, cfg, [f for f in frames if f.split == "train"], test, models,
                      {m.name: st for m, st in zip(models, stems)}, pick_device(cfg.device), stages["nerf"],
                      stages["unfinished"], reference=reference)


def _notes(ev: Evaluation) -> list[str]:
    """What the evaluation could not measure, and why."""
    notes: list[str] = []
    test, test_gt, gt_train, run = ev.test, ev.test_gt, ev.gt_train, ev.run
    if test and (not gt_train or not test_gt):
        notes.append("The dataset has no ground-truth poses" + ("" if not gt_train and not test_gt else
                     " for the training frames" if not gt_train else " for the test frames")
                     + ": no pose errors, thresholds or label quality; predictions are in the label frame.")
    elif len(test_gt) < len(test):
        notes.append(f"{len(test) - len(test_gt)} of {len(test)} test frames have no ground truth: "
                     f"errors are over the other {len(test_gt)}.")
    if not test:
        notes.append("The run has no evaluation frames (every frame was kept for training and the dataset has no "
                     "test split): nothing to predict or measure. Prepare with --every K > 1 to hold out the frames "
                     "between kept ones.")
    elif not test_gt:
        notes.append(f"The {len(test)} evaluation frames ({ev.test_split}) have no ground truth: their predictions "
                     f"are written, without errors.")
    if ev.reference:
        r = ev.reference
        notes.append(f"Errors are against a dense-SfM reference, not ground truth: {r['how']}, {r['registered']} of "
                     f"{r['frames']} frames registered; translations in its own arbitrary units, not metres.")
    summary = read_json(run.prepare_summary_json) if run.prepare_summary_json.is_file() else {}
    if summary.get("intrinsics_guessed"):
        label_cfg = run.labels_config_json("initial")
        refined = label_cfg.is_file() and read_json(label_cfg).get("refine_intrinsics")
        notes.append(f"The intrinsics were not known: {summary.get('intrinsics')}; "
                     + ("SfM refined them (labels/initial/cameras.txt)." if refined else "they were kept fixed.")
                     + " Give --focal-px or --fov-deg to prepare when you know them.")
    for u in ev.unfinished:
        notes.append(f"{u}: pose training was interrupted (checkpoint, no model.json); not evaluated. "
                     f"Resume it with `wscloc pose {run.path}`.")
    if not ev.nerf:
        notes.append(f"No trained radiance field (stage nerf): no refined labels, test-view PSNR or renders; "
                     f"run `wscloc nerf {run.path}`.")
    return notes


def _metrics_head(ev: Evaluation, notes: list[str]) -> dict:
    """metrics.json before any model is evaluated: the run, the protocol, the test split's reach."""
    test_gt, gt_train = ev.test_gt, ev.gt_train
    return {
        "run": str(ev.run.path.resolve()),
        "data": read_json(ev.run.run_json).get("data"),
        "units": "errors in ground-truth units (metres for 7-Scenes, Cambridge and the built-in scene), rotations "
                 "in degrees; predictions in the label frame (SfM: arbitrary units) unless mapped by their Sim(3)",
        "test_split": ev.test_split,
        "protocol": "each model's predictions are mapped to ground truth by ONE Sim(3): Umeyama on the camera "
                    "centres of the labels it was trained on (its training frames) vs their ground truth; test "
                    "predictions never enter the alignment",
        "test_frames": len(ev.test), "test_frames_with_gt": len(test_gt), "train_frames": len(ev.train),
        "ground_truth": gt_train and bool(test_gt), "thresholds": [list(t) for t in ev.cfg.thresholds],
        "main": ev.main.name, "models": {}, "labels": {}, "psnr": None, "test_psnr": None, "notes": notes,
        "device": str(ev.device),
        # how far the test views are from the kept training frames (ground truth): what an
        # absolute pose regressor, which interpolates its training poses, can reach
        "test_coverage": split_coverage(np.stack([f.gt_c2w for f in test_gt]),
                                        np.stack([f.gt_c2w for f in ev.train if f.gt_c2w is not None]))
        if gt_train and test_gt else None,
        "reference": ev.reference,
        "refinement": {},
    }


def _label_metrics(ev: Evaluation) -> None:
    """Quality of the initial and the refined labels (the label report's function)."""
    for kind in ("initial", "refined"):
        q = _label_quality(ev.run, kind, ev.train) if ev.gt_train else None
        ev.quality[kind] = q
        if q is not None:
            entry = {k: q[k] for k in ("frames", "labelled", "registered", "interpolated", "oriented", "given") if k in q}
            entry.update({"errors": q.get("errors"), "errors_registered": q.get("errors_registered"),
                          "alignment": q.get("alignment"), "note": q.get("note")})
            ev.metrics["labels"][kind] = entry
    init_cfg = ev.run.labels_config_json("initial")
    ev.metrics["labels"]["init"] = read_json(init_cfg).get("init") if init_cfg.is_file() else None


def _localizer(model: PoseModel, device, frames: list[RunFrame]):
    net, meta = load_model(model.path, device=device)
    meta = dict(meta)
    if frames and not meta.get("source_size"):
        meta["source_size"] = [frames[0].intrinsics.width, frames[0].intrinsics.height]
    return Localizer(net, meta, device)


def _model_metrics(ev: Evaluation, m: PoseModel, log) -> None:
    """One pose model on the full test split: its predictions and, with ground truth, their
    errors after its training labels' Sim(3)."""

    if m.labels not in ev.label_sets:
        ev.label_sets[m.labels] = load_labels(ev.run, m.labels)
    entry = {**m.summary(), "predictions": "predictions.txt" if m is ev.main else f"predictions_{ev.stem_of[m.name]}.txt"}
    ev.metrics["models"][m.name] = entry
    if not ev.test:
        ev.predictions[m.name] = np.zeros((0, 4, 4))
        return
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        loc = _localizer(m, ev.device, ev.train).localize([ev.run.image_path(f) for f in ev.test],
                                                          batch_size=ev.cfg.batch_size)
    for w in caught:
        log(f"eval: {m.name}: {w.message}")
    ev.predictions[m.name] = loc.c2w
    if ev.gt_train and ev.test_gt:
        # interpolated and field-completed labels do not fix the Sim(3) (wscloc.metrics)
        interp = {n for n, st in label_status(ev.run.labels_dir(m.labels)).items() if st not in FIT_STATUSES}
        s, R, t, fit = label_to_gt_sim3(m, ev.label_sets[m.labels], {f.name: f for f in ev.train}, interp)
        entry.update(_test_errors(loc.c2w, ev.test, s, R, t, ev.cfg.thresholds))
        entry["alignment"] = {"scale": s, "rotation": R.tolist(), "translation": t.tolist(), "fit_frames": len(fit),
                              "from": f"Umeyama on the {m.labels} labels of {len(fit)} training frames"}
        ev.aligned_pred[m.name] = np.asarray(align_poses_sim3(loc.c2w, s, R, t))
    if "errors" in entry:
        e = entry["errors"]
        log(f"eval: {m.name} ({m.title()}): median {e['trans_median']:.4g} / {e['rot_median_deg']:.3g} deg, "
            f"mean {e['trans_mean']:.4g} / {e['rot_mean_deg']:.3g} deg on {e['count']} test frames")


def refined_title(m: PoseModel) -> str:
    return "WSCLoc + refinement" if m.is_wscloc else "baseline + refinement" if m.is_baseline else f"{m.title()} + refinement"


def _refined_metrics(ev: Evaluation, m: PoseModel, log) -> None:
    """Model m's test predictions refined against the radiance field (`wscloc.pose.refine`),
    with their confidence, and their errors after the map's Sim(3): that of the refined labels
    the field holds (the WSCLoc model's), else m's own."""
    localizer = _localizer(m, ev.device, ev.train)
    localizer.meta["model_dir"] = m.name
    refiner = load_refiner(ev.run, localizer, RefineConfig(), device=str(ev.device), log=log,
                           field_map=ev.field_map, shared_starts=ev.shared_starts)
    answers = [refiner.refine(read_query(ev.run.image_path(f), refiner.intrinsics), P)
               for f, P in zip(ev.test, ev.predictions[m.name])]
    ev.refined_pred[m.name] = np.stack([a.c2w for a in answers])
    entry = {"title": refined_title(m), "from": m.name, "predictions": f"predictions_{ev.stem_of[m.name]}_refined.txt",
             "refined": int(sum(a.refined for a in answers)), "frames": len(answers),
             # the refined answers whose best start was the regressor's pose; the others started
             # from kept frames most like the query, which do not depend on the model
             "from_regressor": int(sum(bool(a.refined) and a.start == "regressor" for a in answers)),
             "seconds_per_query": float(np.mean([a.seconds["total"] for a in answers])),
             "min_probability": refiner.cfg.min_probability}
    ev.metrics["refinement"][m.name] = entry
    maps = [ev.metrics["models"][x.name] for x in ev.models if x.labels == "refined"] + [ev.metrics["models"][m.name]]
    al = next((e["alignment"] for e in maps if "alignment" in e), None)
    if al is None:
        return
    s, R, t = al["scale"], np.asarray(al["rotation"]), np.asarray(al["translation"])
    entry.update(_test_errors(ev.refined_pred[m.name], ev.test, s, R, t, ev.cfg.thresholds))
    best = _test_errors(np.stack([a.refined_c2w for a in answers]), ev.test, s, R, t, ev.cfg.thresholds)
    by_name = {f.name: a for f, a in zip(ev.test, answers)}
    for row, b in zip(entry["per_frame"], best["per_frame"]):
        a = by_name[row["name"]]
        row.update(probability=a.probability, refined=a.refined, refined_translation=b["translation"],
                   refined_rotation_deg=b["rotation_deg"], weaker_than_calibration=list(a.weaker),
                   outside_support=a.outside_support)
    entry["confidence"] = confidence_summary(entry["per_frame"])
    e = entry["errors"]
    log(f"eval: {entry['title']}: median {e['trans_median']:.4g} / {e['rot_median_deg']:.3g} deg; "
        f"{entry['refined']} of {len(answers)} refined ({entry['from_regressor']} of them from the model's own pose, the "
        f"rest from the kept frames most like the query); the others fell back to {m.name}")


def confidence_summary(per_frame: list[dict], far: float = 0.5) -> dict:
    """Error against confidence: per probability bin, the frames and the median error of their
    refined pose; and the share of frames whose refined pose is more than ``far`` off that are
    flagged: fell back to the regressor (a confidence below the threshold, or evidence outside
    the calibration's support)."""
    p = np.array([r["probability"] for r in per_frame])
    refined = np.array([bool(r["refined"]) for r in per_frame])
    t = np.array([r["refined_translation"] for r in per_frame])
    r = np.array([r["refined_rotation_deg"] for r in per_frame])
    bins = []
    for lo, hi in ((0.0, 0.25), (0.25, 0.5), (0.5, 0.75), (0.75, 1.01)):
        sel = (p >= lo) & (p < hi)
        bins.append({"probability": [lo, min(hi, 1.0)], "frames": int(sel.sum()),
                     "trans_median": float(np.median(t[sel])) if sel.any() else None,
                     "rot_median_deg": float(np.median(r[sel])) if sel.any() else None})
    off = t > far
    return {"bins": bins, "far": far, "far_frames": int(off.sum()),
            "far_flagged": float(np.mean(~refined[off])) if off.any() else None,
            "confident_frames": int(refined.sum()),
            "outside_support": int(sum(bool(r.get("outside_support")) for r in per_frame))}


def _write(ev: Evaluation, log, t0: float) -> None:
    """RUN/eval/, built in a temporary directory: predictions, the report, metrics.json."""

    with atomic_directory(ev.run.eval_dir, overwrite=True) as tmp:
        names = [f.name for f in ev.test]
        for m in ev.models:
            entry = ev.metrics["models"][m.name]
            note = localization_note(m.meta, ev.run)
            note["model_dir"] = m.name
            if "alignment" in entry:
                note["label_to_ground_truth_sim3"] = {k: entry["alignment"][k] for k in ("scale", "rotation", "translation")}
                note["label_to_ground_truth_from"] = entry["alignment"]["from"] + " (the evaluation's alignment)"
            write_hloc(tmp / entry["predictions"], names, ev.predictions[m.name], note)
            if m.name in ev.refined_pred:
                refined = ev.metrics["refinement"][m.name]
                write_hloc(tmp / refined["predictions"], names, ev.refined_pred[m.name],
                           {**note, "refinement": f"{refined['title']}: refined against the radiance field; per-frame "
                                                  f"confidence in metrics.json"})
        if ev.cfg.report:

            ev.metrics["report"] = write_report(tmp, report_data(ev, log))
        ev.metrics["seconds"] = round(time.perf_counter() - t0, 2)
        atomic_write_json(tmp / METRICS_JSON, _jsonable(ev.metrics))


def _psnr(run: RunDir, renderer, cfg: EvalConfig, log) -> dict | None:
    """Training / test-view PSNR: from RUN/nerf/metrics.json, else computed."""
    path = run.nerf_metrics_json
    stored = read_json(path) if path.is_file() else {}
    out: dict = {}
    tv = stored.get("train_views")
    if tv:
        out["train_views"] = {"psnr_mean": tv.get("psnr_mean"), "psnr_static_mean": tv.get("psnr_static_mean"),
                              "views": len(tv.get("frames", []))}
    test = stored.get("test_views")
    if test:
        out["source"] = f"{path.relative_to(run.path)} (computed by the nerf stage)"
    elif any(f.gt_c2w is not None for f in run.frames("test")):
        log("eval: the nerf stage left no test-view PSNR; rendering the test views")
        data = load_training_data(run, log=lambda m: None)
        test = test_view_psnr(renderer, data, cfg.max_psnr_views, 0, read=lambda v: read_test_image(run, v))
        out["source"] = "computed by eval (wscloc.nerf.evaluation.test_view_psnr)"
    if test:
        out["test_views"] = {"psnr_mean": test.get("psnr_mean"), "views": len(test.get("views", [])),
                             "psnr": test.get("psnr"), "names": test.get("views"),
                             "psnr_optimised_mean": test.get("psnr_optimised_mean"),
                             "how": "test views rendered at their ground-truth poses mapped into the label frame by the "
                                    "training frames' Sim(3); appearance from the test image's histogram"}
    if "steps" in stored:
        out["nerf_steps"] = stored["steps"]
    return out or None


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


# -- the terminal summary --------------------------------------------------------------------------


def format_summary(metrics: dict) -> str:
    """A short table for the terminal: label error before / after refinement, test-split
    errors per model, test-view PSNR, where the report is."""
    lines = []
    lab = metrics.get("labels", {})
    if lab.get("initial", {}).get("errors"):
        e0 = lab["initial"]["errors"]
        row = f"label error (median, training frames): initial {e0['trans_median']:.4g} / {e0['rot_median_deg']:.3g} deg"
        if lab.get("refined", {}).get("errors"):
            e1 = lab["refined"]["errors"]
            row += f" -> refined {e1['trans_median']:.4g} / {e1['rot_median_deg']:.3g} deg"
        lines.append(row)
    rows = []
    for name, m in metrics.get("models", {}).items():
        e = m.get("errors")
        if e:
            fr = " ".join(f"{100 * t['fraction']:.0f}%" if t["fraction"] is not None else "-" for t in m["thresholds"])
            rows.append((m["title"], name, f"{e['trans_median']:.4g}", f"{e['rot_median_deg']:.3g}",
                         f"{e['trans_mean']:.4g}", f"{e['rot_mean_deg']:.3g}", fr))
        else:
            rows.append((m["title"], name, "-", "-", "-", "-", "-"))
    if rows:
        th = " ".join(f"{t:g}/{r:g}" for t, r in metrics.get("thresholds", []))
        head = ("model", "dir", "med t", "med r(deg)", "mean t", "mean r", f"under {th}")
        widths = [max(len(str(r[i])) for r in [head, *rows]) for i in range(len(head))]
        truth = "the dense-SfM reference" if metrics.get("reference") else "ground truth"
        lines.append(f"test split ({metrics.get('test_frames_with_gt', 0)} of {metrics.get('test_frames')} frames with "
                     f"{truth}; translation in {truth} units):")
        for r in [head, *rows]:
            lines.append("  " + "  ".join(str(c).ljust(w) for c, w in zip(r, widths)))
    lines += _refined_summary(metrics)
    cov = metrics.get("test_coverage")
    if cov:
        lines.append(f"test views to the nearest kept frame (median): {cov['nearest_m']:.3g} / {cov['nearest_deg']:.3g} deg; "
                     f"best kept pose as the answer: {cov['retrieval_m']:.3g} / {cov['retrieval_deg']:.3g} deg")
    p = metrics.get("psnr") or {}
    if p.get("test_views", {}).get("psnr_mean") is not None:
        lines.append(f"test-view PSNR of WFT-NeRF: {p['test_views']['psnr_mean']:.2f} dB on {p['test_views']['views']} views")
    verdict = comparison(metrics)
    if verdict:
        lines.append(verdict)
    if metrics.get("test_frames"):
        lines.append(f"evaluation frames: {metrics.get('test_split')}; predictions (world-to-camera) are in the label "
                     f"frame, arbitrary SfM units unless the predictions' .json gives a Sim(3) to ground truth")
    for n in metrics.get("notes", []):
        lines.append(f"note: {n}")
    if metrics.get("report"):
        lines.append(f"report: {Path(metrics['run']) / 'eval' / metrics['report']['html']}")
    return "\n".join(lines)


def _refined_summary(metrics: dict) -> list[str]:
    lines = []
    for name, r in (metrics.get("refinement") or {}).items():
        e, c = r.get("errors"), r.get("confidence") or {}
        if not e:
            lines.append(f"  {r['title']}: {r['refined']} of {r['frames']} refined (no ground truth)")
            continue
        fr = " ".join(f"{100 * t['fraction']:.0f}%" if t["fraction"] is not None else "-" for t in r["thresholds"])
        flagged = "" if c.get("far_flagged") is None else \
            f"; {100 * c['far_flagged']:.0f}% of the {c['far_frames']} frames > {c['far']:g} off flagged (fell back)"
        start = "" if r.get("from_regressor") is None else f" ({r['from_regressor']} from the regressor's pose)"
        lines.append(f"  {r['title']} ({name}): median {e['trans_median']:.4g} / {e['rot_median_deg']:.3g} deg, "
                     f"under thresholds {fr}; {r['refined']} of {r['frames']} refined{start}{flagged}")
    return lines


# -- the command ----------------------------------------------------------------------------------


def parse_thresholds(text: str) -> tuple[tuple[float, float], ...]:
    """'0.05/5,0.25/2' -> ((0.05, 5.0), (0.25, 2.0)): translation (ground-truth units) / degrees."""
    out = []
    for item in text.split(","):
        parts = item.strip().split("/")
        try:
            if len(parts) != 2:
                raise ValueError
            out.append((float(parts[0]), float(parts[1])))
        except ValueError:
            raise WsclocError(f"--thresholds: {item.strip()!r} is not TRANSLATION/DEGREES (e.g. 0.25/2)") from None
    return tuple(out)


OPTIONS = (
    Option("--main", "main", "the model written to predictions.txt (default: the WSCLoc one)", type=str, metavar="NAME"),
    Option("--partial", "partial", "evaluate a run without a trained radiance field (no refined labels, PSNR or "
           "renders)", const=True),
    Option("--no-report", "report", "metrics and predictions only (no plots, no renders)", const=False),
    Option("--render-frames", "render_frames", "training and test frames (each) rendered in the report (0: none)",
           metavar="N"),
    Option("--synthetic-views", "synthetic_views", "synthetic views shown in the report (0: none)", metavar="N"),
    Option("--render-width", "render_width", "report renders at most this wide", metavar="PX"),
    Option("--reference", "reference", "compare with a dense-SfM reference of every frame of the run (COLMAP "
           "defaults, built once into RUN/reference/dense/) instead of ground truth", choices=REFERENCES),
    Option("--no-refine", "refine", "no rows with each model's predictions refined against the radiance field",
           const=False),
    Option("--batch-size", "batch_size", "regressor inference batch"),
    Option("--device", "device", "torch device (default: cuda when available, else cpu)", type=str),
)


def _extra(p) -> None:
    p.add_argument("--pose", action="append", metavar="NAME",
                   help="evaluate only this pose model (its directory relative to RUN, e.g. pose or pose-baseline; "
                        "repeatable; default: every finished one)")
    p.add_argument("--thresholds", default=None, metavar="T/R,...",
                   help="accuracy thresholds, translation (ground-truth units) / degrees, comma-separated "
                        "(default: " + ",".join(f"{t:g}/{r:g}" for t, r in DEFAULT_THRESHOLDS) + ")")
    add_torch_threads(p)


def _command(args) -> int:
    apply_torch_threads(args)
    base: dict = {"pose": args.pose}
    if args.thresholds is not None:
        base["thresholds"] = parse_thresholds(args.thresholds)
    metrics = main(stage_config(EvalConfig, args, base=base, stage="eval"), args.run)
    print(format_summary(metrics))
    return 0


COMMAND = StageCommand(
    name="eval",
    description="Evaluate the run on its full test split: for every finished pose model under RUN (RUN/pose/, "
                "RUN/pose-baseline/, RUN/pose/NAME/ ...) the median / mean translation and rotation errors and the "
                "fraction of frames under the usual thresholds, after mapping its label frame to ground truth with "
                "the Sim(3) of its TRAINING labels (never the test predictions); the quality of the initial and "
                "refined labels; WFT-NeRF's test-view PSNR.  Writes RUN/eval/metrics.json, predictions.txt (hloc "
                "format, the WSCLoc model; predictions_NAME.txt for the others), report.md and a self-contained "
                "report.html (always rebuilt).",
    config=EvalConfig, options=OPTIONS, run=_command,
    positionals=(("run", dict(metavar="RUN", help="run directory with finished label, nerf and pose stages")),),
    overwrite_help=None, extra=_extra,
)
register = COMMAND.register
