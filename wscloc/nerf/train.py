"""The WFT-NeRF trainer: the field and the per-frame sim(3) corrections optimised jointly
with the NeRF-W loss; checkpoints, resume, divergence checks, TensorBoard, evaluation.

Use :class:`Trainer` with a :class:`TrainingData` (from a run directory with
:func:`load_training_data`, or built in memory by tests) and a :class:`NerfConfig`
(:func:`make_config` gives the presets ``paper``, ``small`` and ``tiny``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time as _time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ..device import pick_device
from ..errors import WsclocError
from ..geometry import hat
from ..geometry.camera import Intrinsics
from ..io import atomic_write_bytes
from .encodings import time_coordinates
from .model import WFTNeRF, build_model
from .poses import PoseCorrections
from .render import Rays, camera_rays, nerfw_loss, psnr
from .sampling import SceneNormalization, TrainingRays, compute_normalization

CHECKPOINT_FORMAT = "wscloc-nerf-checkpoint-1"


# -- configuration ------------------------------------------------------------------------------


@dataclass
class NerfConfig:
    """Everything that defines a WFT-NeRF training run (saved as RUN/nerf/config.json)."""

    preset: str = "small"
    backend: str = "mlp"  # "mlp" (paper-faithful) or a registered fast backend
    field_options: dict = field(default_factory=dict)  # backend constructor options
    # conditioning
    appearance_per_bin: int = 5  # 10 bins x 5 = 50-d appearance code (DFNet NeRF-H)
    transient_per_bin: int = 2  # 10 bins x 2 = 20-d transient code
    embedding_vocab: int = 1000
    time_encoding: str = "sinusoidal"  # sinusoidal | learned | none (ablation: none)
    time_freqs: int = 8
    transient: bool = True  # ablation: False = no transient head
    coarse_to_fine: bool = True  # ablation: False = full positional encoding from step 0
    c2f_start: float = 0.1  # BARF: alpha rises 0 -> L over progress 0.1 -> 0.5
    c2f_end: float = 0.5
    # rays and samples
    n_coarse: int = 64
    n_fine: int = 64
    rays_per_step: int = 1536
    frames_per_step: int = 0  # 0 = every training frame in every step
    keypoint_fraction: float = 0.5  # share of rays at matched SIFT keypoints
    uniform_rays: bool = False  # ablation: uniform rays only
    near: float | None = None  # normalised z-depth overrides (None = derived)
    far: float | None = None
    # optimisation
    steps: int = 2000
    lr_field: float = 1e-3  # paper: 1e-3
    lr_field_end: float = 1e-4
    # Pose rates decay 10x (BARF decays 100x over 2e5 steps; our runs are short).
    lr_rho: float = 1e-3  # translation part of sim(3), normalised units per step (Adam)
    lr_rho_end: float = 1e-4
    lr_phi: float = 1e-3  # rotation part, radians
    lr_phi_end: float = 1e-4
    lr_sigma: float = 3e-4  # log scale
    lr_sigma_end: float = 3e-5
    pose_start: float = 0.1  # progress at which pose updates begin (when coarse-to-fine starts)
    use_scale: bool = True  # ablation: False = SE(3) corrections only
    gauge: str = "mean"  # mean | first | prior | none (see wscloc.nerf.poses)
    prior_weight: float = 0.0
    correction_side: str = "left"  # P = Exp(xi) P0 (paper) | "right": P = P0 Exp(xi)
    beta_min: float = 0.1
    transient_weight: float = 0.01
    coarse_weight: float = 1.0
    # Beyond the paper (off by default): reprojection loss of the matched keypoint rays -- the
    # rendered depth at a keypoint, back-projected and projected into the matched frame, should
    # land on the match (Huber, pixels).  Constrains the sparse-view poses geometrically.
    match_weight: float = 0.01  # the paper preset sets 0 (ablation flag --no-match)
    match_huber_px: float = 2.0
    # Beyond the paper: the epipolar (Sampson) error of every verified match of prepare (adjacent
    # frames, other pairs, across sequences) under the current poses, in pixels (Huber).  It needs
    # no rendered depth, and it ties sequences together (room 10 %, noisy labels: frame-to-frame
    # rotation error 1.45 -> 0.5-1.0 deg).  It starts with the pose updates: from step 0 it moved
    # the translations before anything constrained their lengths (0.036 m vs 0.029 / 0.031 m for
    # two seeds at pose_start).  The paper preset sets 0 (ablation flag --no-epipolar).
    epipolar_weight: float = 0.05
    epipolar_huber_px: float = 1.0
    regularization_weight: float = 0.0  # weight of the field's own prior (grid backend: total variation)
    max_shift: float = 0.5  # limits on the corrections (normalised units / deg / log scale)
    max_rotation_deg: float = 30.0
    max_log_scale: float = 0.7
    seed: int = 0
    # evaluation and bookkeeping (not part of the training trajectory)
    log_every: int = 50
    checkpoint_every: int = 500
    eval_every: int = 0  # 0 = only at the end
    eval_max_frames: int = 8
    eval_width: int = 0  # PSNR evaluations render at most this wide (images area-downsampled; 0: full size)
    keep_checkpoints: int = 2
    test_pose_steps: int = 0  # test-time pose optimisation steps per test view (BARF)
    render_chunk: int = 4096
    device: str = "auto"

    # keys that may change between a checkpoint and its resume
    BOOKKEEPING = ("log_every", "checkpoint_every", "eval_every", "eval_max_frames", "eval_width", "keep_checkpoints",
                   "test_pose_steps", "render_chunk", "device")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "NerfConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise WsclocError(f"unknown NeRF configuration keys: {', '.join(unknown)}")
        return cls(**d)

    def trajectory_dict(self) -> dict:
        """The keys that determine the training trajectory (checked on resume)."""
        return {k: v for k, v in self.to_dict().items() if k not in self.BOOKKEEPING}


PRESETS: dict[str, dict] = {
    # DFNet NeRF-H scale: 8 x 128, skip at 4, xyz 10 / dir 4 frequencies, 64 + 64 samples,
    # 1536 rays per step from one image, 1e5 steps (GPU).
    "paper": dict(field_options=dict(depth=8, width=128, skip=4, xyz_freqs=10, dir_freqs=4),
                  n_coarse=64, n_fine=64, rays_per_step=1536, frames_per_step=1, steps=100_000, match_weight=0.0,
                  epipolar_weight=0.0,
                  checkpoint_every=5000, log_every=100, eval_every=10_000),
    # Trains on a CPU in minutes (tiny images); same structure, smaller everything.
    "small": dict(field_options=dict(depth=4, width=64, skip=2, xyz_freqs=8, dir_freqs=4, colour_width=32,
                                     transient_depth=2),
                  n_coarse=32, n_fine=32, rays_per_step=1024, frames_per_step=0, steps=2000),
    # The fast grid backend (wscloc.nerf.grid_field) at the "small" settings: 1000 steps of
    # 1024 rays, minutes on a 2-core CPU; what `wscloc run` uses.
    "fast": dict(backend="grid", field_options={}, n_coarse=32, n_fine=32, rays_per_step=1024, frames_per_step=0,
                 steps=1000, log_every=50, checkpoint_every=250, eval_max_frames=4, eval_width=160),
    # For tests: seconds.
    "tiny": dict(field_options=dict(depth=3, width=32, skip=0, xyz_freqs=6, dir_freqs=2, colour_width=16,
                                    transient_depth=1),
                 n_coarse=16, n_fine=16, rays_per_step=256, frames_per_step=0, steps=200, log_every=20,
                 lr_field=1e-2, lr_field_end=1e-3, lr_rho=3e-3, lr_rho_end=3e-4, lr_phi=3e-3, lr_phi_end=3e-4,
                 checkpoint_every=100, time_freqs=4, render_chunk=2048),
}


def make_config(preset: str = "small", **overrides) -> NerfConfig:
    """A preset with keyword overrides (``field_options`` entries merge into the preset's)."""
    if preset not in PRESETS:
        raise WsclocError(f"unknown NeRF preset {preset!r}; choose one of {', '.join(PRESETS)}")
    d = {k: (dict(v) if isinstance(v, dict) else v) for k, v in PRESETS[preset].items()}
    # the preset's field options belong to its backend: another backend starts from its defaults
    same_backend = overrides.get("backend", d.get("backend", "mlp")) == d.get("backend", "mlp")
    fo = dict(d.get("field_options", {})) if same_backend else {}
    fo.update(overrides.pop("field_options", {}) or {})
    d.update(overrides)
    d["field_options"] = fo
    d["preset"] = preset
    return NerfConfig.from_dict(d)


def render_any(field, rays, n_coarse, n_fine, **kw):
    """The renderer a field wants: occupancy-grid sampling when it has an occupancy grid
    (the fast backend), else hierarchical coarse / fine sampling."""
    if getattr(field, "occupancy", None) is not None:
        from .occupancy import render_rays_auto

        return render_rays_auto(field, rays, n_coarse, n_fine, **kw)
    from .render import render_rays

    return render_rays(field, rays, n_coarse, n_fine, **kw)


# -- training data --------------------------------------------------------------------------------


@dataclass
class TestView:
    name: str
    image: np.ndarray  # (H, W, 3) uint8
    intrinsics: Intrinsics
    gt_c2w: np.ndarray  # (4, 4)
    histogram: np.ndarray  # (10,)


@dataclass
class TrainingData:
    """What the trainer needs, in the label frame (world units of the initial labels)."""

    names: list[str]
    images: list[np.ndarray]  # (H, W, 3) uint8
    intrinsics: list[Intrinsics]
    init_c2w: np.ndarray  # (F, 4, 4) rigid c2w, initial labels
    histograms: np.ndarray  # (F, 10) int percentages
    sequences: list[str]
    time_indices: list[int]
    keypoints: list[np.ndarray] | None = None  # (Ni, 2) matched SIFT keypoints per frame
    partners: list | None = None  # per frame (frame index (Ni,), pixel (Ni, 2)) of each keypoint's match
    # every verified pair of prepare (adjacent or not): (i, j, pixels in i (M, 2), pixels in j (M, 2))
    match_pairs: list | None = None
    points: np.ndarray | None = None  # (M, 3) scene points for the normalisation
    points_source: str = ""
    gt_c2w: np.ndarray | None = None  # (F, 4, 4) ground truth (evaluation only)
    flags: dict = field(default_factory=dict)  # name -> label flags (passed to the refined labels)
    test: list[TestView] = field(default_factory=list)

    def not_interpolated(self) -> np.ndarray:
        """(F,) bool: frames whose initial label did not come from interpolation, the frames
        every Sim(3) to ground truth is fitted to."""
        return np.array([self.flags.get(n, "given") != "interpolated" for n in self.names])

    def __post_init__(self) -> None:
        n = len(self.names)
        if n < 2:
            raise WsclocError(f"WFT-NeRF needs at least 2 training frames with labels, got {n}")
        for what, v in (("images", self.images), ("intrinsics", self.intrinsics), ("sequences", self.sequences),
                        ("time_indices", self.time_indices)):
            if len(v) != n:
                raise ValueError(f"{len(v)} {what} for {n} frames")
        self.init_c2w = np.asarray(self.init_c2w, dtype=np.float64).reshape(n, 4, 4)
        self.histograms = np.asarray(self.histograms, dtype=np.int64).reshape(n, 10)
        if not np.all(np.isfinite(self.init_c2w)):
            raise WsclocError("initial labels contain non-finite values")
        for name, im, K in zip(self.names, self.images, self.intrinsics):
            if im.shape[:2] != (K.height, K.width):
                raise WsclocError(f"frame {name}: image is {im.shape[1]}x{im.shape[0]} but its intrinsics are "
                                  f"{K.width}x{K.height}")


class TrainingDiverged(WsclocError):
    """Training produced non-finite values; the last good checkpoint is kept."""


# -- label quality (temporary local copy; see _align_sim3) ---------------------------------------


def _align_sim3(src: np.ndarray, dst: np.ndarray):
    """Umeyama: (s, R, t) with dst ~ s R src + t for points (N, 3)."""
    from ..geometry import umeyama  # noqa: F401  (shared implementation when it exists)

    return umeyama(src, dst, with_scale=True)


def label_errors(est_c2w: np.ndarray, gt_c2w: np.ndarray, fit: np.ndarray | None = None) -> dict:
    """Error of labels (F, 4, 4) after one Sim(3) (Umeyama on camera centres) to ground truth:
    translation (units of gt) and rotation (deg) per frame, medians and means.  ``fit`` (F,)
    bool: the frames the Sim(3) is fitted to (default all; the stage leaves out frames whose
    initial label was interpolated, as the label report does, so a few far-off frames do not
    tilt the alignment of all)."""
    from ..geometry import align_poses_sim3, pose_errors

    fit = np.ones(len(est_c2w), bool) if fit is None or np.sum(fit) < 3 else np.asarray(fit, bool)
    s, R, t = _align_sim3(est_c2w[fit, :3, 3], gt_c2w[fit, :3, 3])
    aligned = align_poses_sim3(est_c2w, s, R, t)
    te, re = pose_errors(aligned, gt_c2w)
    return {"median_translation": float(np.median(te)), "median_rotation_deg": float(np.median(re)),
            "mean_translation": float(np.mean(te)), "mean_rotation_deg": float(np.mean(re)),
            "translation": te.tolist(), "rotation_deg": re.tolist(), "sim3_scale": float(s)}


# -- the trainer --------------------------------------------------------------------------------


def _all_finite(tensors: list[torch.Tensor]) -> bool:
    """True when every element of every tensor is finite, with one device sync: a sum is
    NaN / inf exactly when an element is (short of a float overflow of the sum, which would
    only stop training early with a clear message).  nerf_speed measured 2.6 vs 23.5 ms per
    step against one check per tensor on the fast field."""
    if not tensors:
        return True
    with torch.no_grad():
        return bool(torch.isfinite(torch.stack([t.detach().sum(dtype=torch.float64) for t in tensors])).all())


def _lr(progress: float, start: float, end: float) -> float:
    """Exponential decay from ``start`` at progress 0 to ``end`` at progress 1."""
    if start <= 0:
        return 0.0
    return start * (end / start) ** min(max(progress, 0.0), 1.0) if end > 0 else start * (1 - progress)


class Trainer:
    """Joint optimisation of a WFT-NeRF and the training frames' sim(3) corrections.

    out_dir: RUN/nerf (checkpoints in out_dir/checkpoints, TensorBoard logs in out_dir/tb), or
    None to keep everything in memory (tests).
    """

    def __init__(self, data: TrainingData, cfg: NerfConfig, out_dir: str | Path | None = None,
                 device: str | torch.device | None = None, normalization: SceneNormalization | None = None,
                 log: Callable[[str], None] | None = None, tensorboard: bool = True):
        self.data, self.cfg = data, cfg
        self.device = pick_device(cfg.device) if device is None else torch.device(device)
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.log = log or (lambda s: None)
        K = [k.K for k in data.intrinsics]
        sizes = [(k.width, k.height) for k in data.intrinsics]
        self.norm = normalization or compute_normalization(
            data.init_c2w, K, sizes, data.points, source=data.points_source or "points", near=cfg.near, far=cfg.far)
        tau = time_coordinates(data.sequences, data.time_indices)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed)
            self.model: WFTNeRF = build_model(cfg, data.histograms, np.asarray(tau)).to(self.device)
        self.poses = PoseCorrections(self.norm.c2w_to_normalised(data.init_c2w), use_scale=cfg.use_scale,
                                     gauge=cfg.gauge, side=cfg.correction_side).to(self.device)
        kps = None if cfg.uniform_rays else data.keypoints
        parts = None if cfg.uniform_rays else data.partners
        self.rays = TrainingRays(data.images, K, [k.dist for k in data.intrinsics], kps, parts)
        self._epi = None
        if cfg.epipolar_weight > 0 and data.match_pairs:
            fi = np.concatenate([np.full(len(u), i) for i, j, u, v in data.match_pairs])
            fj = np.concatenate([np.full(len(u), j) for i, j, u, v in data.match_pairs])
            xi = np.concatenate([self.rays.undistort(i, u) for i, j, u, v in data.match_pairs])
            xj = np.concatenate([self.rays.undistort(j, v) for i, j, u, v in data.match_pairs])
            self._epi = tuple(torch.from_numpy(a).to(self.device) for a in (fi, fj, xi, xj))
        self._focal = torch.tensor([math.sqrt(k.fx * k.fy) for k in data.intrinsics], dtype=torch.float64,
                                   device=self.device)
        self.generator = torch.Generator().manual_seed(cfg.seed)
        self.field_opt = torch.optim.Adam(self.model.parameters(), lr=cfg.lr_field)
        pose_groups = [{"params": [self.poses.rho], "lr": cfg.lr_rho, "name": "rho"},
                       {"params": [self.poses.phi], "lr": cfg.lr_phi, "name": "phi"}]
        if cfg.use_scale:
            pose_groups.append({"params": [self.poses.sigma], "lr": cfg.lr_sigma, "name": "sigma"})
        self.pose_opt = torch.optim.Adam(pose_groups)
        self.step = 0
        self.history: list[dict] = []
        self._writer = None
        self._tensorboard = tensorboard and self.out_dir is not None
        self.last_checkpoint: Path | None = None

    # -- one step ---------------------------------------------------------------------------
    def progress(self, step: int | None = None) -> float:
        return (self.step if step is None else step) / max(self.cfg.steps, 1)

    def _set_lrs(self, p: float) -> None:
        c = self.cfg
        for g in self.field_opt.param_groups:
            g["lr"] = _lr(p, c.lr_field, c.lr_field_end)
        lrs = {"rho": _lr(p, c.lr_rho, c.lr_rho_end), "phi": _lr(p, c.lr_phi, c.lr_phi_end),
               "sigma": _lr(p, c.lr_sigma, c.lr_sigma_end)}
        for g in self.pose_opt.param_groups:
            g["lr"] = lrs[g["name"]]

    def make_rays(self, frame: torch.Tensor, xy: torch.Tensor, c2w_all: torch.Tensor | None = None) -> Rays:
        """Rays of training frames ``frame`` (R,) at normalised camera coordinates xy (R, 2)
        with the current (differentiable) poses and the frames' codes."""
        frame = frame.to(self.device)
        c2w_all = self.poses.c2w() if c2w_all is None else c2w_all
        scale_all = torch.exp(self.poses.xi()[:, 6])
        o, d = camera_rays(c2w_all[frame], xy.to(self.device))
        app, trn, tim = self.model.frame_codes()
        r = frame.shape[0]
        near = torch.full((r,), self.norm.near, dtype=torch.float32, device=self.device)
        far = torch.full((r,), self.norm.far, dtype=torch.float32, device=self.device)
        return Rays(o, d, scale_all[frame], near, far, app[frame], trn[frame], tim[frame])

    def train_step(self) -> dict:
        c, p = self.cfg, self.progress()
        self._set_lrs(p)
        n = self.poses.num_frames
        if 0 < c.frames_per_step < n:
            frames = torch.randperm(n, generator=self.generator)[: c.frames_per_step]
        else:
            frames = torch.arange(n)
        per_frame = max(1, c.rays_per_step // len(frames))
        batch = self.rays.sample(self.generator, frames, per_frame, 0.0 if c.uniform_rays else c.keypoint_fraction)
        c2w_all = self.poses.c2w()
        rays = self.make_rays(batch.frame, batch.xy, c2w_all)
        out = render_any(self.model.field, rays, c.n_coarse, c.n_fine, progress=p, perturb=True,
                         generator=self.generator, with_transient=c.transient, beta_min=c.beta_min)
        target = batch.rgb.to(self.device)
        terms = nerfw_loss(out, target, coarse_weight=c.coarse_weight, transient_weight=c.transient_weight)
        loss = terms["total"]
        if c.match_weight > 0 and p >= c.pose_start and batch.partner is not None:
            m = self._match_loss(batch, rays, out, c2w_all)
            if m is not None:
                terms["match"] = c.match_weight * m
                loss = loss + terms["match"].to(loss.dtype)
        if self._epi is not None and p >= c.pose_start:
            terms["epipolar"] = c.epipolar_weight * self._epipolar_loss(c2w_all)
            loss = loss + terms["epipolar"].to(loss.dtype)
        if c.regularization_weight > 0 and hasattr(self.model.field, "regularization"):
            terms["regularization"] = c.regularization_weight * self.model.field.regularization()
            loss = loss + terms["regularization"]
        if c.prior_weight > 0:  # the "prior" gauge's regulariser; with "mean" a pull toward the labels
            loss = loss + c.prior_weight * self.poses.prior().to(loss.dtype)
        if not torch.isfinite(loss):
            bad = [k for k, v in terms.items() if not torch.isfinite(v)]
            self._diverged(f"the loss is {float(loss.detach())} (non-finite terms: {', '.join(bad)})")
        self.field_opt.zero_grad(set_to_none=True)
        self.pose_opt.zero_grad(set_to_none=True)
        loss.backward()
        for what, params in (("radiance-field", list(self.model.parameters())),
                             ("pose-correction", [self.poses.rho, self.poses.phi, self.poses.sigma])):
            if not _all_finite([prm.grad for prm in params if prm.grad is not None]):
                self._diverged(f"the {what} gradients are not finite")
        self.field_opt.step()
        if p >= c.pose_start:
            if len(frames) < n:  # frames outside the batch keep their corrections (no Adam drift)
                keep = torch.ones(n, dtype=torch.bool)
                keep[frames] = False
                keep = keep.to(self.device)
                saved = [prm.detach().clone() for prm in (self.poses.rho, self.poses.phi, self.poses.sigma)]
            self.pose_opt.step()
            if len(frames) < n:
                with torch.no_grad():
                    for prm, old in zip((self.poses.rho, self.poses.phi, self.poses.sigma), saved):
                        prm[keep] = old[keep]
            self.poses.apply_gauge()
        if not _all_finite(list(self.model.parameters())):
            self._diverged("a radiance-field parameter became non-finite after the update")
        self.poses.check_bounds(c.max_shift, c.max_rotation_deg, c.max_log_scale, self.data.names)
        self.step += 1
        rec = {"step": self.step, "loss": float(loss.detach()), "psnr": psnr(out.rgb, target)}
        rec.update({k: float(v.detach()) for k, v in terms.items() if k != "total"})
        if out.rgb_coarse is not None:
            rec["psnr_coarse"] = psnr(out.rgb_coarse, target)
        return rec

    def _match_loss(self, batch, rays: Rays, out, c2w_all: torch.Tensor) -> torch.Tensor | None:
        """Mean Huber reprojection error (pixels) of the keypoint rays with a match: the point
        at the rendered depth, seen from the matched frame, against the match."""
        sel = (batch.partner >= 0).to(self.device)
        if not bool(sel.any()):
            return None
        sel &= out.opacity.detach() > 0.5
        if not bool(sel.any()):
            return None
        o, d, s = rays.origins[sel], rays.dirs[sel], rays.scale[sel]
        X = o + (out.depth[sel].to(o.dtype) / s)[:, None] * d
        j = batch.partner.to(self.device)[sel]
        Pj = c2w_all[j]
        M = Pj[:, :3, :3]
        sj2 = (M * M).sum((-1, -2)) / 3.0  # s_j^2
        pc = (M.transpose(-1, -2) @ (X - Pj[:, :3, 3])[..., None])[..., 0] / sj2[:, None]
        ok = pc[:, 2] > 1e-6
        if not bool(ok.any()):
            return None
        xy = pc[ok, :2] / pc[ok, 2:]
        res = (xy - batch.partner_xy.to(self.device)[sel][ok]) * self._focal[j[ok]][:, None]
        hub = torch.nn.functional.huber_loss(res, torch.zeros_like(res), delta=self.cfg.match_huber_px,
                                             reduction="none").sum(-1)
        return hub.mean()

    @property
    def epipolar_matches(self) -> int:
        """How many verified matches the epipolar loss uses (0: off)."""
        return 0 if self._epi is None else int(self._epi[0].shape[0])

    def _epipolar_loss(self, c2w_all: torch.Tensor) -> torch.Tensor:
        """Mean Huber Sampson distance (pixels) of all verified matches under the current poses:
        x_j^T E x_i = 0 with E = [t]x R of the rigid motion from frame i to frame j."""
        i, j, xi, xj = self._epi
        Pi, Pj = c2w_all[i], c2w_all[j]
        Mi, Mj = Pi[:, :3, :3], Pj[:, :3, :3]
        Ri = Mi / torch.sqrt((Mi * Mi).sum((-1, -2)) / 3.0)[:, None, None]  # drop the sim(3) scale
        Rj = Mj / torch.sqrt((Mj * Mj).sum((-1, -2)) / 3.0)[:, None, None]
        R = Rj.transpose(-1, -2) @ Ri
        t = (Rj.transpose(-1, -2) @ (Pi[:, :3, 3] - Pj[:, :3, 3])[..., None])[..., 0]
        t = t / t.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        E = hat(t) @ R
        one = torch.ones_like(xi[:, :1])
        x1, x2 = torch.cat([xi, one], -1), torch.cat([xj, one], -1)
        Ex1 = (E @ x1[..., None])[..., 0]
        Etx2 = (E.transpose(-1, -2) @ x2[..., None])[..., 0]
        num = (x2 * Ex1).sum(-1) ** 2
        den = Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2
        focal = 0.5 * (self._focal[i] + self._focal[j])
        dist = torch.sqrt(num / den.clamp_min(1e-18) + 1e-18) * focal
        return torch.nn.functional.huber_loss(dist, torch.zeros_like(dist), delta=self.cfg.epipolar_huber_px)

    def _diverged(self, what: str) -> None:
        where = f"the last good checkpoint {self.last_checkpoint} is kept" if self.last_checkpoint else \
            "no checkpoint had been written yet"
        raise TrainingDiverged(
            f"training diverged at step {self.step + 1}: {what}; {where}. Lower the learning rates "
            f"(lr_field={self.cfg.lr_field:g}, lr_rho={self.cfg.lr_rho:g}, lr_phi={self.cfg.lr_phi:g}) or check the inputs")

    # -- the loop ---------------------------------------------------------------------------
    def train(self, stop_at: int | None = None, progress_bar: bool = False) -> list[dict]:
        """Train until ``stop_at`` (default: cfg.steps) steps are done; checkpoints every
        ``checkpoint_every`` steps and at the end when out_dir is set."""
        c = self.cfg
        target = c.steps if stop_at is None else min(stop_at, c.steps)
        bar = None
        if progress_bar and self.step < target:
            from tqdm import tqdm

            bar = tqdm(total=target, initial=self.step, desc="wscloc nerf", unit="step", dynamic_ncols=True)
        t0 = _time.perf_counter()
        try:
            while self.step < target:
                rec = self.train_step()
                if self.step % c.log_every == 0 or self.step == target:
                    rec.update({"pose_" + k: v for k, v in self.poses.update_size().items()})
                    rec["seconds"] = _time.perf_counter() - t0
                    if self.data.gt_c2w is not None:
                        err = label_errors(self.refined_c2w(), self.data.gt_c2w, self.data.not_interpolated())
                        rec["label_median_translation"] = err["median_translation"]
                        rec["label_median_rotation_deg"] = err["median_rotation_deg"]
                    self.history.append(rec)
                    self._tb(rec)
                    if bar is not None:
                        bar.set_postfix(loss=f"{rec['loss']:.4f}", psnr=f"{rec['psnr']:.2f}",
                                        dR=f"{rec['pose_rotation_deg_mean']:.2f}")
                if bar is not None:
                    bar.update(1)
                if self.out_dir is not None and (self.step % c.checkpoint_every == 0 or self.step == target):
                    self.save_checkpoint()
        finally:
            if bar is not None:
                bar.close()
            if self._writer is not None:
                self._writer.flush()
        return self.history

    def _tb(self, rec: dict) -> None:
        if not self._tensorboard:
            return
        if self._writer is None:
            from torch.utils.tensorboard import SummaryWriter

            self._writer = SummaryWriter(str(self.out_dir / "tb"), purge_step=self.step)
        for k, v in rec.items():
            if k != "step" and isinstance(v, (int, float)) and math.isfinite(v):
                self._writer.add_scalar(k.replace("pose_", "pose/").replace("label_", "label/"), v, self.step)

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    # -- poses out ----------------------------------------------------------------------------
    def refined_c2w(self) -> np.ndarray:
        """(F, 4, 4) rigid refined labels in the label frame (world units)."""
        return self.norm.c2w_from_normalised(self.poses.rigid_c2w())

    def refined_scales(self) -> np.ndarray:
        with torch.no_grad():
            return self.poses.scale().cpu().numpy()

    # -- checkpoints --------------------------------------------------------------------------
    def checkpoint_dir(self) -> Path:
        assert self.out_dir is not None
        return self.out_dir / "checkpoints"

    def _meta(self) -> dict:
        return {"format": CHECKPOINT_FORMAT, "step": str(self.step),
                "config": json.dumps(self.cfg.trajectory_dict(), sort_keys=True),
                "frames": json.dumps(list(self.data.names)),
                "normalization": json.dumps(self.norm.to_dict())}

    def state_tensors(self) -> dict[str, torch.Tensor]:
        out = {}
        for k, v in self.model.state_dict().items():
            out["model." + k] = v
        for k, v in self.poses.state_dict().items():
            out["poses." + k] = v
        for name, opt in (("field", self.field_opt), ("pose", self.pose_opt)):
            for pid, st in opt.state_dict()["state"].items():
                for key, val in st.items():
                    out[f"optim.{name}.{pid}.{key}"] = val if isinstance(val, torch.Tensor) else torch.tensor(val)
        out["rng.sample"] = self.generator.get_state()
        return {k: v.detach().cpu().clone().contiguous() for k, v in out.items()}

    def save_checkpoint(self) -> Path:
        from safetensors.torch import save

        path = self.checkpoint_dir() / f"step_{self.step:07d}.safetensors"
        atomic_write_bytes(path, save(self.state_tensors(), metadata=self._meta()))
        self.last_checkpoint = path
        old = sorted(self.checkpoint_dir().glob("step_*.safetensors"))[: -max(self.cfg.keep_checkpoints, 1)]
        for p in old:
            p.unlink(missing_ok=True)
        return path

    def latest_checkpoint(self) -> Path | None:
        if self.out_dir is None or not self.checkpoint_dir().is_dir():
            return None
        found = sorted(self.checkpoint_dir().glob("step_*.safetensors"))
        return found[-1] if found else None

    def load_checkpoint(self, path: str | Path) -> None:
        """Restore model, poses, optimiser states, RNG and step.  A corrupt file, another
        format, a different configuration or different frames is a WsclocError."""
        path = Path(path)
        meta, tensors = read_checkpoint(path)
        saved_cfg = json.loads(meta.get("config", "{}"))
        mine = json.loads(json.dumps(self.cfg.trajectory_dict(), sort_keys=True))
        if saved_cfg != mine:
            diff = sorted(k for k in set(saved_cfg) | set(mine) if saved_cfg.get(k) != mine.get(k))
            detail = "; ".join(f"{k}: {saved_cfg.get(k)!r} -> {mine.get(k)!r}" for k in diff[:6])
            raise WsclocError(f"{path}: checkpoint was trained with a different configuration ({detail}); "
                              f"rerun with the same options or pass --restart to start over")
        if json.loads(meta.get("frames", "[]")) != list(self.data.names):
            raise WsclocError(f"{path}: checkpoint was trained on different frames than the run's labels now hold; "
                              f"pass --restart to start over")
        self.norm = SceneNormalization.from_dict(json.loads(meta["normalization"]))
        try:
            self.model.load_state_dict(_strip(tensors, "model."), strict=True)
            self.poses.load_state_dict(_strip(tensors, "poses."), strict=True)
        except RuntimeError as e:
            raise WsclocError(f"{path}: checkpoint does not match this model ({str(e).splitlines()[0]}...)") from None
        self.model.to(self.device)
        self.poses.to(self.device)
        for name, opt in (("field", self.field_opt), ("pose", self.pose_opt)):
            sd = opt.state_dict()
            state: dict = {}
            for k, v in _strip(tensors, f"optim.{name}.").items():
                pid, key = k.split(".", 1)
                state.setdefault(int(pid), {})[key] = v
            sd["state"] = state
            try:
                opt.load_state_dict(sd)
            except (ValueError, KeyError, RuntimeError) as e:
                raise WsclocError(f"{path}: optimiser state does not match this model ({e})") from None
        self.generator.set_state(tensors["rng.sample"])
        self.step = int(meta["step"])
        self.last_checkpoint = path

    def resume(self) -> bool:
        """Load the latest checkpoint in out_dir if there is one; True if resumed."""
        last = self.latest_checkpoint()
        if last is None:
            return False
        self.load_checkpoint(last)
        self.log(f"resumed from {last} (step {self.step})")
        return True


def _strip(tensors: dict, prefix: str) -> dict:
    return {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}


def read_checkpoint(path: str | Path) -> tuple[dict, dict[str, torch.Tensor]]:
    """(metadata, tensors) of a checkpoint; WsclocError for an unreadable or foreign file."""
    from safetensors import SafetensorError
    from safetensors.torch import safe_open

    path = Path(path)
    if not path.is_file():
        raise WsclocError(f"{path}: checkpoint not found")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = dict(f.metadata() or {})
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise WsclocError(f"{path}: corrupt or unreadable checkpoint ({e}); delete it to resume from an older one, "
                          f"or pass --restart") from None
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise WsclocError(f"{path}: not a wscloc NeRF checkpoint (format {meta.get('format')!r}, "
                          f"expected {CHECKPOINT_FORMAT!r})")
    for k in ("step", "config", "frames", "normalization"):
        if k not in meta:
            raise WsclocError(f"{path}: checkpoint metadata lacks {k!r}")
    return meta, tensors
