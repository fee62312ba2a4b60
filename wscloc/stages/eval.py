"""``wscloc eval RUN``: the test split, every finished pose model of the run, and the report.

What it measures (METHOD.md, "Evaluation protocol"):

* per pose model, on the FULL test split: median / mean translation error (ground-truth units:
  metres for 7-Scenes, Cambridge and the built-in scene) and rotation error (degrees), and the
  fraction of test frames under each (translation, rotation) threshold (both must hold, strict
  ``<``).  Predictions live in the frame of the labels the model was trained on; they are mapped
  to ground truth by ONE Sim(3): Umeyama on the camera centres of those labels of the training
  frames the model saw (model.json's train + validation frames) against their ground truth.
  Test predictions never enter the alignment (BARF protocol);
* label quality of the initial and the refined labels (``wscloc.stages.label.label_quality``,
  the function the label and nerf stages use);
* test-view PSNR of WFT-NeRF: RUN/nerf/metrics.json when the nerf stage computed it, else
  computed with the same function (``wscloc.nerf.stage.test_view_psnr``);
* the test split's coverage (``wscloc.geometry.split_coverage``, ground truth only): median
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

    metrics = evaluate("RUN", EvalConfig(pose=None, main=None, device=None))
    print(format_summary(metrics))
"""

from __future__ import annotations

import math
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import WsclocError
from ..run_dir import RunDir, RunFrame

# (translation in ground-truth units, rotation in degrees): the usual relocalization buckets
DEFAULT_THRESHOLDS: tuple[tuple[float, float], ...] = ((0.05, 5.0), (0.25, 2.0), (0.5, 5.0), (5.0, 10.0))
# directories of RUN that belong to other stages: never searched for pose models
_NOT_POSE = {"prepare", "labels", "nerf", "eval"}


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

    def __post_init__(self) -> None:
        self.thresholds = tuple((float(t), float(r)) for t, r in self.thresholds)
        for t, r in self.thresholds:
            if not (t > 0 and r > 0):
                raise WsclocError(f"thresholds must be positive (translation, degrees), got ({t}, {r})")
        for name in ("batch_size", "render_width"):
            if getattr(self, name) < 1:
                raise WsclocError(f"{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        for name in ("render_frames", "synthetic_views", "max_psnr_views"):
            if getattr(self, name) < 0:
                raise WsclocError(f"{name.replace('_', '-')} must be >= 0, got {getattr(self, name)}")


# -- the run's stages and pose models ----------------------------------------------------------


@dataclass
class PoseModel:
    """A finished model of the pose stage found in the run."""

    name: str  # directory relative to RUN, "/"-separated
    path: Path
    config: dict  # config.json (PoseTrainConfig)
    meta: dict  # model.json

    @property
    def labels(self) -> str:
        return str(self.config.get("labels", self.meta.get("labels", "?")))

    @property
    def rvs(self) -> bool:
        return bool(self.config.get("rvs", False))

    @property
    def interframe(self) -> bool:
        return bool(self.config.get("interframe", False))

    @property
    def is_wscloc(self) -> bool:
        return self.labels == "refined" and self.rvs and self.interframe

    @property
    def is_baseline(self) -> bool:
        return self.labels == "initial" and not self.rvs and not self.interframe

    @property
    def architecture(self) -> str:
        m = self.meta.get("model", {})
        return {"posenet": "PoseNet", "dfnet": "DFNet"}.get(m.get("name"), str(m.get("name", "?")))

    @property
    def kind(self) -> str:
        if self.is_wscloc:
            return "wscloc"
        if self.is_baseline:
            return "baseline"
        return "variant"

    def title(self) -> str:
        """e.g. 'WSCLoc (PoseNet)', 'PoseNet on initial labels', 'PoseNet, refined labels, RVS, no IF'."""
        a = self.architecture
        if self.is_wscloc:
            return f"WSCLoc ({a})"
        if self.is_baseline:
            return f"{a} on initial labels"
        return f"{a}, {self.labels} labels, {'RVS' if self.rvs else 'no RVS'}, {'IF' if self.interframe else 'no IF'}"

    def file_stem(self) -> str:
        """Name for predictions_<stem>.txt: the directory without a leading "pose/"."""
        short = self.name[len("pose/"):] if self.name.startswith("pose/") else self.name
        return re.sub(r"[^A-Za-z0-9._-]+", "_", short)

    def summary(self) -> dict:
        m = self.meta.get("model", {})
        return {
            "dir": self.name, "title": self.title(), "kind": self.kind, "model": m.get("name"),
            "backbone": m.get("backbone"), "labels": self.labels, "rvs": self.rvs, "interframe": self.interframe,
            "steps": self.config.get("steps"), "input_size": self.meta.get("input_size"),
            "train_frames": len(self.meta.get("train_frames") or []), "val_frames": len(self.meta.get("val_frames") or []),
            "synthetic_views": self.meta.get("synthetic_views"), "interframe_pairs": self.meta.get("interframe_pairs"),
            "train_seconds": self.meta.get("train_seconds"),
        }


def _is_pose_dir(d: Path) -> bool:
    return (d / "model.json").is_file() and (d / "model.safetensors").is_file() and (d / "config.json").is_file()


def _candidate_dirs(run: RunDir) -> list[Path]:
    out = []
    for d in sorted(p for p in run.path.iterdir() if p.is_dir() and not p.name.startswith(".")):
        if d.name in _NOT_POSE:
            continue
        out.append(d)
        out += sorted(p for p in d.iterdir() if p.is_dir() and not p.name.startswith("."))
    return out


def find_pose_models(run: RunDir) -> tuple[list[PoseModel], list[str]]:
    """Finished pose models under RUN (depth 1 and 2) and the names of unfinished ones (a
    checkpoint without model.json: training was interrupted)."""
    from ..io import read_json

    models, unfinished = [], []
    for d in _candidate_dirs(run):
        name = d.relative_to(run.path).as_posix()
        if _is_pose_dir(d):
            meta, cfg = read_json(d / "model.json"), read_json(d / "config.json")
            if not isinstance(meta, dict) or "model" not in meta:
                raise WsclocError(f"{d / 'model.json'}: not a wscloc pose model description (no 'model' entry)")
            if not isinstance(cfg, dict) or "labels" not in cfg:
                raise WsclocError(f"{d / 'config.json'}: not a wscloc pose configuration (no 'labels' entry)")
            models.append(PoseModel(name, d, cfg, meta))
        elif (d / "checkpoint.json").is_file() and (d / "config.json").is_file():
            unfinished.append(name)
    return sorted(models, key=lambda m: m.name), sorted(unfinished)


def resolve_model(models: list[PoseModel], name: str, what: str = "--pose") -> PoseModel:
    """The model called ``name``: its directory relative to RUN, or NAME of RUN/pose/NAME/
    (the ``--name`` given to `wscloc pose`)."""
    for cand in (name.strip("/"), f"pose/{name.strip('/')}"):
        for m in models:
            if m.name == cand:
                return m
    raise WsclocError(f"{what} {name!r}: no finished pose model of that name; found {', '.join(m.name for m in models)}")


def pick_main(models: list[PoseModel], main: str | None = None) -> PoseModel:
    """The model written to predictions.txt (see the module docstring)."""
    if main is not None:
        return resolve_model(models, main, "--main")
    wscloc = [m for m in models if m.is_wscloc]
    pool = wscloc or models
    for m in pool:
        if m.name == "pose":
            return m
    return pool[0]


def check_stages(run: RunDir, partial: bool = False) -> dict:
    """Which stages the run has; raises a WsclocError naming the stage(s) to run when one that
    eval needs is missing.  Returns {"frames", "nerf": bool, "refined": bool}."""
    from ..formats.colmap import find_model
    from ..nerf.checkpoint import latest_checkpoint

    run.check()
    frames = run.frames()  # names `wscloc prepare` when it has not finished
    p = run.path
    missing = []
    if find_model(run.labels_dir("initial")) is None:
        missing.append(("label", f"`wscloc label {p}`"))
    nerf_dir = run.stage_dir("nerf")
    has_ckpt = latest_checkpoint(nerf_dir) is not None
    refined = find_model(run.labels_dir("refined")) is not None
    nerf_ok = has_ckpt and (nerf_dir / "config.json").is_file() and refined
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
    frame; frames in ``interpolated`` left out, as in the label report) vs their ground
    truth.  Returns (s, R, t, fit frame names)."""
    from ..geometry import umeyama

    names = list(model.meta.get("train_frames") or []) + list(model.meta.get("val_frames") or [])
    if not names:
        names = [n for n in train if n in labels]
    names = [n for n in names if n in labels and n in train and train[n].gt_c2w is not None]
    solid = [n for n in names if n not in interpolated]
    names = solid if len(solid) >= 3 else names  # interpolated guesses must not tilt the alignment
    if len(names) < 3:
        raise WsclocError(f"only {len(names)} training frames of {model.name} have labels and ground truth; "
                          f"a Sim(3) needs 3")
    src = np.stack([labels[n][:3, 3] for n in names])
    dst = np.stack([train[n].gt_c2w[:3, 3] for n in names])
    s, R, t = umeyama(src, dst, with_scale=True, what=f"aligning the {model.labels} labels of {model.name} to ground truth")
    return float(s), np.asarray(R), np.asarray(t), names


def _summary_names(e: dict | None) -> dict | None:
    """label_quality's error summary under summarize_errors' key names (one naming in metrics.json)."""
    if not e:
        return None
    return {"count": e["count"], "trans_median": e["translation_median"], "trans_mean": e["translation_mean"],
            "rot_median_deg": e["rotation_median_deg"], "rot_mean_deg": e["rotation_mean_deg"]}


def threshold_fractions(trans: np.ndarray, rot: np.ndarray, thresholds) -> list[dict]:
    """Fraction of frames with translation < T AND rotation < R, per (T, R)."""
    n = len(trans)
    return [{"translation": t, "rotation_deg": r,
             "fraction": float(np.mean((trans < t) & (rot < r))) if n else float("nan")}
            for t, r in thresholds]


def _label_flags(directory: Path) -> dict[str, str]:
    from ..io import read_json

    p = directory / "labels.json"
    if not p.is_file():
        return {}
    return {d["name"]: d.get("status", "given") for d in read_json(p).get("frames", [])}


def _label_quality(run: RunDir, kind: str, train: list[RunFrame]) -> dict | None:
    """label_quality of RUN/labels/KIND against ground truth, or None without labels / GT."""
    from ..formats.colmap import find_model, read_colmap_poses
    from .label import label_quality

    d = run.labels_dir(kind)
    if find_model(d) is None:
        return None
    poses = {n: c2w for n, (_, c2w) in read_colmap_poses(d).items()}
    gt = {f.name: f.gt_c2w for f in train if f.gt_c2w is not None}
    if not gt or any(n not in gt for n in poses):
        return None
    return label_quality(poses, gt, _label_flags(d), total=len(train))


# -- the evaluation ------------------------------------------------------------------------------


def _localizer(model: PoseModel, device, frames: list[RunFrame]):
    from ..pose.localize import Localizer
    from ..pose.models import load_model

    net, meta = load_model(model.path, device=device)
    meta = dict(meta)
    if frames and not meta.get("source_size"):
        meta["source_size"] = [frames[0].intrinsics.width, frames[0].intrinsics.height]
    return Localizer(net, meta, device)


def evaluate(run_path: str | Path, config: EvalConfig | None = None, log: Callable[[str], None] | None = None) -> dict:
    """Evaluate every (or the chosen) finished pose model of a run on its test split, write
    RUN/eval/ (see the module docstring) and return the metrics.json content."""
    import warnings

    import torch

    from ..geometry import split_coverage
    from ..io import atomic_directory, atomic_write_json, read_image, read_json
    from ..pose.data import load_labels
    from ..pose.localize import localization_note, write_hloc
    from ..device import pick_device

    cfg = config or EvalConfig()
    log = log or (lambda s: print(s, file=sys.stderr))
    t0 = time.perf_counter()
    run = RunDir(run_path)
    stages = check_stages(run, partial=cfg.partial)
    frames: list[RunFrame] = stages["frames"]
    train = [f for f in frames if f.split == "train"]
    test = [f for f in frames if f.split == "test"]
    train_by_name = {f.name: f for f in train}
    models: list[PoseModel] = stages["models"]
    if cfg.pose:
        chosen = [resolve_model(models, n) for n in cfg.pose]
        models = [m for m in models if any(m is c for c in chosen)]
    main = pick_main(models, cfg.main)
    models = [main] + [m for m in models if m is not main]
    stems = [m.file_stem() for m in models]
    if len(set(stems)) < len(stems):  # e.g. RUN/baseline and RUN/pose/baseline: use full paths
        stems = [re.sub(r"[^A-Za-z0-9._-]+", "_", m.name) for m in models]
    stem_of = {m.name: st for m, st in zip(models, stems)}
    if not test:
        raise WsclocError(f"{run.frames_json}: the run has no test frames; nothing to evaluate")
    device = pick_device(cfg.device)
    gt_train = bool(train) and all(f.gt_c2w is not None for f in train)
    test_gt = [f for f in test if f.gt_c2w is not None]
    notes: list[str] = []
    if not gt_train or not test_gt:
        notes.append("The dataset has no ground-truth poses" + ("" if not gt_train and not test_gt else
                     " for the training frames" if not gt_train else " for the test frames")
                     + ": no pose errors, thresholds or label quality; predictions are in the label frame.")
    elif len(test_gt) < len(test):
        notes.append(f"{len(test) - len(test_gt)} of {len(test)} test frames have no ground truth: "
                     f"errors are over the other {len(test_gt)}.")
    for u in stages["unfinished"]:
        notes.append(f"{u}: pose training was interrupted (checkpoint, no model.json); not evaluated. "
                     f"Resume it with `wscloc pose {run.path}`.")
    if not stages["nerf"]:
        notes.append(f"No trained radiance field (stage nerf): no refined labels, test-view PSNR or renders; "
                     f"run `wscloc nerf {run.path}`.")

    metrics: dict = {
        "run": str(run.path.resolve()),
        "data": read_json(run.run_json).get("data"),
        "units": "ground-truth units (metres for 7-Scenes, Cambridge and the built-in scene); rotations in degrees",
        "protocol": "each model's predictions are mapped to ground truth by ONE Sim(3): Umeyama on the camera "
                    "centres of the labels it was trained on (its training frames) vs their ground truth; test "
                    "predictions never enter the alignment",
        "test_frames": len(test), "test_frames_with_gt": len(test_gt), "train_frames": len(train),
        "ground_truth": gt_train and bool(test_gt), "thresholds": [list(t) for t in cfg.thresholds],
        "main": main.name, "models": {}, "labels": {}, "psnr": None, "test_psnr": None, "notes": notes,
        "device": str(device),
        # how far the test views are from the kept training frames (ground truth): what an
        # absolute pose regressor, which interpolates its training poses, can reach
        "test_coverage": split_coverage(np.stack([f.gt_c2w for f in test_gt]), np.stack([f.gt_c2w for f in train]))
        if gt_train and test_gt else None,
    }

    # -- label quality -------------------------------------------------------------------
    quality = {}
    for kind in ("initial", "refined"):
        q = _label_quality(run, kind, train) if gt_train else None
        quality[kind] = q
        if q is not None:
            metrics["labels"][kind] = {k: q[k] for k in ("frames", "labelled", "registered", "interpolated", "given")
                                       if k in q}
            metrics["labels"][kind].update({"errors": _summary_names(q.get("errors")),
                                            "errors_registered": _summary_names(q.get("errors_registered")),
                                            "alignment": q.get("alignment"), "note": q.get("note")})
    init_cfg = run.labels_dir("initial") / "config.json"
    metrics["labels"]["init"] = read_json(init_cfg).get("init") if init_cfg.is_file() else None

    # -- pose models on the test split ---------------------------------------------------
    label_sets: dict[str, dict[str, np.ndarray]] = {}
    predictions: dict[str, np.ndarray] = {}  # model name -> (M, 4, 4) label frame, test order
    aligned_pred: dict[str, np.ndarray] = {}
    test_paths = [run.image_path(f) for f in test]
    for m in models:
        if m.labels not in label_sets:
            label_sets[m.labels] = load_labels(run, m.labels)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            loc = _localizer(m, device, train).localize(test_paths, batch_size=cfg.batch_size)
        for w in caught:
            log(f"eval: {m.name}: {w.message}")
        predictions[m.name] = loc.c2w
        entry = {**m.summary(), "predictions": "predictions.txt" if m is main else f"predictions_{stem_of[m.name]}.txt"}
        if gt_train and test_gt:
            interp = {n for n, st in _label_flags(run.labels_dir(m.labels)).items() if st == "interpolated"}
            s, R, t, fit = label_to_gt_sim3(m, label_sets[m.labels], train_by_name, interp)
            entry.update(_errors(loc.c2w, test, s, R, t, cfg.thresholds))
            entry["alignment"] = {"scale": s, "rotation": R.tolist(), "translation": t.tolist(), "fit_frames": len(fit),
                                  "from": f"Umeyama on the {m.labels} labels of {len(fit)} training frames"}
            from ..geometry import align_poses_sim3

            aligned_pred[m.name] = np.asarray(align_poses_sim3(loc.c2w, s, R, t))
        metrics["models"][m.name] = entry
        if "errors" in entry:
            e = entry["errors"]
            log(f"eval: {m.name} ({m.title()}): median {e['trans_median']:.4g} / {e['rot_median_deg']:.3g} deg, "
                f"mean {e['trans_mean']:.4g} / {e['rot_mean_deg']:.3g} deg on {e['count']} test frames")

    # -- the radiance field ----------------------------------------------------------------
    renderer = None
    if stages["nerf"]:
        from ..nerf.api import NerfRenderer

        renderer = NerfRenderer.load(run, device=str(device))
        metrics["psnr"] = _psnr(run, renderer, cfg, log)
        metrics["test_psnr"] = ((metrics["psnr"] or {}).get("test_views") or {}).get("psnr_mean")

    # -- write ----------------------------------------------------------------------------
    with atomic_directory(run.stage_dir("eval"), overwrite=True) as tmp:
        names = [f.name for f in test]
        for m in models:
            entry = metrics["models"][m.name]
            note = localization_note(m.meta, run)
            note["model_dir"] = m.name
            if "alignment" in entry:
                note["label_to_ground_truth_sim3"] = {k: entry["alignment"][k] for k in ("scale", "rotation", "translation")}
                note["label_to_ground_truth_from"] = entry["alignment"]["from"] + " (the evaluation's alignment)"
            write_hloc(tmp / entry["predictions"], names, predictions[m.name], note)
        if cfg.report:
            from .. import report as report_mod

            data = _report_data(run, metrics, models, train, test, quality, predictions, aligned_pred, label_sets,
                                renderer, cfg, read_image, log)
            metrics["report"] = report_mod.write_report(tmp, data)
        metrics["seconds"] = round(time.perf_counter() - t0, 2)
        atomic_write_json(tmp / "metrics.json", _jsonable(metrics))
    if device.type == "cuda":
        torch.cuda.empty_cache()
    log(f"eval: wrote {run.stage_dir('eval')}" + (f" (report: {run.stage_dir('eval') / 'report.html'})" if cfg.report else ""))
    return _jsonable(metrics)


def _errors(pred_c2w: np.ndarray, test: list[RunFrame], s, R, t, thresholds) -> dict:
    from ..geometry import align_poses_sim3, pose_errors, summarize_errors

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


def _psnr(run: RunDir, renderer, cfg: EvalConfig, log) -> dict | None:
    """Training / test-view PSNR: from RUN/nerf/metrics.json, else computed."""
    from ..io import read_json

    path = run.stage_dir("nerf") / "metrics.json"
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
        from ..nerf.stage import load_training_data, test_view_psnr, _read_test

        log("eval: the nerf stage left no test-view PSNR; rendering the test views")
        data = load_training_data(run, log=lambda m: None)
        test = test_view_psnr(renderer, data, cfg.max_psnr_views, 0, read=lambda v: _read_test(run, v))
        out["source"] = "computed by eval (wscloc.nerf.stage.test_view_psnr)"
    if test:
        out["test_views"] = {"psnr_mean": test.get("psnr_mean"), "views": len(test.get("views", [])),
                             "psnr": test.get("psnr"), "names": test.get("views"),
                             "psnr_optimised_mean": test.get("psnr_optimised_mean"),
                             "how": "test views rendered at their ground-truth poses mapped into the label frame by the "
                                    "training frames' Sim(3); appearance from the test image's histogram"}
    if "steps" in stored:
        out["nerf_steps"] = stored["steps"]
    return out or None


# -- report material (renders need the radiance field) ---------------------------------------------


def _spread(n: int, k: int) -> list[int]:
    if n <= 0 or k <= 0:
        return []
    return sorted(set(np.linspace(0, n - 1, min(k, n)).round().astype(int).tolist()))


def _render_size(intr, width: int):
    if intr.width <= width:
        return intr
    w = int(width)
    return intr.scaled(w, max(1, round(intr.height * w / intr.width)))


def _report_data(run, metrics, models, train, test, quality, predictions, aligned_pred, label_sets, renderer, cfg,
                 read_image, log):
    from ..geometry import align_poses_sim3, umeyama
    from ..report import Panel, RenderRow, ReportData

    main = models[0]
    gt_ok = metrics["ground_truth"]
    d = ReportData(metrics=metrics, frame="ground truth" if gt_ok else "label frame")
    # training camera positions
    seq_of = {f.name: f.sequence for f in train}
    order = sorted(train, key=lambda f: (f.sequence, f.time_index))
    if gt_ok:
        d.train_positions["ground truth"] = (np.stack([f.gt_c2w[:3, 3] for f in order]), [f.sequence for f in order])
    for kind in ("initial", "refined"):
        labels = label_sets.get(kind)
        if labels is None:
            try:
                from ..pose.data import load_labels

                labels = load_labels(run, kind)
            except WsclocError:
                continue
        names = [f.name for f in order if f.name in labels]
        P = np.stack([labels[n] for n in names])
        q = quality.get(kind)
        if gt_ok:
            if not q or "alignment" not in q:
                continue
            a = q["alignment"]
            P = np.asarray(align_poses_sim3(P, a["scale"], np.asarray(a["rotation"]), np.asarray(a["translation"])))
        d.train_positions[kind] = (P[:, :3, 3], [seq_of[n] for n in names])
    # test positions
    test_order = sorted(range(len(test)), key=lambda i: (test[i].sequence, test[i].time_index))
    has = [i for i in test_order if test[i].gt_c2w is not None]
    if gt_ok and has:
        d.test_gt = (np.stack([test[i].gt_c2w[:3, 3] for i in has]), [test[i].sequence for i in has])
        for m in models:
            if m.name in aligned_pred:
                d.test_predictions[m.title() + f" [{m.name}]"] = aligned_pred[m.name][has, :3, 3]
    else:
        for m in models:
            d.test_predictions[m.title() + f" [{m.name}]"] = predictions[m.name][test_order, :3, 3]
    d.model_titles = {m.name: m.title() for m in models}
    if renderer is None:
        return d

    # the ground-truth frame -> label frame Sim(3) of the radiance field's training frames (as
    # the nerf stage's test-view PSNR uses it): test poses to render, depth in metres
    t0 = time.perf_counter()
    train_by_name = {g.name: g for g in train}
    fit = [f for f in train if f.name in renderer.index and f.gt_c2w is not None]
    to_label = None
    if gt_ok and len(fit) >= 3:
        refined = np.stack([renderer.refined_c2w(f.name) for f in fit])
        try:
            to_label = umeyama(np.stack([f.gt_c2w[:3, 3] for f in fit]), refined[:, :3, 3], with_scale=True)
        except WsclocError:
            to_label = None
    depth_scale, depth_unit = (1.0 / float(to_label[0]), "m") if to_label is not None else (1.0, "label units")
    if cfg.render_frames > 0:
        # training frames at their refined labels, with their own codes
        names = [n for n in renderer.names if n in train_by_name]
        for i in _spread(len(names), cfg.render_frames):
            f = train_by_name[names[i]]
            K = _render_size(f.intrinsics, cfg.render_width)
            out = renderer.render(renderer.refined_c2w(f.name), K, renderer.codes_for_frame(f.name))
            d.render_rows.append(RenderRow(f"training frame {f.name}", [
                Panel("real frame", read_image(run.image_path(f))),
                Panel("WFT-NeRF at the refined label", out.rgb[0]),
                Panel(f"depth ({depth_unit})", out.depth[0] * depth_scale, "depth"),
            ]))
        # test frames: at the ground-truth pose mapped into the label frame, and at the prediction
        errs = {p["name"]: p for p in metrics["models"][main.name].get("per_frame", [])}
        for i in [test_order[k] for k in _spread(len(test_order), cfg.render_frames)]:
            f = test[i]
            K = _render_size(f.intrinsics, cfg.render_width)
            panels = [Panel("real test frame", read_image(run.image_path(f)))]
            P_pred = predictions[main.name][i]
            if to_label is not None and f.gt_c2w is not None:
                P_gt = np.asarray(align_poses_sim3(f.gt_c2w[None], *to_label))[0]
                codes = renderer.codes_from_histogram(f.histogram, like_frame=renderer.nearest_frame(P_gt))
                out = renderer.render(np.stack([P_gt, P_pred]), K, codes)
                e = errs.get(f.name)
                off = f"\n({e['translation']:.3g} m, {e['rotation_deg']:.3g}° off)" if e else ""
                panels += [Panel("WFT-NeRF at the\nground-truth pose", out.rgb[0]),
                           Panel(f"its depth ({depth_unit})", out.depth[0] * depth_scale, "depth"),
                           Panel(f"WFT-NeRF at the {main.title()}\nprediction{off}", out.rgb[1])]
            else:
                codes = renderer.codes_from_histogram(f.histogram, like_frame=renderer.nearest_frame(P_pred))
                out = renderer.render(P_pred, K, codes)
                panels += [Panel(f"WFT-NeRF at the\n{main.title()} prediction", out.rgb[0]),
                           Panel(f"its depth ({depth_unit})", out.depth[0] * depth_scale, "depth")]
            d.render_rows.append(RenderRow(f"test frame {f.name}", panels))
    # synthetic views
    if cfg.synthetic_views > 0:
        d.synthetic, d.synthetic_source = _synthetic_views(run, models, renderer, label_sets, train, metrics, cfg,
                                                           read_image)
    log(f"eval: report renders in {time.perf_counter() - t0:.1f} s")
    return d


def _synthetic_views(run, models, renderer, label_sets, train, metrics, cfg, read_image):
    """The cached random-view-synthesis views of the first model that has them, else views
    rendered at perturbed refined poses (the pose stage's perturbation, its default ranges)."""
    from ..geometry import pose_errors
    from ..io import read_json
    from ..pose.rvs import VIEWS_FILE, label_units_per_metre, sample_perturbations
    from ..pose.config import RVSConfig
    from ..report import SyntheticView

    train_by_name = {f.name: f for f in train}
    for m in models:
        rounds = sorted((m.path / "rvs").glob(f"round_*/{VIEWS_FILE}"))
        if not rounds:
            continue
        meta = read_json(rounds[-1])
        entries = meta.get("views") or []
        labels = label_sets.get(m.labels) or {}
        scale = (metrics["models"][m.name].get("alignment") or {}).get("scale")
        out = []
        for k in _spread(len(entries), cfg.synthetic_views):
            e = entries[k]
            src = train_by_name.get(e["source"])
            if src is None:
                continue
            view = read_image(rounds[-1].parent / e["image"])
            cap = ""
            if e["source"] in labels:
                tr, rot = pose_errors(np.asarray(e["c2w"]), labels[e["source"]])
                tr = float(tr) * scale if scale else float(tr)
                cap = f"moved {tr:.3g} {'m' if scale else 'label units'}, turned {float(rot):.3g}°"
            out.append(SyntheticView(e["source"], read_image(run.image_path(src)), view, cap))
        if out:
            return out, (f"Cached views of {m.name} (round {meta.get('round')}, rendered by the frozen WFT-NeRF with "
                         f"their source frame's time and appearance codes)")
    # none cached: render perturbations of a few refined training poses
    rv = RVSConfig()
    names = [n for n in renderer.names if n in train_by_name]
    refined = renderer.refined_c2w()
    P = np.stack([refined[renderer.index[n]] for n in names])
    gt = np.stack([train_by_name[n].gt_c2w for n in names]) if all(train_by_name[n].gt_c2w is not None for n in names) else None
    upm, _ = label_units_per_metre(P, gt, rv)
    pick = _spread(len(names), cfg.synthetic_views)
    views, src = sample_perturbations(P[pick], 1, rv.translation_m * upm, rv.rotation_deg,
                                      np.random.default_rng(cfg.seed))
    out = []
    for v, j in zip(views, src):
        n = names[pick[j]]
        f = train_by_name[n]
        K = _render_size(f.intrinsics, cfg.render_width)
        img = renderer.render(v, K, renderer.codes_for_frame(n)).rgb[0]
        tr, rot = pose_errors(v, P[pick[j]])
        out.append(SyntheticView(n, read_image(run.image_path(f)), img,
                                 f"moved {float(tr) / upm:.3g} m, turned {float(rot):.3g}°"))
    return out, (f"No cached views: rendered now at perturbed refined poses (uniform per axis, +-{rv.translation_m:g} m, "
                 f"+-{rv.rotation_deg:g} deg) with the source frame's codes")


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
        lines.append(f"test split ({metrics.get('test_frames_with_gt', 0)} of {metrics.get('test_frames')} frames with "
                     f"ground truth; translation in ground-truth units):")
        for r in [head, *rows]:
            lines.append("  " + "  ".join(str(c).ljust(w) for c, w in zip(r, widths)))
    cov = metrics.get("test_coverage")
    if cov:
        lines.append(f"test views to the nearest kept frame (median): {cov['nearest_m']:.3g} / {cov['nearest_deg']:.3g} deg; "
                     f"best kept pose as the answer: {cov['retrieval_m']:.3g} / {cov['retrieval_deg']:.3g} deg")
    p = metrics.get("psnr") or {}
    if p.get("test_views", {}).get("psnr_mean") is not None:
        lines.append(f"test-view PSNR of WFT-NeRF: {p['test_views']['psnr_mean']:.2f} dB on {p['test_views']['views']} views")
    for n in metrics.get("notes", []):
        lines.append(f"note: {n}")
    if metrics.get("report"):
        lines.append(f"report: {Path(metrics['run']) / 'eval' / metrics['report']['html']}")
    return "\n".join(lines)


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


def _command(args) -> int:
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    extra = {} if args.thresholds is None else {"thresholds": parse_thresholds(args.thresholds)}
    cfg = EvalConfig(pose=args.pose, main=args.main, device=args.device, batch_size=args.batch_size, **extra,
                     partial=args.partial, report=not args.no_report, render_frames=args.render_frames,
                     synthetic_views=args.synthetic_views, render_width=args.render_width)
    metrics = evaluate(args.run, cfg)
    print(format_summary(metrics))
    return 0


def register(sub) -> None:
    p = sub.add_parser(
        "eval", description="Evaluate the run on its full test split: for every finished pose model under RUN (RUN/pose/, "
                    "RUN/pose-baseline/, RUN/pose/NAME/ ...) the median / mean translation and rotation errors and the "
                    "fraction of frames under the usual thresholds, after mapping its label frame to ground truth with "
                    "the Sim(3) of its TRAINING labels (never the test predictions); the quality of the initial and "
                    "refined labels; WFT-NeRF's test-view PSNR.  Writes RUN/eval/metrics.json, predictions.txt (hloc "
                    "format, the WSCLoc model; predictions_NAME.txt for the others), report.md and a self-contained "
                    "report.html.")
    p.add_argument("run", metavar="RUN", help="run directory with finished label, nerf and pose stages")
    p.add_argument("--pose", action="append", metavar="NAME",
                   help="evaluate only this pose model (its directory relative to RUN, e.g. pose or pose-baseline; "
                        "repeatable; default: every finished one)")
    p.add_argument("--main", metavar="NAME", help="the model written to predictions.txt (default: the WSCLoc one)")
    p.add_argument("--partial", action="store_true",
                   help="evaluate a run without a trained radiance field (no refined labels, PSNR or renders)")
    p.add_argument("--no-report", action="store_true", help="metrics and predictions only (no plots, no renders)")
    p.add_argument("--render-frames", type=int, default=3, metavar="N",
                   help="training and test frames (each) rendered in the report (default %(default)s; 0: none)")
    p.add_argument("--synthetic-views", type=int, default=4, metavar="N",
                   help="synthetic views shown in the report (default %(default)s; 0: none)")
    p.add_argument("--render-width", type=int, default=160, metavar="PX",
                   help="report renders at most this wide (default %(default)s)")
    p.add_argument("--thresholds", default=None, metavar="T/R,...",
                   help="accuracy thresholds, translation (ground-truth units) / degrees, comma-separated "
                        "(default: " + ",".join(f"{t:g}/{r:g}" for t, r in DEFAULT_THRESHOLDS) + ")")
    p.add_argument("--batch-size", type=int, default=32, help="regressor inference batch (default %(default)s)")
    p.add_argument("--device", default=None, help="torch device (default: cuda when available, else cpu)")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = torch's default)")
    p.set_defaults(func=_command)
