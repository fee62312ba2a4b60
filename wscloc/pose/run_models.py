"""The pose models of a run directory: finding them, naming them, choosing the main one.

A pose model is any directory RUN/X/ or RUN/X/Y/ that holds a finished model of the pose stage
(model.json + model.safetensors + config.json); its name is that path relative to RUN
("pose", "pose/baseline", "pose/wscloc" ...).  `wscloc eval` evaluates them all; `wscloc
localize` uses the *main* one unless told otherwise (`main_model`).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from ..errors import WsclocError
from ..io import read_json
from ..run_dir import CONFIG_JSON, METRICS_JSON, MODEL_JSON, RunDir

BACKBONE_TITLES = {"resnet18": "ResNet-18", "resnet34": "ResNet-34", "resnet50": "ResNet-50", "vgg16": "VGG-16",
                   "mobilenet_v2": "MobileNetV2", "mobilenet_v3_small": "MobileNetV3-Small"}

# directories of RUN that belong to other stages: never searched for pose models
_NOT_POSE = {"prepare", "labels", "nerf", "eval", "reference"}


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
        """The regressor's name; DFNet on another backbone than its VGG-16 says which, since it
        is not the paper's DFNet ("DFNet (ResNet-18)")."""
        m = self.meta.get("model", {})
        name = {"posenet": "PoseNet", "dfnet": "DFNet"}.get(m.get("name"), str(m.get("name", "?")))
        backbone = m.get("backbone")
        if m.get("name") == "dfnet" and backbone not in (None, "vgg16"):
            return f"{name} ({BACKBONE_TITLES.get(backbone, backbone)})"
        return name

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
            return f"WSCLoc ({a.replace(' (', ', ').rstrip(')')})" if " (" in a else f"WSCLoc ({a})"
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
            "backbone": m.get("backbone"), "weights": m.get("weights") or _weights_of_old_model(m), "labels": self.labels, "rvs": self.rvs, "interframe": self.interframe,
            "steps": self.config.get("steps"), "input_size": self.meta.get("input_size"),
            "train_frames": len(self.meta.get("train_frames") or []), "val_frames": len(self.meta.get("val_frames") or []),
            "synthetic_views": self.meta.get("synthetic_views"), "interframe_pairs": self.meta.get("interframe_pairs"),
            "train_seconds": self.meta.get("train_seconds"),
        }


def _weights_of_old_model(model: dict) -> str:
    """The initial weights of a model saved before model.json recorded them: a file, or none."""
    return f"file {model['pretrained']}" if model.get("pretrained") else "none"


def _is_pose_dir(d: Path) -> bool:
    return (d / MODEL_JSON).is_file() and (d / "model.safetensors").is_file() and (d / CONFIG_JSON).is_file()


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
    models, unfinished = [], []
    for d in _candidate_dirs(run):
        name = d.relative_to(run.path).as_posix()
        if _is_pose_dir(d):
            meta, cfg = read_json(d / MODEL_JSON), read_json(d / CONFIG_JSON)
            if not isinstance(meta, dict) or "model" not in meta:
                raise WsclocError(f"{d / 'model.json'}: not a wscloc pose model description (no 'model' entry)")
            if not isinstance(cfg, dict) or "labels" not in cfg:
                raise WsclocError(f"{d / 'config.json'}: not a wscloc pose configuration (no 'labels' entry)")
            models.append(PoseModel(name, d, cfg, meta))
        elif (d / "checkpoint.json").is_file() and (d / CONFIG_JSON).is_file():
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


def best_model(models: dict[str, dict]) -> str | None:
    """The model with the lowest median translation error on the test split (rotation breaks
    ties); None when no model has errors."""
    measured = [(v["errors"]["trans_median"], v["errors"]["rot_median_deg"], name)
                for name, v in models.items() if (v.get("errors") or {}).get("trans_median") is not None]
    return min(measured)[2] if measured else None


def main_model(run: RunDir, name: str | None = None) -> PoseModel:
    """The model `wscloc localize` uses: ``name`` when given (as `resolve_model` takes it), else
    the one the run's evaluation measured better (RUN/eval/metrics.json's "best"), else the
    WSCLoc one (`pick_main`).  An error lists the models there are."""
    models, unfinished = find_pose_models(run)
    if not models:
        extra = f" (interrupted: {', '.join(unfinished)}; resume with `wscloc pose {run.path}`)" if unfinished else ""
        raise WsclocError(f"{run.path}: no trained pose model (no finished RUN/pose/.../model.json){extra}; train "
                          f"one with `wscloc run` or `wscloc pose {run.path}`")
    if name is not None:
        return resolve_model(models, name, "--name")
    metrics = run.eval_dir / METRICS_JSON
    best = read_json(metrics).get("best") if metrics.is_file() else None
    for m in models:
        if m.name == best:
            return m
    return pick_main(models)
