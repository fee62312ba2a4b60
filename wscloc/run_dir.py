"""The run directory: everything one run produced, with the configuration it ran with.

Layout (each stage owns its folder, writes it atomically and its marker file last; every
file is described in docs/RUN_DIR.md)::

    RUN/run.json                     format version, wscloc version, the dataset it came from and
                                     its fingerprint (`dataset_fingerprint`)
    RUN/prepare/                     config.json, summary.json, frames.json (see RunFrame),
                                     images/NAME.png, features.npz, matches.npz
    RUN/labels/initial/, refined/    COLMAP text model of the labels, labels.json, quality.json
    RUN/nerf/                        config.json, checkpoints/, metrics.json, history.json
    RUN/pose/NAME/                   one pose model: config.json, model.safetensors, model.json
    RUN/eval/                        metrics.json, predictions*.txt, report.md, report.html
    RUN/reference/dense/             a dense-SfM reference, on request (`wscloc eval --reference dense`)

A run made by a different format version is refused with a clear message rather than
misread.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import __version__
from .errors import WsclocError
from .geometry.camera import Intrinsics
from .io import atomic_write_json, read_json

RUN_FORMAT_VERSION = 1

# The file names of the run directory, in one place.  A stage writes its files into a
# temporary folder that is renamed into place, so it joins these names to that folder.
RUN_JSON = "run.json"
CONFIG_JSON = "config.json"  # each stage's (and each pose model's) configuration
SUMMARY_JSON = "summary.json"
FRAMES_JSON = "frames.json"
LABELS_JSON = "labels.json"  # per-frame label status: the one record every stage reads
QUALITY_JSON = "quality.json"
METRICS_JSON = "metrics.json"
HISTORY_JSON = "history.json"
MODEL_JSON = "model.json"  # a pose model's metadata, written last: the model is finished
LABEL_KINDS = ("initial", "refined")


def dataset_fingerprint(path: str | Path) -> dict:
    """What identifies a dataset without reading it: its files (relative paths, hidden ones
    left out) and their sizes, as a count, a total and a SHA-1 over the sorted list.  A file
    (a video, a transforms.json) is its own one-file list; for transforms.json the images
    beside it are listed too."""
    path = Path(path)
    root = path.parent if path.is_file() and path.suffix.lower() == ".json" else path
    if root.is_file():
        entries = [(root.name, root.stat().st_size)]
    else:
        entries = sorted((p.relative_to(root).as_posix(), p.stat().st_size) for p in root.rglob("*")
                         if p.is_file() and not any(q.startswith(".") for q in p.relative_to(root).parts))
    digest = hashlib.sha1("".join(f"{name}\t{size}\n" for name, size in entries).encode()).hexdigest()
    return {"files": len(entries), "bytes": int(sum(size for _, size in entries)), "sha1": digest}


@dataclass
class RunFrame:
    """One frame as the later stages see it (images already at the working resolution)."""

    name: str  # the dataset's frame name
    image: str  # path relative to RUN/prepare/images
    sequence: str
    time_index: int
    split: str
    intrinsics: Intrinsics
    histogram: list[int]  # 10-bin luminance histogram, integer percentages
    gt_c2w: np.ndarray | None = None
    input_c2w: np.ndarray | None = None

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "image": self.image,
            "sequence": self.sequence,
            "time_index": int(self.time_index),
            "split": self.split,
            "intrinsics": self.intrinsics.to_dict(),
            "histogram": [int(x) for x in self.histogram],
            "gt_c2w": None if self.gt_c2w is None else np.asarray(self.gt_c2w).tolist(),
            "input_c2w": None if self.input_c2w is None else np.asarray(self.input_c2w).tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "RunFrame":
        def mat(v):
            return None if v is None else np.asarray(v, dtype=np.float64).reshape(4, 4)

        return cls(
            name=d["name"], image=d["image"], sequence=d["sequence"], time_index=int(d["time_index"]),
            split=d["split"], intrinsics=Intrinsics.from_dict(d["intrinsics"]),
            histogram=[int(x) for x in d["histogram"]], gt_c2w=mat(d.get("gt_c2w")),
            input_c2w=mat(d.get("input_c2w")),
        )


class RunDir:
    """Paths and metadata of one run directory."""

    def __init__(self, path: str | Path):
        self.path = Path(path)

    # -- layout -------------------------------------------------------------------------
    @property
    def run_json(self) -> Path:
        return self.path / RUN_JSON

    @property
    def prepare_dir(self) -> Path:
        return self.path / "prepare"

    @property
    def images_dir(self) -> Path:
        return self.prepare_dir / "images"

    @property
    def frames_json(self) -> Path:
        return self.prepare_dir / FRAMES_JSON

    @property
    def features_npz(self) -> Path:
        return self.prepare_dir / "features.npz"

    @property
    def matches_npz(self) -> Path:
        return self.prepare_dir / "matches.npz"

    @property
    def prepare_config_json(self) -> Path:
        return self.prepare_dir / CONFIG_JSON

    @property
    def prepare_summary_json(self) -> Path:
        return self.prepare_dir / SUMMARY_JSON

    def labels_dir(self, kind: str) -> Path:
        if kind not in LABEL_KINDS:
            raise ValueError(f"label kind must be 'initial' or 'refined', got {kind!r}")
        return self.path / "labels" / kind

    def labels_json(self, kind: str) -> Path:
        """Per-frame label status (the record every reader uses), written last by its stage."""
        return self.labels_dir(kind) / LABELS_JSON

    def stage_dir(self, stage: str) -> Path:
        return self.path / stage

    @property
    def nerf_dir(self) -> Path:
        return self.path / "nerf"

    @property
    def nerf_config_json(self) -> Path:
        return self.nerf_dir / CONFIG_JSON

    @property
    def nerf_metrics_json(self) -> Path:
        return self.nerf_dir / METRICS_JSON

    @property
    def nerf_history_json(self) -> Path:
        return self.nerf_dir / HISTORY_JSON

    def labels_config_json(self, kind: str) -> Path:
        return self.labels_dir(kind) / CONFIG_JSON

    def pose_dir(self, name: str | None = None) -> Path:
        """RUN/pose/ for the default pose model, RUN/pose/NAME/ for a named one (`wscloc run`
        trains 'baseline' and 'wscloc' side by side)."""
        if name is None:
            return self.stage_dir("pose")
        if not name or "/" in name or name.startswith("."):
            raise WsclocError(f"pose model name must be a plain folder name, got {name!r}")
        return self.stage_dir("pose") / name

    @property
    def eval_dir(self) -> Path:
        return self.path / "eval"

    @property
    def refine_dir(self) -> Path:
        """RUN/refine/: what test-time refinement fits once per pose model (its calibration)."""
        return self.path / "refine"

    def reference_dir(self, kind: str) -> Path:
        """RUN/reference/KIND/: a reference model eval builds on request (`wscloc.dense_reference`)."""
        return self.path / "reference" / kind

    def finished(self, stage: str, name: str | None = None) -> bool:
        """Whether ``stage`` has finished: each stage writes its outputs atomically and this
        file last (``name``: the pose model's folder name)."""
        marker = {
            "prepare": lambda: self.frames_json,
            "label": lambda: self.labels_json("initial"),
            "nerf": lambda: self.labels_json("refined"),
            "pose": lambda: self.pose_dir(name) / MODEL_JSON,
            "eval": lambda: self.eval_dir / METRICS_JSON,
        }
        if stage not in marker:
            raise ValueError(f"unknown stage {stage!r}; stages: {', '.join(marker)}")
        return marker[stage]().is_file()

    # -- metadata ------------------------------------------------------------------------
    @staticmethod
    def write_run_json(directory: Path, data: str, fingerprint: dict | None = None) -> None:
        meta = {"format_version": RUN_FORMAT_VERSION, "wscloc_version": __version__, "data": str(data)}
        if fingerprint is not None:
            meta["data_fingerprint"] = fingerprint
        atomic_write_json(Path(directory) / RUN_JSON, meta)

    def check_same_data(self, data: str | Path) -> None:
        """Refuse to continue this run on another dataset than the one it was prepared from
        (its path and fingerprint in run.json), naming both and suggesting a new RUN."""
        meta = self.check()
        old, new = meta.get("data"), str(Path(data).resolve())
        had = meta.get("data_fingerprint")
        same = dataset_fingerprint(data) == had if had is not None else old == new
        if not same:
            what = "" if old != new else " (its files changed since)"
            raise WsclocError(
                f"{self.path} was prepared from {old}{what}, not from {new}: a run holds one dataset. Choose a "
                f"new RUN for this dataset (e.g. `wscloc run {data} {Path(new).stem or 'data'}-run`), or remove "
                f"{self.path}"
            )

    def intrinsics_guessed(self) -> bool:
        """Whether `prepare` guessed the frames' intrinsics (no calibration, EXIF or given focal)."""
        path = self.prepare_summary_json
        return path.is_file() and bool(read_json(path).get("intrinsics_guessed", False))

    def check(self) -> dict:
        """Validate that this is a run directory of our format version; return run.json."""
        if not self.path.is_dir():
            raise WsclocError(f"{self.path}: run directory not found (create it with `wscloc prepare DATA RUN`)")
        if not self.run_json.is_file():
            raise WsclocError(f"{self.path}: not a wscloc run directory (no run.json; create it with `wscloc prepare`)")
        meta = read_json(self.run_json)
        version = meta.get("format_version") if isinstance(meta, dict) else None
        if version != RUN_FORMAT_VERSION:
            raise WsclocError(
                f"{self.run_json}: run format version {version!r}, this wscloc ({__version__}) reads version "
                f"{RUN_FORMAT_VERSION}; rerun `wscloc prepare` into a new run directory"
            )
        return meta

    def frames(self, split: str | None = None) -> list[RunFrame]:
        self.check()
        if not self.frames_json.is_file():
            raise WsclocError(f"{self.path}: stage 'prepare' has not finished (no {self.frames_json.name}); run `wscloc prepare`")
        frames = [RunFrame.from_dict(d) for d in read_json(self.frames_json)["frames"]]
        return [f for f in frames if split is None or f.split == split]

    def image_path(self, frame: RunFrame) -> Path:
        return self.images_dir / frame.image
