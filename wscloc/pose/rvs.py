"""TE-based random view synthesis (paper section III-B; DFNet's RVS with time codes).

Around each kept training pose, draw perturbed poses and render them with the frozen
radiance field using the *source frame's* time code and appearance code; each rendered view
and its pose is an extra training pair.

Perturbation (DFNet): uniform per axis.  Translation: the camera centre moves by
(dx, dy, dz), each uniform in [-T, T] in world axes; rotation: R' = R Rz(c) Ry(b) Rx(a) with
a, b, c uniform in [-theta, theta] about the camera's own axes (the centre stays).  Defaults
T = 0.2 m, theta = 10 deg (7-Scenes setting).

Metres to label units: labels from SfM have an arbitrary scale, so T is converted with the
label frame's scale, in this order of preference:

1. ``units_per_metre`` given in the configuration;
2. the Sim(3) between labels and ground truth, when the kept frames have ground truth
   (benchmarks, synthetic scenes): units per metre = 1 / s of the Umeyama alignment of the
   label camera centres to the ground-truth centres (the same alignment evaluation uses,
   from training frames only; only its scale is used here);
3. otherwise a scene-extent heuristic: the RMS distance of the training camera centres from
   their mean is taken to be ``assumed_spread_m`` metres (2 m by default: a handheld
   walk-through of a room).  The log says which one was used.

Amount: ``views_per_frame`` per kept frame; by default the run's subsampling factor
``every`` (x5 at every 5th frame = 20 %, x10 at every 10th = 10 %, x1 when dense), so every
setting trains on about as many images as the dense one.  The set is redrawn every
``refresh_epochs`` epochs (DFNet: 20); round r always draws from seed (seed, r), so an
interrupted run that resumes gets the same views.  Each round is cached on disk at
RUN/pose/rvs/round_XXXX/ (PNG images + views.json with the exact poses), written atomically;
older rounds are removed when a new one is made.

Each view is rendered once per run: every rendered view also goes into the run's view store
(``RUN/pose/rvs-views/FIELD/KEY.png``, FIELD naming the radiance field's checkpoint, KEY
hashing the view's pose, camera and source frame), written as soon as its batch is rendered.
A round takes from the store every view it holds and renders only the others, so pose models
of one run whose views have the same poses (another regressor, another training setting, a
rerun) share them, and a render interrupted midway resumes where it stopped.  The store keeps
the views of the latest field only.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from tqdm import tqdm

from .. import threads
from ..errors import WsclocError
from ..geometry import axis_angle_to_matrix, umeyama
from ..geometry.camera import Intrinsics
from ..io import atomic_directory, atomic_write_json, read_image, read_json, write_image
from .config import RVSConfig
from .renderer import Renderer

VIEWS_FILE = "views.json"
STORE_DIR = "rvs-views"  # RUN/pose/STORE_DIR: the run's rendered views, shared by its pose models


def default_views_per_frame(every: int) -> int:
    """x5 at 20 %, x10 at 10 %: as many synthetic views per kept frame as frames were skipped
    per kept one, plus the kept one itself (= every); 1 when dense."""
    return max(1, int(every))


def label_units_per_metre(
    label_c2w: np.ndarray, gt_c2w: np.ndarray | None, config: RVSConfig
) -> tuple[float, str]:
    """Label units per metre and where the number came from (see the module docstring).

    label_c2w: (N, 4, 4) labels of the kept training frames; gt_c2w: (N, 4, 4) their ground
    truth or None."""
    if config.units_per_metre is not None:
        if not config.units_per_metre > 0:
            raise WsclocError(f"units per metre must be > 0, got {config.units_per_metre}")
        return float(config.units_per_metre), "configuration"
    centres = np.asarray(label_c2w)[:, :3, 3]
    if gt_c2w is not None and len(centres) >= 3:
        try:
            s, _, _ = umeyama(centres, np.asarray(gt_c2w)[:, :3, 3], with_scale=True)
        except WsclocError:  # degenerate (collinear) camera centres: no reliable scale
            s = float("nan")
        if np.isfinite(s) and s > 0:
            return 1.0 / float(s), "Sim(3) of the labels to ground truth (training frames)"
    spread = float(np.sqrt(np.mean(np.sum((centres - centres.mean(0)) ** 2, -1)))) if len(centres) > 1 else 0.0
    if spread <= 0:
        return 1.0, "no scale information (one camera position); 1 label unit = 1 m assumed"
    return spread / config.assumed_spread_m, f"extent heuristic (camera RMS spread = {config.assumed_spread_m:g} m)"


def axis_rotations(angles: np.ndarray) -> np.ndarray:
    """Per-axis angles (N, 3) (a, b, c) in radians -> Rz(c) Ry(b) Rx(a), (N, 3, 3)."""
    eye = np.eye(3)
    Rx = axis_angle_to_matrix(angles[:, 0:1] * eye[0])
    Ry = axis_angle_to_matrix(angles[:, 1:2] * eye[1])
    Rz = axis_angle_to_matrix(angles[:, 2:3] * eye[2])
    return Rz @ Ry @ Rx


def sample_perturbations(
    c2w: np.ndarray, count: int, translation: float, rotation_deg: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """``count`` perturbed poses around each pose of c2w (N, 4, 4).

    translation: per-axis range in label units; rotation_deg: per-axis range in degrees.
    Returns (poses (N * count, 4, 4) float64, source index (N * count,)), grouped by source."""
    c2w = np.asarray(c2w, dtype=np.float64)
    n = len(c2w)
    source = np.repeat(np.arange(n), count)
    dt = rng.uniform(-translation, translation, size=(n * count, 3))
    angles = np.deg2rad(rng.uniform(-rotation_deg, rotation_deg, size=(n * count, 3)))
    out = np.array(c2w[source])
    out[:, :3, :3] = out[:, :3, :3] @ axis_rotations(angles)
    out[:, :3, 3] += dt
    return out, source


@dataclass
class SyntheticViews:
    images: np.ndarray  # (N, H, W, 3) uint8
    c2w: np.ndarray  # (N, 4, 4) float64, label frame
    sources: list[str]  # source frame name per view
    round: int

    def __len__(self) -> int:
        return len(self.sources)


def _to_uint8(rgb: torch.Tensor) -> np.ndarray:
    return (rgb.detach().float().clamp(0, 1) * 255 + 0.5).to(torch.uint8).cpu().numpy()


class ViewSynthesizer:
    """Makes (or loads from the cache) the synthetic views of each refresh round.

    frames: names of the kept training frames used as sources; c2w: (N, 4, 4) their labels;
    intrinsics: per frame, at the regressor's input resolution (views are rendered at it)."""

    def __init__(
        self,
        renderer: Renderer,
        frames: Sequence[str],
        c2w: np.ndarray,
        intrinsics: Sequence[Intrinsics],
        config: RVSConfig,
        views_per_frame: int,
        units_per_metre: float,
        cache_dir: str | Path,
        identity: str = "",
        store_dir: str | Path | None = None,
    ):
        if len(frames) != len(c2w) or len(frames) != len(intrinsics):
            raise ValueError("frames, c2w and intrinsics must have the same length")
        self.renderer = renderer
        self.frames = list(frames)
        self.c2w = np.asarray(c2w, dtype=np.float64)
        self.intrinsics = list(intrinsics)
        self.config = config
        self.views_per_frame = int(views_per_frame)
        self.translation = config.translation_m * units_per_metre
        self.cache_dir = Path(cache_dir)
        payload = {
            "config": asdict(self.config), "views_per_frame": self.views_per_frame, "translation": self.translation,
            "frames": self.frames, "c2w": np.round(self.c2w, 9).tolist(),
            "intrinsics": [k.to_dict() for k in self.intrinsics], "renderer": identity,
        }
        self.fingerprint = hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]
        field_key = hashlib.sha256(identity.encode()).hexdigest()[:16]
        # without an identity the field cannot be told from another one: no sharing then
        self.store = Path(store_dir) / field_key if store_dir is not None and identity else None
        self.rendered = 0  # views rendered by this synthesizer (the others came from a cache)

    def round_of_epoch(self, epoch: int) -> int:
        return int(epoch) // self.config.refresh_epochs

    def round_dir(self, r: int) -> Path:
        return self.cache_dir / f"round_{r:04d}"

    def poses(self, r: int) -> tuple[np.ndarray, np.ndarray]:
        """The poses of round r (deterministic in (seed, r)): ((N, 4, 4), source index (N,))."""
        rng = np.random.default_rng([self.config.seed, r])
        return sample_perturbations(self.c2w, self.views_per_frame, self.translation, self.config.rotation_deg, rng)

    def views(self, r: int, progress: bool = False) -> SyntheticViews:
        """Synthetic views of round r, from the cache when it holds this exact set."""
        cached = self.load(r)
        if cached is not None:
            return cached
        views = self.render(r, progress=progress)
        self.save(views)
        for old in self.cache_dir.glob("round_*"):
            if old.is_dir() and old.name != self.round_dir(r).name:
                shutil.rmtree(old, ignore_errors=True)
        return views

    def view_key(self, c2w: np.ndarray, source: int) -> str:
        """What determines one view's image, besides the field: its pose, camera and codes."""
        payload = {"c2w": np.round(c2w, 9).tolist(), "intrinsics": self.intrinsics[source].to_dict(),
                   "frame": self.frames[source]}
        return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:32]

    def _stored(self, key: str) -> np.ndarray | None:
        path = self.store / f"{key}.png" if self.store is not None else None
        if path is None or not path.is_file():
            return None
        try:
            return read_image(path)
        except WsclocError:
            return None  # a damaged view is rendered again

    def _store(self, key: str, image: np.ndarray) -> None:
        if self.store is None:
            return
        if not self.store.is_dir():  # a new field: the views of the others are stale
            for other in self.store.parent.glob("*"):
                if other.is_dir():
                    shutil.rmtree(other, ignore_errors=True)
        write_image(self.store / f"{key}.png", image)

    @torch.no_grad()
    def render(self, r: int, progress: bool = False) -> SyntheticViews:
        """The views of round r: those in the run's view store read from it, the others
        rendered (and stored as each batch is done)."""
        poses, source = self.poses(r)
        keys = [self.view_key(p, s) for p, s in zip(poses, source)]
        images: list[np.ndarray | None] = [self._stored(k) for k in keys]
        # batch consecutive views that share a camera model (one render_rgb call each)
        batches: list[list[int]] = []
        for i in (i for i, im in enumerate(images) if im is None):
            k = self.intrinsics[source[i]]
            if batches and len(batches[-1]) < self.config.render_batch and self.intrinsics[source[batches[-1][0]]] == k:
                batches[-1].append(i)
            else:
                batches.append([i])
        it = batches
        if progress and batches:

            it = tqdm(batches, desc=f"view synthesis (round {r})", unit="batch", leave=False)
        for b in it:
            threads.reclaim()  # the threads lent to a stage beside this one, once it ends
            K = self.intrinsics[source[b[0]]]
            rgb = self.renderer.render_rgb(torch.as_tensor(poses[b]), K, [self.frames[source[i]] for i in b])
            if tuple(rgb.shape) != (len(b), K.height, K.width, 3):
                raise RuntimeError(f"renderer returned {tuple(rgb.shape)}, expected {(len(b), K.height, K.width, 3)}")
            for i, im in zip(b, _to_uint8(rgb)):
                images[i] = im
                self._store(keys[i], im)
            self.rendered += len(b)
        return SyntheticViews(np.stack(images), poses, [self.frames[s] for s in source], r)

    def save(self, views: SyntheticViews) -> None:
        with atomic_directory(self.round_dir(views.round), overwrite=True) as tmp:
            entries = []
            for i, (im, pose, src) in enumerate(zip(views.images, views.c2w, views.sources)):
                name = f"{i:06d}.png"
                write_image(tmp / name, im)
                entries.append({"image": name, "source": src, "c2w": pose.tolist()})
            atomic_write_json(tmp / VIEWS_FILE, {"fingerprint": self.fingerprint, "round": views.round, "views": entries})

    def load(self, r: int) -> SyntheticViews | None:
        path = self.round_dir(r) / VIEWS_FILE
        if not path.is_file():
            return None
        try:
            meta = read_json(path)
        except WsclocError:
            return None  # a damaged cache is simply rebuilt
        if meta.get("fingerprint") != self.fingerprint or meta.get("round") != r:
            return None
        entries = meta["views"]
        images = np.stack([read_image(self.round_dir(r) / e["image"]) for e in entries]) if entries else None
        c2w = np.array([e["c2w"] for e in entries], dtype=np.float64).reshape(-1, 4, 4)
        if images is None:
            images = np.zeros((0, 1, 1, 3), np.uint8)
        return SyntheticViews(images, c2w, [e["source"] for e in entries], r)
