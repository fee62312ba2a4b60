"""Rendering API of a trained WFT-NeRF (used by ``wscloc render``, the evaluation and WFT-Pose).

    r = NerfRenderer.load("RUN")                         # latest checkpoint, device auto
    codes = r.codes_for_frame("seq-01/frame-000010.color.png")
    codes = r.codes_from_image(rgb, like_frame=name)     # appearance from a histogram
    out = r.render(c2w, intrinsics, codes)               # out.rgb (B, H, W, 3), out.depth (B, H, W)
    d = r.depth_at(c2w, uv, intrinsics, codes)           # differentiable w.r.t. c2w

Poses are camera-to-world (4, 4) or (B, 4, 4) rigid matrices in the frame of the run's
labels (``RUN/labels/refined`` is in the same frame as ``RUN/labels/initial``), OpenCV camera
axes.  Depth is z-depth (along the optical axis) in label units, NaN where the ray's static
opacity is below ``min_opacity``.

Codes.  A render is conditioned on an appearance / transient code (from a 10-bin luminance
histogram, DFNet NeRF-H) and a time code (the time coordinate tau of
``wscloc.nerf.encodings.time_coordinates``).  :class:`Codes` holds the histogram and tau:
take both from a training frame (:meth:`codes_for_frame`), interpolate tau between two
training frames (:meth:`codes_between`), or take the histogram of any image
(:meth:`codes_from_image`) -- unseen histogram values are snapped to the nearest value seen in
training so only trained embedding rows are used.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from ..device import adam, pick_device
from ..errors import WsclocError
from ..features import luminance_histogram
from ..geometry.camera import Intrinsics, pixels_to_normalised
from ..geometry.lie import se3_exp
from ..io import read_json
from ..run_dir import RunDir
from .checkpoint import latest_checkpoint, read_checkpoint, strip_prefix
from .config import NerfConfig
from .model import WFTNeRF, build_model
from .occupancy import render_rays_auto
from .poses import PoseCorrections
from .render import Rays, RenderOutput, camera_rays
from .sampling import SceneNormalization


@dataclass
class Codes:
    """Conditioning of one render: histogram (10,) int percentages and time coordinate tau."""

    histogram: np.ndarray
    tau: float
    snap_to_seen: bool = True


@dataclass
class ImageRender:
    rgb: np.ndarray  # (B, H, W, 3) float32 in [0, 1]
    depth: np.ndarray  # (B, H, W) float64, label units, NaN where nothing is seen
    opacity: np.ndarray  # (B, H, W) float32


def pixel_xy(intr: Intrinsics, uv: np.ndarray) -> np.ndarray:
    """Pixels (M, 2) -> undistorted normalised camera coordinates (M, 2) float64."""
    return pixels_to_normalised(uv, intr.K, intr.dist)


def render_xy(model: WFTNeRF, cfg, c2w_n: torch.Tensor, xy: torch.Tensor, scale: torch.Tensor, near: float,
              far: float, app: torch.Tensor, trn: torch.Tensor, tim: torch.Tensor, *, with_transient: bool = False,
              coarse_only: bool = False, chunk: int = 4096, perturb: bool = False,
              generator: torch.Generator | None = None, progress: float | None = None,
              inference: bool = False) -> RenderOutput:
    """Render rays of ONE camera: c2w_n (4, 4) sim(3) normalised, xy (M, 2), scale () sim(3)
    scale, codes app (A,), trn (T,), tim (E,).  Chunked; gradients flow when enabled.
    ``progress``: the training progress whose coarse-to-fine encoding to use (None: a trained
    field's, every frequency).  ``inference``: a render of a field that does not change under
    it (``wscloc.nerf.occupancy.render_rays_auto``)."""
    dev = c2w_n.device
    outs = []
    m = xy.shape[0]
    if m:  # equal chunks of at most ``chunk``: no small tail
        pieces = math.ceil(m / chunk)
        chunk = math.ceil(m / pieces)
    for s in range(0, m, chunk):
        sub = xy[s:s + chunk].to(dev)
        r = sub.shape[0]
        o, d = camera_rays(c2w_n.expand(r, 4, 4), sub)
        rays = Rays(o, d, scale.expand(r), torch.full((r,), near, device=dev), torch.full((r,), far, device=dev),
                    app.expand(r, -1), trn.expand(r, -1), tim.expand(r, -1))
        outs.append(render_rays_auto(model.field, rays, cfg.n_coarse, cfg.n_fine, progress=progress, perturb=perturb,
                                     generator=generator, with_transient=with_transient and cfg.transient,
                                     beta_min=cfg.beta_min, coarse_only=coarse_only, need_coarse_rgb=False,
                                     inference=inference))
    if len(outs) == 1:
        return outs[0]
    cat = {}
    for k in ("rgb", "depth", "opacity"):
        cat[k] = torch.cat([getattr(o, k) for o in outs], 0)
    return RenderOutput(**cat)


def rigid_to_normalised(c2w, norm: SceneNormalization, device) -> torch.Tensor:
    """Label-frame rigid c2w (..., 4, 4) (numpy or torch; torch keeps gradients) -> normalised
    (float64 on ``device``)."""
    if isinstance(c2w, torch.Tensor):
        P = c2w.to(device=device, dtype=torch.float64)
        centre = torch.as_tensor(norm.centre, dtype=torch.float64, device=device)
        top = torch.cat([P[..., :3, :3], ((P[..., :3, 3] - centre) / norm.scale)[..., None]], -1)
        return torch.cat([top, P[..., 3:, :]], -2)
    return torch.as_tensor(norm.c2w_to_normalised(np.asarray(c2w, dtype=np.float64)), dtype=torch.float64, device=device)


class NerfRenderer:
    """A trained WFT-NeRF, frozen, with the run's training frames and refined poses."""

    def __init__(self, model: WFTNeRF, poses: PoseCorrections, norm: SceneNormalization, cfg, names: list[str],
                 device: torch.device, sequences: list[str] | None = None, time_indices: list[int] | None = None,
                 freeze: bool = True):
        self.model = model
        if freeze:  # a loaded field is frozen; the trainer wraps its live one with freeze=False
            self.model.eval()
            for p in self.model.parameters():
                p.requires_grad_(False)
        self.poses = poses
        self.norm, self.cfg, self.names, self.device = norm, cfg, list(names), device
        self.index = {n: i for i, n in enumerate(self.names)}
        self.sequences = sequences
        self.time_indices = time_indices
        # A field still in training renders with the coarse-to-fine encoding of its progress:
        # the frequencies it has not reached yet are untrained.
        self.progress: float | None = None

    # -- loading --------------------------------------------------------------------------
    @classmethod
    def load(cls, run, checkpoint: str | Path | None = None, device: str | torch.device | None = None) -> "NerfRenderer":
        """Load RUN/nerf (the latest checkpoint unless ``checkpoint`` is given)."""
        run = run if isinstance(run, RunDir) else RunDir(run)
        nerf_dir = run.nerf_dir
        cfg_path = run.nerf_config_json
        if not cfg_path.is_file():
            raise WsclocError(f"{nerf_dir}: no trained radiance field (no config.json); run `wscloc nerf {run.path}` first")
        cfg = NerfConfig.from_dict(read_json(cfg_path))
        if checkpoint is None:
            checkpoint = latest_checkpoint(nerf_dir)
            if checkpoint is None:
                raise WsclocError(f"{nerf_dir}: no checkpoint; run `wscloc nerf {run.path}` first")
        dev = pick_device(cfg.device if device is None else str(device))
        return cls.from_checkpoint(checkpoint, cfg, dev, run)

    @classmethod
    def from_checkpoint(cls, path, cfg, device, run=None) -> "NerfRenderer":
        meta, tensors = read_checkpoint(path)
        names = json.loads(meta["frames"])
        norm = SceneNormalization.from_dict(json.loads(meta["normalization"]))
        hist = tensors["model.histograms"].numpy()
        tau = tensors["model.tau"].numpy()
        with torch.random.fork_rng(devices=[]):
            model = build_model(cfg, hist, tau)
        poses = PoseCorrections(tensors["poses.init_c2w"].numpy(), use_scale=cfg.use_scale, gauge=cfg.gauge,
                                side=cfg.correction_side)
        try:
            model.load_state_dict(strip_prefix(tensors, "model."), strict=True)
            poses.load_state_dict(strip_prefix(tensors, "poses."), strict=True)
        except RuntimeError as e:
            raise WsclocError(f"{path}: checkpoint does not match its config.json ({str(e).splitlines()[0]})") from None
        seqs = tidx = None
        if run is not None:
            try:
                frames = {f.name: f for f in run.frames("train")}
                seqs = [frames[n].sequence for n in names if n in frames]
                tidx = [frames[n].time_index for n in names if n in frames]
                if len(seqs) != len(names):
                    seqs = tidx = None
            except WsclocError:
                pass
        return cls(model.to(device), poses.to(device), norm, cfg, names, device, seqs, tidx)

    # -- poses and codes ------------------------------------------------------------------------
    def refined_c2w(self, name: str | None = None) -> np.ndarray:
        """Refined rigid c2w (4, 4) of a training frame, or (F, 4, 4) of all, label frame."""
        P = self.norm.c2w_from_normalised(self.poses.rigid_c2w())
        return P if name is None else P[self._frame(name)]

    def _frame(self, name: str) -> int:
        if name not in self.index:
            raise WsclocError(f"no training frame named {name!r} in this radiance field "
                              f"(it has {len(self.names)}, e.g. {self.names[0]!r})")
        return self.index[name]

    def codes_for_frame(self, name: str) -> Codes:
        i = self._frame(name)
        return Codes(self.model.histograms[i].cpu().numpy(), float(self.model.tau[i]), snap_to_seen=False)

    def codes_between(self, a: str, b: str, u: float) -> Codes:
        """tau interpolated between training frames a (u = 0) and b (u = 1); histogram of the
        nearer one."""
        ca, cb = self.codes_for_frame(a), self.codes_for_frame(b)
        return Codes(ca.histogram if u < 0.5 else cb.histogram, (1 - u) * ca.tau + u * cb.tau, snap_to_seen=False)

    def codes_from_histogram(self, histogram, tau: float | None = None, like_frame: str | None = None) -> Codes:
        """Appearance from a 10-bin integer-percentage histogram; time code tau, or the tau of
        ``like_frame``, or the first training frame's."""
        h = np.asarray(histogram, dtype=np.int64).reshape(-1)
        if h.shape != (10,) or h.min() < 0 or h.max() > 100:
            raise WsclocError(f"a histogram must be 10 integer percentages in 0..100, got {h.tolist()}")
        if tau is None:
            tau = float(self.model.tau[self._frame(like_frame) if like_frame else 0])
        return Codes(h, float(tau), snap_to_seen=True)

    def codes_from_image(self, rgb: np.ndarray, tau: float | None = None, like_frame: str | None = None) -> Codes:
        return self.codes_from_histogram(luminance_histogram(rgb), tau, like_frame)

    def nearest_frame(self, c2w: np.ndarray) -> str:
        """Training frame whose refined camera centre is nearest to c2w's (label frame)."""
        P = self.refined_c2w()
        return self.names[int(np.argmin(np.linalg.norm(P[:, :3, 3] - np.asarray(c2w)[:3, 3], axis=1)))]

    def _encode(self, codes: Codes):
        h = torch.as_tensor(np.asarray(codes.histogram), dtype=torch.long, device=self.device)[None]
        t = torch.tensor([codes.tau], dtype=torch.float32, device=self.device)
        app, trn, tim = self.model.codes(h, t, snap_to_seen=codes.snap_to_seen)
        return app[0], trn[0], tim[0]

    # -- rendering --------------------------------------------------------------------------
    def render(self, c2w, intrinsics: Intrinsics, codes: Codes | Sequence[Codes], *, with_transient: bool = False,
               coarse_only: bool = False, min_opacity: float = 0.5, chunk: int | None = None) -> ImageRender:
        """Images at rigid label-frame poses c2w (4, 4) or (B, 4, 4) with one Codes or B."""
        P = np.asarray(c2w.detach().cpu().numpy() if isinstance(c2w, torch.Tensor) else c2w, dtype=np.float64)
        P = P.reshape(-1, 4, 4)
        codes_list = [codes] * len(P) if isinstance(codes, Codes) else list(codes)
        if len(codes_list) != len(P):
            raise WsclocError(f"{len(P)} poses but {len(codes_list)} codes")
        H, W = intrinsics.height, intrinsics.width
        uv = np.stack(np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64)), -1).reshape(-1, 2)
        xy = torch.as_tensor(pixel_xy(intrinsics, uv), device=self.device)
        rgbs, depths, accs = [], [], []
        # inference mode: no autograd records and no version counters (only arrays leave)
        with torch.inference_mode():
            for Pi, ci in zip(P, codes_list):
                app, trn, tim = self._encode(ci)
                out = render_xy(self.model, self.cfg, rigid_to_normalised(Pi, self.norm, self.device), xy,
                                torch.ones((), dtype=torch.float64, device=self.device), self.norm.near, self.norm.far,
                                app, trn, tim, with_transient=with_transient, coarse_only=coarse_only,
                                chunk=chunk or self.cfg.render_chunk, progress=self.progress, inference=True)
                rgbs.append(out.rgb.float().clamp(0, 1).reshape(H, W, 3).cpu().numpy())
                acc = out.opacity.float().reshape(H, W).cpu().numpy()
                d = out.depth.double().reshape(H, W).cpu().numpy() * self.norm.scale
                depths.append(np.where(acc >= min_opacity, d, np.nan))
                accs.append(acc)
        return ImageRender(np.stack(rgbs), np.stack(depths), np.stack(accs))

    def depth_at(self, c2w: torch.Tensor, uv: torch.Tensor, intrinsics: Intrinsics | Sequence[Intrinsics],
                 codes: Codes | Sequence[Codes], *, coarse_only: bool = True, min_opacity: float = 0.5) -> torch.Tensor:
        """z-depth (B, M) in label units at pixels uv (B, M, 2) of rigid cameras c2w
        (B, 4, 4), differentiable with respect to c2w.  ``coarse_only`` renders with the base
        network's density alone (the paper's cheap depth path)."""
        c2w = c2w if c2w.ndim == 3 else c2w[None]
        uv = uv if uv.ndim == 3 else uv[None]
        b = c2w.shape[0]
        intr = [intrinsics] * b if isinstance(intrinsics, Intrinsics) else list(intrinsics)
        codes_list = [codes] * b if isinstance(codes, Codes) else list(codes)
        Pn = rigid_to_normalised(c2w, self.norm, self.device)
        out = []
        for i in range(b):
            xy = torch.as_tensor(pixel_xy(intr[i], uv[i].detach().cpu().numpy()), device=self.device)
            app, trn, tim = self._encode(codes_list[i])
            r = render_xy(self.model, self.cfg, Pn[i], xy, torch.ones((), dtype=torch.float64, device=self.device),
                          self.norm.near, self.norm.far, app, trn, tim, coarse_only=coarse_only,
                          chunk=self.cfg.render_chunk, progress=self.progress, inference=True)
            d = r.depth * self.norm.scale
            nan = torch.full_like(d, float("nan"))
            out.append(torch.where(r.opacity >= min_opacity, d, nan))
        return torch.stack(out).to(c2w.dtype)

    def optimise_pose(self, c2w: np.ndarray, image: np.ndarray, intrinsics: Intrinsics, codes: Codes, steps: int,
                      rays: int = 512, lr: float = 1e-3, seed: int = 0) -> np.ndarray:
        """Test-time pose optimisation (BARF): an se(3) correction in the camera frame,
        fitted to ``image`` by photometric loss with the field frozen.  Returns the rigid c2w."""
        if steps <= 0:
            return np.asarray(c2w, dtype=np.float64)
        g = torch.Generator().manual_seed(seed)
        img = torch.from_numpy(np.ascontiguousarray(image)).float().div(255.0)
        H, W = img.shape[:2]
        P0 = rigid_to_normalised(np.asarray(c2w), self.norm, self.device)
        xi = torch.zeros(6, dtype=torch.float64, device=self.device, requires_grad=True)
        opt = adam([xi], lr=lr)
        app, trn, tim = self._encode(codes)
        for _ in range(steps):
            idx = torch.randint(0, H * W, (rays,), generator=g)
            v, u = idx // W, idx % W
            uv = torch.stack([u, v], -1).double().numpy()
            xy = torch.as_tensor(pixel_xy(intrinsics, uv), device=self.device)
            P = P0 @ se3_exp(xi)
            out = render_xy(self.model, self.cfg, P, xy, torch.ones((), dtype=torch.float64, device=self.device),
                            self.norm.near, self.norm.far, app, trn, tim, chunk=rays, perturb=True, generator=g)
            loss = ((out.rgb - img[v, u].to(self.device, out.rgb.dtype)) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            P = (P0 @ se3_exp(xi)).cpu().numpy()
        return self.norm.c2w_from_normalised(P)


class PoseRenderer:
    """The :class:`wscloc.pose.renderer.Renderer` protocol over a :class:`NerfRenderer`: codes
    come from the named training frames."""

    def __init__(self, renderer: NerfRenderer):
        self.nerf = renderer

    def render_rgb(self, c2w: torch.Tensor, intrinsics: Intrinsics, frames: Sequence[str]) -> torch.Tensor:
        out = self.nerf.render(c2w, intrinsics, [self.nerf.codes_for_frame(f) for f in frames])
        return torch.from_numpy(out.rgb)

    def render_depth_at(self, c2w: torch.Tensor, uv: torch.Tensor, intrinsics: Sequence[Intrinsics],
                        frames: Sequence[str]) -> torch.Tensor:
        return self.nerf.depth_at(c2w, uv, intrinsics, [self.nerf.codes_for_frame(f) for f in frames])


def load_pose_renderer(run, device: str | torch.device = "cpu") -> PoseRenderer:
    """What ``wscloc.pose.renderer.load_renderer`` calls: the run's frozen WFT-NeRF."""
    return PoseRenderer(NerfRenderer.load(run, device=device))


def psnr_np(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2))
    return float("inf") if mse <= 0 else -10.0 * math.log10(mse)
