"""Fewer wasted samples: an occupancy grid for empty-space skipping, early ray termination and
a renderer whose cost scales with the occupied volume, not the ray length.

Occupancy grid
--------------
A ``resolution``^3 grid over the cube [-1, 1]^3 (normalised scene coordinates) holding a
running estimate of the field's density per cell.  Every ``update_every`` training renders
the field's cheap :meth:`~wscloc.nerf.field.RadianceField.density` is evaluated at one
jittered point per cell (the jitter comes from a generator seeded by the update count, so a
resumed run repeats it exactly) and the estimate becomes max(decay * old, new) (old
densities fade, so a cell whose surface moved is freed within a few updates).  A cell is
*occupied* when its estimate exceeds min(``density_threshold``, mean estimate): the default 4
(per normalised unit) is an opacity of about 0.1 across one 64^3 cell, so faint floaters are
not rendered at all (and so not trained into the images), as in instant-NGP;
the mean cap keeps a young, still transparent field from being pruned away.  The occupied
set is then grown by ``dilate`` cells (one point per cell can miss a thin surface, and the
poses move during training).  Before
``warmup`` training renders (and until the first update) every cell counts as occupied.
The state lives in buffers, so it is saved and restored with the field's state dict when the
grid is a submodule of the field (``GridField.occupancy``).

Rendering (:func:`render_rays_occupancy`)
------------------------------------------
For each ray: the segment inside both [near, far] and the cube is split into ``candidates``
equal steps (one random offset per ray when ``perturb``); only candidates in occupied cells
are kept.  A ray with at most ``max_samples`` kept candidates is rendered from exactly those
(each with its step as interval).  A ray with more (early in training everything is occupied;
later, rays that cross floaters) takes every k-th of them as *proposals*: the field's cheap
density at the proposals (no gradient) gives compositing weights, and ``fine_samples``
intervals are resampled from those weights (inverse transform of the piecewise-constant pdf,
stratified, as a proposal sampler does), so the ray is rendered from ``fine_samples`` samples
concentrated at its surfaces.  Either way the per-step cost is bounded and shrinks with the
occupied volume.  The samples are evaluated in chunks of ``chunk`` per ray, front to back;
after each chunk a ray whose static transmittance fell below ``termination`` is dropped
(early ray termination: it would add less than that to the colour).  Compositing is
NeRF-W's, exactly as ``wscloc.nerf.render.render_rays`` does it, with each sample's interval
as its step (skipped space has no density, so it adds nothing).

There is no separate coarse network: samples are placed by the occupancy grid and the
proposals, so ``rgb_coarse`` is None (the renderer's loss then has no coarse term) and
``depth_coarse`` / ``opacity_coarse`` repeat the fine values.

Wiring
------
:func:`render_rays_auto` has ``render_rays``' signature: it uses the occupancy path when the
field has an ``occupancy`` grid, else calls ``wscloc.nerf.render.render_rays``.  During
training (``field.training`` and gradients enabled) it also advances the grid's update
schedule, so a trainer needs no other change.  It is the one place that picks a renderer: the
trainer and the rendering API call it for every field.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import torch
from torch import nn

from ..errors import WsclocError
from .background import composite_background
from .losses import distortion
from .render import (RenderOutput, Rays, alpha_and_transmittance, rays_for_field, render_rays, static_composite,
                     transient_composite)


@dataclass
class OccupancyConfig:
    resolution: int = 64  # cells per axis over [-1, 1]^3
    candidates: int = 256  # candidate positions per ray (uniform over its segment in the cube)
    max_samples: int = 32  # most candidates used as they are per ray (more: strided proposals)
    fine_samples: int = 32  # samples per over-budget ray, resampled from its proposals' weights
    distortion_weight: float = 0.0  # mip-NeRF 360 distortion prior added to training renders' loss
    update_every: int = 16  # training renders between grid updates
    warmup: int = 64  # training renders before the first update (until then: all occupied)
    decay: float = 0.95  # per update, of the stored density estimates
    density_threshold: float = 4.0  # occupied above this density (normalised units; see the module doc)
    termination: float = 1e-3  # early ray termination below this transmittance (0 = off)
    chunk: int = 16  # samples per ray between termination checks
    auto_update: bool = True  # advance the update schedule inside training renders
    update_batch: int = 65536  # points per density query during an update
    dilate: int = 1  # grow the occupied set by this many cells (a cell's density is sampled at one
    # point per update, and the poses move during training: a margin keeps thin surfaces in)
    # Image renders of a frozen field (``inference=True``) read proposals from a baked density
    # lattice (``wscloc.nerf.proposal``); benchmarks/nerf_speed.py --inference measures the trade.
    proposal_resolution: int = 128  # lattice vertices per axis (0: render as in training)
    inference_proposals: int = 64  # equal bins per ray whose lattice densities place the samples
    inference_samples: int = 20  # field samples per ray

    def __post_init__(self) -> None:
        if self.density_threshold < 0:
            raise WsclocError(f"occupancy: density_threshold must be >= 0, got {self.density_threshold}")
        if self.dilate < 0:
            raise WsclocError(f"occupancy: dilate must be >= 0, got {self.dilate}")
        if self.resolution < 1 or self.candidates < 1 or self.max_samples < 1 or self.chunk < 1:
            raise WsclocError(f"occupancy: resolution, candidates, max_samples and chunk must be positive ({self})")
        if not 0.0 < self.decay <= 1.0:
            raise WsclocError(f"occupancy: decay must be in (0, 1], got {self.decay}")
        if self.update_every < 1:
            raise WsclocError(f"occupancy: update_every must be >= 1, got {self.update_every}")
        if self.proposal_resolution == 1 or self.proposal_resolution < 0 or self.inference_proposals < 1 \
                or self.inference_samples < 2:
            raise WsclocError("occupancy: proposal_resolution must be 0 or >= 2, inference_proposals >= 1 and "
                              f"inference_samples >= 2 ({self})")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_options(cls, options: dict) -> "OccupancyConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise WsclocError(f"occupancy: unknown option(s) {', '.join(unknown)} (known: {', '.join(sorted(known))})")
        return cls(**options)


class OccupancyGrid(nn.Module):
    """Occupancy of the cube [-1, 1]^3 at ``cfg.resolution``^3 cells (see the module doc).

    Buffers: ``estimate`` (R, R, R) float32 density estimates, ``mask`` (R, R, R) bool,
    ``renders`` () long training renders seen, ``updates`` () long updates done."""

    def __init__(self, cfg: OccupancyConfig | None = None):
        super().__init__()
        self.cfg = cfg or OccupancyConfig()
        r = self.cfg.resolution
        self.register_buffer("estimate", torch.zeros(r, r, r))
        self.register_buffer("mask", torch.ones(r, r, r, dtype=torch.bool))
        self.register_buffer("renders", torch.zeros((), dtype=torch.long))
        self.register_buffer("updates", torch.zeros((), dtype=torch.long))
        self.last_stats: dict = {}

    # -- state --
    @property
    def active(self) -> bool:
        """True once the grid has been updated (before that nothing is skipped)."""
        return int(self.updates) > 0

    @property
    def sigma_threshold(self) -> float:
        """The density above which a cell is occupied (before the mean cap)."""
        return float(self.cfg.density_threshold)

    def occupied_fraction(self) -> float:
        return float(self.mask.float().mean())

    def cell_centres(self, jitter: torch.Tensor | None = None) -> torch.Tensor:
        """(R^3, 3) points, one per cell (its centre, or centre + jitter (R^3, 3) in cell units
        in [-0.5, 0.5)), flattened in the order of ``mask`` (z, y, x) -- i.e. index
        (k * R + j) * R + i for the cell at x index i, y index j, z index k."""
        r = self.cfg.resolution
        dev = self.mask.device
        i = torch.arange(r, device=dev, dtype=torch.float32)
        zz, yy, xx = torch.meshgrid(i, i, i, indexing="ij")
        p = torch.stack([xx, yy, zz], -1).reshape(-1, 3) + 0.5
        if jitter is not None:
            p = p + jitter
        return p * (2.0 / r) - 1.0

    def cell_index(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Flat cell index (N,) long of points x (N, 3) and whether they are inside the cube."""
        r = self.cfg.resolution
        inside = x.abs().amax(-1) <= 1.0
        ijk = ((x + 1.0) * (0.5 * r)).floor_().clamp_(0, r - 1)
        if r ** 3 <= 2 ** 24 or x.dtype == torch.float64:
            # (k * R + j) * R + i as one product with (1, R, R^2), in one pass: exact, as every
            # integer up to R^3 is exact in this float type
            place = torch.tensor([1.0, r, r * r], dtype=x.dtype, device=x.device)
            return (ijk @ place).long(), inside
        ijk = ijk.long()
        return (ijk[:, 2] * r + ijk[:, 1]) * r + ijk[:, 0], inside

    def occupied(self, x: torch.Tensor) -> torch.Tensor:
        """(N,) bool: x (N, 3) lies in an occupied cell inside the cube."""
        idx, inside = self.cell_index(x)
        return self.mask.reshape(-1).index_select(0, idx) & inside

    # -- updates --
    @torch.no_grad()
    def update(self, density_fn, generator: torch.Generator | None = None) -> None:
        """One update from ``density_fn(x (N, 3)) -> (N,)`` at one jittered point per cell."""
        r3 = self.cfg.resolution ** 3
        if generator is None:
            generator = torch.Generator().manual_seed(1_000_003 + int(self.updates))
        jitter = torch.rand(r3, 3, generator=generator).to(self.mask.device) - 0.5
        pts = self.cell_centres(jitter)
        new = torch.cat([density_fn(pts[i:i + self.cfg.update_batch]).float()
                         for i in range(0, r3, self.cfg.update_batch)]).reshape(self.estimate.shape)
        new = torch.nan_to_num(new, nan=0.0, posinf=3.0e38)
        if int(self.updates) == 0:
            self.estimate.copy_(new)
        else:
            self.estimate.copy_(torch.maximum(self.estimate * self.cfg.decay, new))
        thresh = min(self.sigma_threshold, float(self.estimate.mean()))
        mask = self.estimate > thresh
        if self.cfg.dilate > 0:
            k = 2 * self.cfg.dilate + 1
            mask = torch.nn.functional.max_pool3d(mask[None, None].float(), k, stride=1, padding=self.cfg.dilate)[0, 0] > 0
        self.mask.copy_(mask)
        self.updates += 1

    def update_from_field(self, field, progress: float | None) -> None:
        """One update from ``field.density`` at training progress ``progress``."""
        self.update(lambda p: field.density(p, progress))

    def step(self, field, progress: float | None) -> bool:
        """Count one training render; update when the schedule says so.  True if updated."""
        self.renders += 1
        n = int(self.renders)
        c = self.cfg
        if n >= c.warmup and (n - c.warmup) % c.update_every == 0:
            self.update_from_field(field, progress)
            return True
        return False


# -- ray marching ------------------------------------------------------------------------------


def ray_cube_interval(o: torch.Tensor, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Parameters t_enter, t_exit (R,) of the ray o + t d (o, d (R, 3)) in the cube [-1, 1]^3
    (t_enter > t_exit when the ray misses it)."""
    safe = torch.where(d.abs() < 1e-12, torch.full_like(d, 1e-12), d)
    t1 = (-1.0 - o) / safe
    t2 = (1.0 - o) / safe
    tmin = torch.minimum(t1, t2).amax(-1)
    tmax = torch.maximum(t1, t2).amin(-1)
    return tmin, tmax


def ray_segment(o: torch.Tensor, d: torch.Tensor, near: torch.Tensor, far: torch.Tensor):
    """Start z0 (R,) and length (R,) of the part of the rays o + z d, z in [near, far], inside
    the cube [-1, 1]^3 (length 0 where they miss it)."""
    t_in, t_out = ray_cube_interval(o, d)
    z0 = torch.maximum(near, t_in)
    return z0, (torch.minimum(far, t_out) - z0).clamp_min(0.0)


def spread_weights(w: torch.Tensor) -> torch.Tensor:
    """Compositing weights (R, K) of proposal bins spread to their neighbours by a 3-tap max (as
    mip-NeRF does): a surface one proposal sees may begin in the bin before it."""
    return torch.nn.functional.max_pool1d(w[:, None], 3, stride=1, padding=1)[:, 0]


def quantile_bins(cdf: torch.Tensor, pdf: torch.Tensor, u: torch.Tensor, last: torch.Tensor | None = None):
    """Inverse transform of a piecewise-constant pdf (R, K) with its cdf (R, K + 1): the bin b
    (R, n) of each quantile u (R, n), at most ``last`` (R, 1) when given, and the fraction (R, n)
    of that bin below the quantile."""
    b = (torch.searchsorted(cdf.contiguous(), u.contiguous(), right=True) - 1).clamp(0, pdf.shape[1] - 1)
    if last is not None:
        b = torch.minimum(b, last)
    frac = ((u - torch.gather(cdf, 1, b)) / torch.gather(pdf, 1, b).clamp_min(1e-12)).clamp(0.0, 1.0)
    return b, frac


@dataclass
class Marched:
    """Samples chosen along R rays.  ``ray`` (M,) ray index, ``col`` (M,) position among the
    ray's samples (front to back), ``z`` (M,) camera depth, ``dz`` (M,) camera-depth step of
    the sample; ``k`` the most samples of any ray; ``candidates`` how many positions were
    tested."""

    ray: torch.Tensor
    col: torch.Tensor
    z: torch.Tensor
    dz: torch.Tensor
    k: int
    candidates: int
    strided: torch.Tensor | None = None  # (M,) bool: the sample's ray was over budget (strided)


@torch.no_grad()
def march(occupancy: OccupancyGrid | None, o: torch.Tensor, d: torch.Tensor, near: torch.Tensor,
          far: torch.Tensor, candidates: int, max_samples: int, perturb: bool,
          generator: torch.Generator | None) -> Marched:
    """Choose the samples of rays o + z d, z in [near, far] (all (R, 3) / (R,)), that lie in
    occupied cells (every cell inside the cube when ``occupancy`` is None or not active).
    See the module doc for the rule."""
    r = o.shape[0]
    dev, dt = o.device, o.dtype
    z0, length = ray_segment(o, d, near, far)
    dz = length / candidates  # (R,)
    if perturb:
        u = torch.rand(r, 1, generator=generator, dtype=torch.float32).to(dev, dt)
    else:
        u = torch.full((r, 1), 0.5, device=dev, dtype=dt)
    steps = torch.arange(candidates, device=dev, dtype=dt)[None, :] + u
    z = z0[:, None] + steps * dz[:, None]  # (R, S)
    x = o[:, None, :] + z[..., None] * d[:, None, :]
    flat = x.reshape(-1, 3)
    if occupancy is not None and occupancy.active:
        keep = occupancy.occupied(flat).reshape(r, candidates)
    else:
        keep = (flat.abs() <= 1.0).all(-1).reshape(r, candidates)
    keep &= (length > 0)[:, None]
    n = keep.sum(1)
    stride = torch.div(n + max_samples - 1, max_samples, rounding_mode="floor").clamp_min(1)  # (R,)
    if bool((stride > 1).any()):
        rank = keep.cumsum(1, dtype=torch.int32) - 1  # int32: at most `candidates` per ray
        if perturb:
            phase = (torch.rand(r, generator=generator).to(dev) * stride.to(torch.float32)).long()
            phase = torch.minimum(phase, stride - 1)
        else:
            phase = torch.div(stride - 1, 2, rounding_mode="floor")
        s32, p32 = stride.to(torch.int32)[:, None], phase.to(torch.int32)[:, None]
        keep &= torch.remainder(rank + s32 - p32, s32) == 0
    rows, cols = keep.nonzero(as_tuple=True)  # row-major: by ray, then front to back
    counts = keep.sum(1)
    col = torch.arange(rows.numel(), device=dev) - (torch.cumsum(counts, 0) - counts).index_select(0, rows)
    k = int(counts.max()) if col.numel() else 0
    # index_select / masked_select: the same gathers as indexing, without its general machinery
    return Marched(ray=rows, col=col, z=z.masked_select(keep), dz=(dz * stride.to(dt)).index_select(0, rows), k=k,
                   candidates=r * candidates, strided=(stride > 1).index_select(0, rows))


@torch.no_grad()
def refine_strided(field, m: Marched, o: torch.Tensor, d: torch.Tensor, progress: float | None, fine: int,
                   perturb: bool, generator: torch.Generator | None) -> Marched:
    """Proposal resampling of the over-budget (strided) rays of ``m``.  Their samples are
    proposals, each standing for a bin [z - dz/2, z + dz/2]; the field's density at the
    proposals (no gradient) gives compositing weights (spread to the neighbouring bins by a
    3-tap max, with a floor of 1 % of the ray's mean weight).  ``fine + 1`` edges are drawn by
    inverse transform from the piecewise-constant pdf over the bins (stratified; the first and
    last at the ends of the ray's bins): the ``fine`` intervals between them tile the ray,
    narrow where the weight is, and each becomes one sample at its midpoint with the interval
    as its step.  Rays within budget keep their samples.  Returns the new set, front to back."""
    r = o.shape[0]
    dev, dt = o.device, o.dtype
    sel = m.strided.nonzero(as_tuple=True)[0]
    if fine <= 0 or sel.numel() == 0:
        return m
    ray_p, col_p, z_p, dz_p = m.ray[sel], m.col[sel], m.z[sel], m.dz[sel]
    k = m.k
    sigma = field.density(o.index_select(0, ray_p) + z_p[:, None] * d.index_select(0, ray_p), progress).to(dt)
    delta = _pad(dz_p * d.norm(dim=-1).index_select(0, ray_p), ray_p, col_p, r, k)
    alpha, trans = alpha_and_transmittance(_pad(sigma, ray_p, col_p, r, k), delta)
    valid = _pad(torch.ones_like(z_p), ray_p, col_p, r, k)
    w = alpha * trans
    w = spread_weights(w)  # the floor below keeps every bin reachable
    w = (w + 0.01 * (w.sum(-1, keepdim=True) / valid.sum(-1, keepdim=True).clamp_min(1)) + 1e-8) * valid
    strided_rays = torch.unique(ray_p)
    rs = strided_rays.numel()
    pdf = w[strided_rays]
    pdf = pdf / pdf.sum(-1, keepdim=True)
    cdf = torch.cat([torch.zeros_like(pdf[:, :1]), pdf.cumsum(-1)], -1)  # (Rs, K + 1)
    j = torch.arange(1, fine, device=dev, dtype=dt)
    if perturb:
        u = (j + torch.rand(rs, fine - 1, generator=generator).to(dev, dt) - 0.5) / fine
    else:
        u = (j / fine).expand(rs, fine - 1)
    n_bins = valid[strided_rays].sum(-1, keepdim=True).long()  # (Rs, 1)
    zc = _pad(z_p, ray_p, col_p, r, k)[strided_rays]
    dzc = _pad(dz_p, ray_p, col_p, r, k)[strided_rays]
    b, frac = quantile_bins(cdf, pdf, u, n_bins - 1)
    inner = torch.gather(zc, 1, b) + (frac - 0.5) * torch.gather(dzc, 1, b)
    first = zc[:, :1] - 0.5 * dzc[:, :1]
    last_col = n_bins - 1
    last = torch.gather(zc, 1, last_col) + 0.5 * torch.gather(dzc, 1, last_col)
    edges = torch.cat([first, inner, last], -1)  # (Rs, fine + 1), sorted
    z_f = 0.5 * (edges[:, 1:] + edges[:, :-1])
    dz_f = (edges[:, 1:] - edges[:, :-1]).clamp_min(0.0)
    keep = ~m.strided
    ray = torch.cat([m.ray[keep], strided_rays[:, None].expand(rs, fine).reshape(-1)])
    z = torch.cat([m.z[keep], z_f.reshape(-1)])
    dz = torch.cat([m.dz[keep], dz_f.reshape(-1)])
    order = torch.argsort(ray, stable=True)  # rays within budget come first: regroup by ray
    ray, z, dz = ray[order], z[order], dz[order]
    counts = torch.bincount(ray, minlength=r)
    start = torch.cumsum(counts, 0) - counts
    col = torch.arange(ray.numel(), device=dev) - start[ray]
    return Marched(ray=ray, col=col, z=z, dz=dz, k=int(counts.max()), candidates=m.candidates, strided=None)


def column_chunks(col: torch.Tensor, chunk: int) -> list[torch.Tensor]:
    """The indices (ascending) of the samples at positions ``col`` (M,) in [0, chunk),
    [chunk, 2 chunk), ...: one sort instead of a pass over every sample per chunk."""
    if col.numel() == 0:
        return []
    group = torch.div(col, chunk, rounding_mode="floor")
    order = torch.argsort(group, stable=True)
    return list(torch.split(order, torch.bincount(group).tolist()))


def _pad(values: torch.Tensor, ray: torch.Tensor, col: torch.Tensor, r: int, k: int) -> torch.Tensor:
    """Scatter per-sample values (M, ...) into a zero (R, K, ...) tensor (differentiable)."""
    out = values.new_zeros((r, k) + tuple(values.shape[1:]))
    return out.index_put((ray, col), values)


def render_rays_occupancy(
    field, rays: Rays, occupancy: OccupancyGrid | None = None, progress: float | None = None,
    perturb: bool = False, generator: torch.Generator | None = None, with_transient: bool = True,
    beta_min: float = 0.1, coarse_only: bool = False, candidates: int | None = None,
    max_samples: int | None = None, termination: float | None = None, chunk: int | None = None,
    fine_samples: int | None = None, distortion_weight: float | None = None, stats: dict | None = None,
) -> RenderOutput:
    """Render R rays with occupancy-grid sampling and early termination (module doc).

    ``occupancy`` defaults to ``field.occupancy`` (None: every cell occupied); ``candidates``
    / ``max_samples`` / ``termination`` / ``chunk`` default to the grid's config (or
    :class:`OccupancyConfig`'s defaults).  ``coarse_only``: density only (depth and opacity;
    rgb zeros).  Returns a :class:`~wscloc.nerf.render.RenderOutput`; its
    ``transient_sigma`` holds the evaluated samples' transient densities flat (M,), so its
    mean is over real samples.  ``stats`` (a dict), if given, receives ``samples`` (field
    evaluations), ``marched`` (samples chosen before early termination), ``candidates``."""
    occ = getattr(field, "occupancy", None) if occupancy is None else occupancy
    cfg = occ.cfg if occ is not None else OccupancyConfig()
    candidates = cfg.candidates if candidates is None else candidates
    max_samples = cfg.max_samples if max_samples is None else max_samples
    termination = cfg.termination if termination is None else termination
    chunk = cfg.chunk if chunk is None else chunk
    fine_samples = cfg.fine_samples if fine_samples is None else fine_samples
    distortion_weight = cfg.distortion_weight if distortion_weight is None else distortion_weight

    rays, dnorm, vdir = rays_for_field(field, rays)
    o, d = rays.origins.detach(), rays.dirs.detach()
    m = march(occ, o, d, rays.near, rays.far, candidates, max_samples, perturb, generator)
    n_proposals = int(m.strided.sum()) if fine_samples > 0 else 0
    if n_proposals:
        m = refine_strided(field, m, o, d, progress, fine_samples, perturb, generator)
    idx, values = _evaluate_samples(field, rays, vdir, dnorm, m, progress, with_transient, coarse_only,
                                    termination, chunk)
    if stats is not None or occ is not None:
        st = {"rays": len(rays), "samples": int(idx.numel()), "marched": int(m.ray.numel()),
              "candidates": m.candidates, "proposals": n_proposals, "lattice_reads": 0}
        if stats is not None:
            stats.update(st)
        if occ is not None:
            occ.last_stats = st
    out, (w_s, z_pad, delta) = _composite_samples(m, idx, values, rays, dnorm, with_transient, beta_min, coarse_only)
    if not coarse_only and distortion_weight > 0 and torch.is_grad_enabled() and out.rgb.requires_grad:
        t_mid = (z_pad * dnorm[:, None]).detach()  # distance along the ray (normalised units)
        dist = distortion(w_s, t_mid, delta.detach())
        out.distortion = dist.detach()  # (an extra attribute, for logging)
        out.rgb = _AddToLoss.apply(out.rgb, dist, float(distortion_weight))
    return out


def _evaluate_samples(field, rays: Rays, vdir: torch.Tensor, dnorm: torch.Tensor, m: Marched,
                      progress: float | None, with_transient: bool, coarse_only: bool, termination: float,
                      chunk: int) -> tuple[torch.Tensor, dict]:
    """The field at the marched samples ``m``, ``chunk`` samples per ray at a time, front to
    back; after each chunk a ray whose static optical depth so far exceeds -log(termination)
    stops (early ray termination; ``termination`` 0: every sample).  Returns the indices into
    ``m`` of the evaluated samples (M,) and their outputs: ``sigma`` (M,), and unless
    ``coarse_only`` ``rgb`` (M, 3) and, from a transient head, ``ts`` / ``trgb`` / ``beta``."""
    o, d = rays.origins, rays.dirs
    app, trn, tim = rays.appearance, rays.transient, rays.time_code
    delta_all = m.dz * dnorm.detach()[m.ray]  # world length of each sample's interval (no grad)
    max_tau = -math.log(termination) if termination > 0 else math.inf
    tau_acc = torch.zeros(len(rays), dtype=o.dtype, device=o.device)  # static optical depth so far (no grad)
    parts: list[dict] = []
    for k, idx in enumerate(column_chunks(m.col, chunk if math.isfinite(max_tau) else max(m.k, 1))):
        if k > 0:
            idx = idx[tau_acc.index_select(0, m.ray.index_select(0, idx)) < max_tau]
        if idx.numel() == 0:
            if not bool((tau_acc < max_tau).any()):
                break
            continue
        ray = m.ray.index_select(0, idx)
        # differentiable in the poses
        x = o.index_select(0, ray) + m.z.index_select(0, idx)[:, None] * d.index_select(0, ray)
        if coarse_only:
            part = {"sigma": field.density(x, progress)}
        else:
            if getattr(field, "accepts_ray_index", False):  # per-ray codes, applied once per ray
                fo = field(x, vdir, app, trn, tim, progress, with_transient=with_transient, ray_index=ray)
            else:
                fo = field(x, vdir[ray], app[ray], trn[ray], tim[ray], progress, with_transient=with_transient)
            part = {"sigma": fo.sigma, "rgb": fo.rgb}
            if with_transient and fo.transient_sigma is not None:
                part.update(ts=fo.transient_sigma, trgb=fo.transient_rgb, beta=fo.transient_beta)
        part["idx"] = idx
        parts.append(part)
        if math.isfinite(max_tau):
            tau_acc = tau_acc.index_add(0, ray, part["sigma"].detach() * delta_all.index_select(0, idx))
    if parts:
        return torch.cat([p["idx"] for p in parts]), {key: torch.cat([p[key] for p in parts])
                                                      for key in parts[0] if key != "idx"}
    values = {"sigma": torch.zeros(0, dtype=o.dtype, device=o.device)}
    if not coarse_only:
        values["rgb"] = torch.zeros(0, 3, dtype=o.dtype, device=o.device)
    return torch.zeros(0, dtype=torch.long, device=o.device), values


def _composite_samples(m: Marched, idx: torch.Tensor, values: dict, rays: Rays, dnorm: torch.Tensor,
                       with_transient: bool, beta_min: float, coarse_only: bool):
    """NeRF-W compositing of the evaluated samples ``idx`` of ``m`` (outputs ``values``), each
    with its interval as its step.  Returns the RenderOutput and, padded to (R, K), the static
    weights, camera depths and interval lengths (for the distortion prior)."""
    r, k = len(rays), max(m.k, 1)
    ray, col = m.ray[idx], m.col[idx]
    z_pad = _pad(m.z[idx], ray, col, r, k)
    delta = _pad(m.dz[idx] * dnorm[ray], ray, col, r, k)  # differentiable in the ray scale
    sigma_s = _pad(values["sigma"], ray, col, r, k)
    alpha_s, w_s, acc, depth = static_composite(sigma_s, delta, z_pad, rays.scale)
    padded = (w_s, z_pad, delta)
    if coarse_only:
        zeros = torch.zeros(r, 3, dtype=rays.origins.dtype, device=rays.origins.device)
        return RenderOutput(rgb=zeros, depth=depth, opacity=acc, depth_coarse=depth, opacity_coarse=acc), padded
    rgb_s = _pad(values["rgb"], ray, col, r, k)
    rgb_static = (w_s[..., None] * rgb_s).sum(1)
    out = RenderOutput(rgb=rgb_static, depth=depth, opacity=acc, depth_coarse=depth, opacity_coarse=acc,
                       rgb_static=rgb_static)
    if with_transient and "ts" in values:
        out.rgb, out.beta = transient_composite(alpha_s, rgb_s, sigma_s, _pad(values["ts"], ray, col, r, k),
                                                _pad(values["trgb"], ray, col, r, k),
                                                _pad(values["beta"], ray, col, r, k), delta, beta_min)
        out.transient_sigma = values["ts"]
    return out, padded


class _AddToLoss(torch.autograd.Function):
    """Identity on ``x`` whose backward also sends ``weight`` to ``extra`` (a scalar): any loss
    built from the output then optimises loss + weight * extra, without the caller knowing of
    ``extra``.  Used to add the distortion prior to the trainer's loss from inside the
    renderer; the trainer can add ``out.distortion`` explicitly instead (then set
    ``distortion_weight`` 0 here)."""

    @staticmethod
    def forward(ctx, x, extra, weight):
        ctx.weight = weight
        ctx.extra_shape = extra.shape
        return x.clone()

    @staticmethod
    def backward(ctx, grad):
        return grad, grad.new_full(ctx.extra_shape, ctx.weight), None


def render_rays_auto(
    field, rays: Rays, n_coarse: int, n_fine: int, progress: float | None = None, perturb: bool = False,
    generator: torch.Generator | None = None, with_transient: bool = True, beta_min: float = 0.1,
    coarse_only: bool = False, need_coarse_rgb: bool = True, inference: bool = False,
) -> RenderOutput:
    """Drop-in for ``wscloc.nerf.render.render_rays``: occupancy sampling when the field has
    an ``occupancy`` grid (``n_coarse`` / ``n_fine`` are then unused), else the hierarchical
    renderer.  In a training render (``field.training`` and gradients on) the grid's update
    schedule advances first (``OccupancyGrid.step``).  ``inference``: a render of a field that
    does not change under it, with no gradient, or with gradients to the rays only (the field's
    parameters frozen: a pose gradient through a frozen field's depth); with the grid's
    ``proposal_resolution`` the samples are then placed from the field's baked density
    (``wscloc.nerf.proposal``).  A perturbed (stochastic) render always samples as in training."""
    occ = getattr(field, "occupancy", None)
    if occ is None:
        out = render_rays(field, rays, n_coarse, n_fine, progress=progress, perturb=perturb, generator=generator,
                          with_transient=with_transient, beta_min=beta_min, coarse_only=coarse_only,
                          need_coarse_rgb=need_coarse_rgb)
    elif inference and occ.cfg.proposal_resolution and not perturb and getattr(field, "accepts_ray_index", False) \
            and (not torch.is_grad_enabled() or not any(p.requires_grad for p in field.parameters())):
        from .proposal import baked_density, render_rays_baked

        out = render_rays_baked(field, rays, baked_density(field, progress, occ.cfg.proposal_resolution),
                                occ.cfg.inference_proposals, occ.cfg.inference_samples, progress,
                                with_transient=with_transient, beta_min=beta_min, coarse_only=coarse_only)
    else:
        if occ.cfg.auto_update and field.training and torch.is_grad_enabled():
            occ.step(field, progress)
        out = render_rays_occupancy(field, rays, occ, progress=progress, perturb=perturb, generator=generator,
                                    with_transient=with_transient, beta_min=beta_min, coarse_only=coarse_only)
    background = getattr(field, "background", None)
    if background is not None and not coarse_only:
        d = rays.dirs.to(out.rgb.dtype)
        composite_background(out, background(d / d.norm(dim=-1, keepdim=True), rays.appearance))
    return out
