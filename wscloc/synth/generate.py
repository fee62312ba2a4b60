"""Write a synthetic dataset in the 7-Scenes layout.

::

    OUT/intrinsics.json               {"width", "height", "fx", "fy", "cx", "cy"}
    OUT/synth.json                    preset, seed, full configuration, per-frame capture log
    OUT/TrainSplit.txt, TestSplit.txt "sequenceN" lines
    OUT/seq-01/frame-000000.color.png RGB uint8
    OUT/seq-01/frame-000000.depth.png uint16 millimetres, 0 = invalid: sky, or past 65.535 m (nominal pose, no blur)
    OUT/seq-01/frame-000000.pose.txt  4x4 camera-to-world (OpenCV axes), 7-Scenes style text

The output directory is written atomically (a temporary directory renamed into place) and
the bytes depend only on the configuration: the same seed gives the same files.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .. import __version__, presets
from ..errors import WsclocError
from ..geometry.camera import Intrinsics
from ..io import atomic_directory, atomic_write_json, atomic_write_text, write_depth_png, write_image
from .degrade import Degradations, capture_frame, capture_schedule
from .object_scene import make_rings
from .scene import SynthScene, make_scene
from .street import make_walks
from .trajectories import PathStyle, Revisit, Trajectory, make_revisit, make_trajectory, path_stats

SYNTH_FORMAT_VERSION = 1
# 7-Scenes' Kinect colour camera: fx = fy = 585 at 640 x 480 (57.5 deg horizontal field of view).
SEVEN_SCENES_FOCAL_PER_WIDTH = 585.0 / 640.0


@dataclass(frozen=True)
class SynthConfig:
    """Everything that determines a synthetic dataset."""

    preset: str = "room"
    seed: int = 0
    width: int = 320
    height: int = 240
    focal: float | None = None  # pixels; None: 7-Scenes' field of view at this width
    sequences: int = 6
    frames: int = 80  # per sequence
    test_sequences: tuple[int, ...] = (3, 5)  # 1-based sequence numbers
    step_m: float = 0.04  # mean camera motion per frame
    degradations: Degradations = field(default_factory=Degradations.all_on)

    @property
    def intrinsics(self) -> Intrinsics:
        f = self.focal if self.focal is not None else SEVEN_SCENES_FOCAL_PER_WIDTH * self.width
        return Intrinsics(self.width, self.height, f, f, (self.width - 1) / 2, (self.height - 1) / 2)

    @property
    def train_sequences(self) -> tuple[int, ...]:
        return tuple(i for i in range(1, self.sequences + 1) if i not in self.test_sequences)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["test_sequences"] = list(self.test_sequences)
        d["degradations"] = self.degradations.to_dict()
        return d

    def with_overrides(self, overrides: dict, where: str = "configuration") -> "SynthConfig":
        """A copy with the keys of ``overrides`` (as in ``to_dict``) replaced, validated."""
        if not isinstance(overrides, dict):
            raise WsclocError(f"{where}: expected a JSON object, got {type(overrides).__name__}")
        known = {f.name for f in fields(self)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise WsclocError(f"{where}: unknown key(s) {unknown} (expected some of {sorted(known)})")
        cfg = self
        for k, v in overrides.items():
            if k == "degradations":
                if not isinstance(v, dict):
                    raise WsclocError(f"{where}.degradations: expected an object, got {v!r}")
                v = Degradations.from_dict({**cfg.degradations.to_dict(), **v}, f"{where}.degradations")
            elif k == "test_sequences":
                if not isinstance(v, (list, tuple)) or not all(isinstance(x, int) and not isinstance(x, bool) for x in v):
                    raise WsclocError(f"{where}.test_sequences: expected a list of sequence numbers, got {v!r}")
                v = tuple(int(x) for x in v)
            elif k == "preset":
                if v not in presets.names("scene"):
                    raise WsclocError(f"{where}.preset: expected one of {presets.names('scene')}, got {v!r}")
            elif k == "focal":
                if v is not None and (not isinstance(v, (int, float)) or isinstance(v, bool) or v <= 0):
                    raise WsclocError(f"{where}.focal: expected a positive number of pixels or null, got {v!r}")
                v = None if v is None else float(v)
            elif k == "step_m":
                if not isinstance(v, (int, float)) or isinstance(v, bool) or not 0 < v <= 0.5:
                    raise WsclocError(f"{where}.step_m: expected metres per frame in (0, 0.5], got {v!r}")
                v = float(v)
            else:  # seed, width, height, sequences, frames
                lowest = 0 if k == "seed" else (8 if k in ("width", "height") else (2 if k == "frames" else 1))
                if not isinstance(v, int) or isinstance(v, bool) or v < lowest:
                    raise WsclocError(f"{where}.{k}: expected an integer >= {lowest}, got {v!r}")
            cfg = replace(cfg, **{k: v})
        cfg.validate(where)
        return cfg

    def validate(self, where: str = "configuration") -> None:
        bad = [i for i in self.test_sequences if not 1 <= i <= self.sequences]
        if bad:
            raise WsclocError(f"{where}.test_sequences: {bad} not in 1..{self.sequences}")
        if len(set(self.test_sequences)) != len(self.test_sequences):
            raise WsclocError(f"{where}.test_sequences: {list(self.test_sequences)} lists a sequence twice")
        if not self.train_sequences:
            raise WsclocError(f"{where}: every sequence is a test sequence; leave at least one for training")
        if self.sequences > 99:
            raise WsclocError(f"{where}.sequences: at most 99 (seq-01 .. seq-99), got {self.sequences}")


def preset_config(preset: str, seed: int = 0) -> SynthConfig:
    """The synthetic dataset of preset ``preset`` (``wscloc.presets``, kind ``synth``)."""
    return SynthConfig().with_overrides({**presets.preset("synth", preset), "seed": int(seed)},
                                        where=f"synth preset {preset!r}")


def make_paths(scene: SynthScene, cfg: SynthConfig) -> list[Trajectory | Revisit]:
    """One camera path per sequence.  Training paths start at evenly spaced angles round the
    room so together they cover it.  Each test path revisits a stretch of a training path
    (training paths taken in turn, in an order drawn from the seed), some centimetres off and
    a few degrees turned, as 7-Scenes' test sequences go over the places the training
    sequences saw: a regressor is asked about the region it was trained on, not about views
    no training frame came near.  The street's walks and the object's rings are their own
    scenes' paths (``street.make_walks``, ``object_scene.make_rings``)."""
    if scene.layout == "street":
        return make_walks(scene, cfg)
    if scene.layout == "object":
        return make_rings(scene, cfg)
    rng = np.random.default_rng([cfg.seed, 0x7A7E])
    style = PathStyle(step_m=cfg.step_m)
    train = cfg.train_sequences
    offset = rng.uniform(-np.pi, np.pi)
    paths: list = []
    for i in range(1, cfg.sequences + 1):
        start = offset + 2 * np.pi * train.index(i) / len(train) if i in train else None
        # A test sequence's free path is still drawn (and dropped below) so that the training
        # paths, and so every training frame, stay those earlier versions made from the seed.
        paths.append(make_trajectory(scene, rng, cfg.frames, style, start_angle=start))
    revisit_rng = np.random.default_rng([cfg.seed, 0x7E57])
    bases = [train[k] for k in revisit_rng.permutation(len(train))]
    for n, i in enumerate(cfg.test_sequences):
        base = paths[bases[n % len(bases)] - 1]
        paths[i - 1] = make_revisit(scene, revisit_rng, base, cfg.frames, path_style=style)
    return paths


def format_pose(c2w: np.ndarray) -> str:
    """A 4x4 pose as 7-Scenes text: 4 lines of 4 tab-separated numbers."""
    return "".join("\t".join(f"{v: .12e}" for v in row) + "\n" for row in np.asarray(c2w, dtype=np.float64))


_WORKER_STATE: dict = {}


def _init_worker(scene, cfg, paths, schedules) -> None:
    _WORKER_STATE.update(scene=scene, cfg=cfg, paths=paths, schedules=schedules)


def _capture(task: tuple[int, int]):
    s, i = task
    st = _WORKER_STATE
    return capture_frame(st["scene"].at_time(s, i), st["cfg"].intrinsics, st["paths"][s], i, st["schedules"][s][i],
                         st["cfg"].degradations)


def default_workers(cfg: SynthConfig) -> int:
    """Processes to render with: up to 2 (the machines we target) for datasets big enough to
    repay starting them, 1 otherwise."""
    return min(2, os.cpu_count() or 1) if cfg.sequences * cfg.frames * cfg.width * cfg.height >= 64 * 320 * 240 else 1


def synthesize(out: str | os.PathLike, cfg: SynthConfig, *, overwrite: bool = False,
               progress: bool = True, workers: int | None = None) -> dict:
    """Render the dataset of ``cfg`` into ``out`` (7-Scenes layout, see the module doc).

    ``workers`` > 1 renders frames in that many processes (the output is identical);
    None: ``default_workers(cfg)``.  Returns the content of synth.json.
    """

    cfg.validate()
    workers = default_workers(cfg) if workers is None else int(workers)
    out = Path(out)
    if out.exists() and not overwrite and (not out.is_dir() or any(out.iterdir())):
        raise WsclocError(f"{out}: already exists and is not empty (choose another output or pass --overwrite)")
    scene = make_scene(cfg.preset, cfg.seed)
    paths = make_paths(scene, cfg)
    schedules = [
        capture_schedule(np.random.default_rng([cfg.seed, 0xCA9, s]), cfg.frames, cfg.degradations)
        for s in range(cfg.sequences)
    ]
    K = cfg.intrinsics
    tasks = [(s, i) for s in range(cfg.sequences) for i in range(cfg.frames)]
    meta = {
        "format": "wscloc-synth", "format_version": SYNTH_FORMAT_VERSION, "generator": f"wscloc {__version__}",
        "preset": cfg.preset, "seed": cfg.seed, "config": cfg.to_dict(),
        "intrinsics": {k: getattr(K, k) for k in ("width", "height", "fx", "fy", "cx", "cy")},
        "axes": "OpenCV camera (x right, y down, z forward); world z up, metres; poses camera-to-world",
        "scene": scene.to_dict(),
        "sequences": {},
    }
    with atomic_directory(out, overwrite=overwrite) as tmp:
        atomic_write_json(tmp / "intrinsics.json", meta["intrinsics"])
        train = cfg.train_sequences
        atomic_write_text(tmp / "TrainSplit.txt", "".join(f"sequence{i}\n" for i in train))
        atomic_write_text(tmp / "TestSplit.txt", "".join(f"sequence{i}\n" for i in cfg.test_sequences))
        for s in range(cfg.sequences):
            (tmp / f"seq-{s + 1:02d}").mkdir()

        bar = tqdm(total=len(tasks), desc=f"wscloc synth {cfg.preset}", unit="frame",
                   disable=None if progress else True, dynamic_ncols=True)
        poses = [[None] * cfg.frames for _ in range(cfg.sequences)]

        def store(task, result) -> None:
            s, i = task
            rgb, depth, c2w = result
            stem = tmp / f"seq-{s + 1:02d}" / f"frame-{i:06d}"
            write_image(f"{stem}.color.png", rgb)
            write_depth_png(f"{stem}.depth.png", depth)
            atomic_write_text(f"{stem}.pose.txt", format_pose(c2w))
            poses[s][i] = c2w
            bar.update(1)

        try:
            if workers > 1:

                ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
                with ctx.Pool(workers, _init_worker, (scene, cfg, paths, schedules)) as pool:
                    for task, result in zip(tasks, pool.imap(_capture, tasks, chunksize=4)):
                        store(task, result)
            else:
                _init_worker(scene, cfg, paths, schedules)
                for task in tasks:
                    store(task, _capture(task))
        finally:
            bar.close()
            _WORKER_STATE.clear()

        for s in range(cfg.sequences):
            meta["sequences"][f"seq-{s + 1:02d}"] = {
                "split": "test" if (s + 1) in cfg.test_sequences else "train",
                "frames": cfg.frames,
                "motion": path_stats(np.stack(poses[s])),
                "captures": [c.to_dict() for c in schedules[s]],
            }
        atomic_write_json(tmp / "synth.json", meta)
    return meta
