"""Inference renders of a frozen field: proposals from a baked density lattice.

Training renders (``wscloc.nerf.occupancy``) place samples by the occupancy grid and, on rays
over budget, by *proposals*: candidates whose field densities give compositing weights,
from which the samples are drawn.  Those densities must be field queries there, since the
field changes every step.  A frozen field does not change, so an image render
(``NerfRenderer.render``: view synthesis, the report, render-and-match) reads them from a
lattice instead:

* **The lattice.**  The field's density at the vertices of a ``resolution``^3 lattice over the
  cube [-1, 1]^3 (corner vertices at -1 and 1), set to zero at vertices in cells the occupancy
  grid marks empty (training renders never sample there, so the field is untrained there),
  stored as its logarithm and read by trilinear interpolation.  Density spans orders of
  magnitude across a surface; interpolating its log keeps the surface where it is, while
  interpolating the density smears it into the empty side.  It is computed once per field
  and progress (a fraction of a second at 128^3) and rebuilt when the field's parameters
  change, so a field still in training never reads a stale one.
* **Proposals.**  Each ray's segment inside the cube and [near, far] is cut into
  ``proposals`` equal bins; the lattice gives each bin centre a density, hence a compositing
  weight.  A lattice read costs a small fraction of a field query, and every ray has the same
  number, so the whole render is regular (R, S) tensors: no per-ray lists, gathers or scatters.
* **Samples.**  The bins' weights are spread to their neighbours by a 3-tap max and inverted
  as ``wscloc.nerf.occupancy.refine_strided`` does (``spread_weights``, ``quantile_bins``):
  the stretch from the first to the last bin holding light (weight above ``VISIBLE``; the
  whole segment on a ray that holds none) is cut into ``samples`` intervals of equal weight
  (with a floor of 1 % of the stretch's mean weight so no bin is unreachable), and each
  interval becomes one sample at its midpoint with the interval as its step.  Ending the
  stretch where the light ends matters: an
  interval reaching into empty space behind a surface puts its midpoint, and its share of the
  light, where the density is zero, and a solid surface then lets light through.  The field
  is evaluated at the samples (density zero in empty cells, as in training) and composited as
  NeRF-W does (``wscloc.nerf.render``).

Renders that carry a gradient to the camera (the pose stage's inter-frame loss, through
``NerfRenderer.depth_at``) read the lattice too while the field's parameters are frozen: the
samples sit at fixed depths, so the gradient flows through the field's densities there, as in
the training renderer.  A field in training never reads it with gradients on.

``benchmarks/nerf_speed.py --inference`` measures the trade against rendering as trained
(rays per second, test-view PSNR); docs/BENCHMARKS.md has the figures.
"""

from __future__ import annotations

import torch

from .grid_field import dense_lookup
from .occupancy import quantile_bins, ray_segment, spread_weights
from .render import RenderOutput, Rays, rays_for_field, static_composite, transient_composite

VISIBLE = 1e-4  # a bin whose compositing weight (share of the ray's light) is below this is empty
DENSITY_FLOOR = 1e-4  # lattice densities below this are stored as it: far below what a weight can see


class BakedDensity:
    """log density of ``field`` at the vertices of a ``resolution``^3 lattice (``align_corners``
    layout), zero density where ``occupancy`` (if given and active) marks the cell empty."""

    def __init__(self, field, progress: float | None, resolution: int, occupancy=None, batch: int = 65536):
        dev = next(field.parameters()).device
        lin = torch.linspace(-1.0, 1.0, resolution, device=dev)
        zz, yy, xx = torch.meshgrid(lin, lin, lin, indexing="ij")
        pts = torch.stack([xx, yy, zz], -1).reshape(-1, 3)
        with torch.no_grad():
            sigma = torch.cat([field.density(pts[i:i + batch], progress).float() for i in range(0, pts.shape[0], batch)])
            if occupancy is not None and occupancy.active:
                sigma = torch.where(occupancy.occupied(pts), sigma, torch.zeros_like(sigma))
        self.log_sigma = sigma.clamp_min(DENSITY_FLOOR).log().reshape(1, resolution, resolution, resolution)
        self.resolution = resolution
        self.atlas = dev.type == "cpu"  # the 2-D lookup is the faster one on CPU (grid_field's module doc)

    def density(self, x: torch.Tensor) -> torch.Tensor:
        """Density (N,) at points x (N, 3)."""
        return dense_lookup(self.log_sigma, x.float(), self.atlas)[0].exp().to(x.dtype)


def _parameter_key(field, progress: float | None, resolution: int) -> tuple:
    # in-place updates (optimiser steps, load_state_dict) bump a tensor's version counter
    return (resolution, progress, tuple((id(p), p._version) for p in field.parameters()),
            tuple((id(b), b._version) for b in field.occupancy.buffers()))


def baked_density(field, progress: float | None, resolution: int) -> BakedDensity:
    """The field's :class:`BakedDensity`, cached on its occupancy grid while the field, its
    occupancy and ``progress`` stay the same."""
    occ = field.occupancy
    key = _parameter_key(field, progress, resolution)
    cached = occ.__dict__.get("_baked")
    if cached is None or cached[0] != key:
        with torch.inference_mode(False):  # normal tensors: usable in and out of inference mode
            cached = (key, BakedDensity(field, progress, resolution, occ))
        occ.__dict__["_baked"] = cached
    return cached[1]


@torch.no_grad()
def place_samples(baked: BakedDensity, o: torch.Tensor, d: torch.Tensor, near: torch.Tensor, far: torch.Tensor,
                  proposals: int, samples: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Camera depths z (R, S) and steps dz (R, S) of ``samples`` samples per ray o + z d
    (module doc).  A ray that misses the cube gets zero steps (it adds nothing)."""
    r = o.shape[0]
    dev, dt = o.device, o.dtype
    z0, length = ray_segment(o, d, near, far)
    bin_len = length / proposals  # (R,)
    zc = z0[:, None] + (torch.arange(proposals, device=dev, dtype=dt) + 0.5) * bin_len[:, None]  # (R, P)
    x = o[:, None, :] + zc[..., None] * d[:, None, :]
    sigma = baked.density(x.reshape(-1, 3)).reshape(r, proposals)
    tau = sigma * (bin_len * d.norm(dim=-1))[:, None]
    trans = torch.exp(-(tau.cumsum(-1) - tau))
    w = (1.0 - torch.exp(-tau)) * trans
    w = spread_weights(w)
    # the samples tile the stretch from the first to the last bin holding light (the whole
    # segment on a ray that holds none): an interval reaching into empty space beyond it would
    # put its midpoint, and with it the interval's share of the light, where nothing is
    seen = w > VISIBLE
    hit = seen.any(-1)
    bins = torch.arange(proposals, device=dev)
    first = torch.where(hit, torch.where(seen, bins, proposals).amin(-1), 0)
    last = torch.where(hit, torch.where(seen, bins, -1).amax(-1), proposals - 1)
    inside = (bins >= first[:, None]) & (bins <= last[:, None])
    w = torch.where(inside, w, 0.0)
    w = w + torch.where(inside, 0.01 * w.sum(-1, keepdim=True) / (last - first + 1)[:, None], 0.0) + 1e-12 * inside
    pdf = w / w.sum(-1, keepdim=True)
    cdf = torch.cat([torch.zeros_like(pdf[:, :1]), pdf.cumsum(-1)], -1)  # (R, P + 1)
    # ``samples + 1`` edges: the stretch's ends and samples - 1 inner quantiles
    u = (torch.arange(1, samples, device=dev, dtype=dt) / samples).expand(r, samples - 1)
    b, frac = quantile_bins(cdf, pdf, u)
    inner = z0[:, None] + (b.to(dt) + frac) * bin_len[:, None]
    lo = z0 + first.to(dt) * bin_len
    hi = z0 + (last + 1).to(dt) * bin_len
    edges = torch.cat([lo[:, None], torch.maximum(torch.minimum(inner, hi[:, None]), lo[:, None]), hi[:, None]], -1)
    return 0.5 * (edges[:, 1:] + edges[:, :-1]), (edges[:, 1:] - edges[:, :-1]).clamp_min(0.0)


def render_rays_baked(field, rays: Rays, baked: BakedDensity, proposals: int, samples: int, progress: float | None,
                      with_transient: bool = True, beta_min: float = 0.1, coarse_only: bool = False,
                      stats: dict | None = None) -> RenderOutput:
    """Render R rays of a frozen field (module doc).  The samples are placed without
    gradient, at fixed depths along each ray, so gradients to the rays (a camera pose) flow
    through the field's values at the samples, as in the training renderer.  The same outputs as
    ``render_rays_occupancy``: ``rgb_coarse`` None, the coarse depth and opacity repeat the
    fine ones; ``stats`` as there (``lattice_reads``: proposals read from the lattice)."""
    rays, dnorm, vdir = rays_for_field(field, rays)
    o, d = rays.origins, rays.dirs
    r = o.shape[0]
    z, dz = place_samples(baked, o, d, rays.near, rays.far, proposals, samples)
    x = (o[:, None, :] + z[..., None] * d[:, None, :]).reshape(-1, 3)
    delta = dz * dnorm[:, None]
    occ = field.occupancy
    empty = ~occ.occupied(x.detach()) if occ.active else None
    occ.last_stats = {"rays": r, "samples": r * samples, "marched": r * samples, "candidates": 0, "proposals": 0,
                      "lattice_reads": r * proposals}
    if stats is not None:
        stats.update(occ.last_stats)
    if coarse_only:
        values = {"sigma": field.density(x, progress)}
    else:
        fo = field(x, vdir, rays.appearance, rays.transient, rays.time_code, progress, with_transient=with_transient,
                   ray_index=samples)
        values = {"sigma": fo.sigma, "rgb": fo.rgb}
        if with_transient and fo.transient_sigma is not None:
            values.update(ts=fo.transient_sigma, trgb=fo.transient_rgb, beta=fo.transient_beta)
    if empty is not None:  # as training renders: nothing in cells the occupancy grid skips
        for key in ("sigma", "ts"):
            if key in values:
                values[key] = values[key].masked_fill(empty, 0.0)
    sigma_s = values["sigma"].reshape(r, samples)
    alpha_s, w_s, acc, depth = static_composite(sigma_s, delta, z, rays.scale)
    if coarse_only:
        zeros = torch.zeros(r, 3, dtype=o.dtype, device=o.device)
        return RenderOutput(rgb=zeros, depth=depth, opacity=acc, depth_coarse=depth, opacity_coarse=acc)
    rgb_s = values["rgb"].reshape(r, samples, 3)
    rgb_static = (w_s[..., None] * rgb_s).sum(1)
    out = RenderOutput(rgb=rgb_static, depth=depth, opacity=acc, depth_coarse=depth, opacity_coarse=acc,
                       rgb_static=rgb_static)
    if "ts" in values:
        out.rgb, out.beta = transient_composite(alpha_s, rgb_s, sigma_s, values["ts"].reshape(r, samples),
                                                values["trgb"].reshape(r, samples, 3),
                                                values["beta"].reshape(r, samples), delta, beta_min)
        out.transient_sigma = values["ts"]
    return out


__all__ = ["BakedDensity", "baked_density", "place_samples", "render_rays_baked"]
