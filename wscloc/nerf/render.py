"""Rays from sim(3) cameras, sampling along rays, NeRF-W volume rendering, coarse-to-fine
hierarchical sampling and depth.

Cameras and the per-frame scale
--------------------------------
A camera is a sim(3) camera-to-world matrix in normalised scene coordinates,
c2w = [[s R, t], [0, 1]].  A pixel's camera-frame ray is d_cam = (x, y, 1) (unit z), and the
sample at camera depth z is the world point  t + z * (s R d_cam).  Sampling happens in camera
units, z in [near, far]: so a camera's depth range, its sample spacing in the world (s dz) and
its depth all scale with s, exactly as the similarity maps its camera frame into the world.
Rendered depth is returned as *world* z-depth (s * z, normalised units): a point on the
surface is X = t + depth * R d_cam, with the rotation R alone, so a consumer that only has an
SE(3) pose (stage 4) back-projects correctly.

Compositing (NeRF-W): with static density sigma_s, transient density sigma_t, delta the world
length of a sample interval, T_k = exp(-sum_{j<k} (sigma_s + sigma_t)_j delta_j),
  C = sum_k T_k (alpha_s,k c_s,k + alpha_t,k c_t,k),   beta = beta_min + sum_k T_k alpha_t,k beta_k,
with alpha = 1 - exp(-sigma delta).  The static-only image and the depth use sigma_s alone.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch

from .field import RadianceField


@dataclass
class Rays:
    """A batch of R rays with their conditioning codes (all on the field's device).

    origins (R, 3), dirs (R, 3) = s R d_cam (not unit), scale (R,) the camera's sim(3) scale
    s, near / far (R,) in camera units, appearance (R, A), transient (R, T), time_code (R, E).
    """

    origins: torch.Tensor
    dirs: torch.Tensor
    scale: torch.Tensor
    near: torch.Tensor
    far: torch.Tensor
    appearance: torch.Tensor
    transient: torch.Tensor
    time_code: torch.Tensor

    def __len__(self) -> int:
        return self.origins.shape[0]

    def subset(self, sl) -> "Rays":
        return Rays(*(getattr(self, k)[sl] for k in self.__dataclass_fields__))

    def to(self, dtype: torch.dtype) -> "Rays":
        return Rays(*(getattr(self, k).to(dtype) for k in self.__dataclass_fields__))


def camera_rays(c2w: torch.Tensor, xy: torch.Tensor, scale: torch.Tensor | None = None):
    """World rays of camera-frame points.  c2w: (R, 4, 4) sim(3) (scale inside the rotation
    block), xy: (R, 2) normalised camera coordinates.  Returns origins (R, 3), dirs (R, 3) =
    (s R) (x, y, 1), both in c2w's dtype (float64 for pose gradients)."""
    d_cam = torch.cat([xy.to(c2w.dtype), torch.ones_like(xy[..., :1], dtype=c2w.dtype)], -1)
    dirs = (c2w[..., :3, :3] @ d_cam[..., None])[..., 0]
    return c2w[..., :3, 3], dirs


def stratified_depths(near: torch.Tensor, far: torch.Tensor, n: int, perturb: bool,
                      generator: torch.Generator | None) -> torch.Tensor:
    """(R,) near / far -> (R, n) sorted camera depths, one per equal bin (jittered in its bin
    when ``perturb``, else the bin centre)."""
    r = near.shape[0]
    u = torch.rand(r, n, generator=generator, dtype=torch.float32).to(near.device, near.dtype) if perturb \
        else torch.full((r, n), 0.5, device=near.device, dtype=near.dtype)
    steps = (torch.arange(n, device=near.device, dtype=near.dtype) + u) / n
    return near[:, None] + (far - near)[:, None] * steps


def sample_pdf(bins: torch.Tensor, weights: torch.Tensor, n: int, perturb: bool,
               generator: torch.Generator | None) -> torch.Tensor:
    """Inverse-transform sampling of ``n`` depths per ray from the piecewise-constant pdf
    ``weights`` (R, B) over bin edges ``bins`` (R, B + 1).  Returns (R, n), no gradient."""
    weights = weights.detach() + 1e-5
    pdf = weights / weights.sum(-1, keepdim=True)
    cdf = torch.cat([torch.zeros_like(pdf[:, :1]), torch.cumsum(pdf, -1)], -1)
    r = bins.shape[0]
    if perturb:
        u = torch.rand(r, n, generator=generator, dtype=torch.float32).to(bins.device, bins.dtype)
    else:
        u = ((torch.arange(n, device=bins.device, dtype=bins.dtype) + 0.5) / n).expand(r, n)
    u = u.contiguous()
    idx = torch.searchsorted(cdf.contiguous(), u, right=True)
    lo = (idx - 1).clamp(0, bins.shape[1] - 1)
    hi = idx.clamp(0, bins.shape[1] - 1)
    c0, c1 = torch.gather(cdf, 1, lo), torch.gather(cdf, 1, hi)
    b0, b1 = torch.gather(bins, 1, lo), torch.gather(bins, 1, hi)
    den = torch.where(c1 - c0 < 1e-5, torch.ones_like(c1), c1 - c0)
    return (b0 + (u - c0) / den * (b1 - b0)).detach()


def _intervals(z: torch.Tensor, far: torch.Tensor) -> torch.Tensor:
    """Camera-depth length of each sample's interval (R, S): distance to the next sample, the
    last one to ``far`` (at least the mean spacing)."""
    dz = z[:, 1:] - z[:, :-1]
    last = torch.maximum(far[:, None] - z[:, -1:], dz.mean(-1, keepdim=True) if dz.shape[1] else far[:, None] * 0)
    return torch.cat([dz, last], -1)


def rays_for_field(field: RadianceField, rays: Rays) -> tuple[Rays, torch.Tensor, torch.Tensor]:
    """The rays in the field's compute dtype (ray geometry may arrive in float64 for pose
    gradients, which flow through the cast), the length of each direction (R,) -- the world
    length of one unit of camera depth -- and the unit view directions (R, 3)."""
    rays = rays.to(next(field.parameters()).dtype)
    dnorm = rays.dirs.norm(dim=-1)
    return rays, dnorm, rays.dirs / dnorm[:, None]


def alpha_and_transmittance(sigma: torch.Tensor, delta: torch.Tensor):
    """alpha (R, S) and transmittance before each sample (R, S) from densities and interval
    lengths (R, S)."""
    tau = sigma * delta
    alpha = 1.0 - torch.exp(-tau)
    trans = torch.exp(-torch.cumsum(torch.cat([torch.zeros_like(tau[:, :1]), tau[:, :-1]], -1), -1))
    return alpha, trans


def static_composite(sigma: torch.Tensor, delta: torch.Tensor, z: torch.Tensor, scale: torch.Tensor):
    """Compositing of static densities sigma (R, S) over intervals delta (R, S) at camera
    depths z (R, S) of cameras with sim(3) scale (R,): alpha (R, S), weights (R, S), opacity
    (R,) and world z-depth (R,) (see the module doc)."""
    alpha, trans = alpha_and_transmittance(sigma, delta)
    w = alpha * trans
    acc = w.sum(-1)
    depth = (w * z).sum(-1) / acc.clamp_min(1e-6) * scale
    return alpha, w, acc, depth


def transient_composite(alpha_s: torch.Tensor, rgb_s: torch.Tensor, sigma_s: torch.Tensor, sigma_t: torch.Tensor,
                        rgb_t: torch.Tensor, beta_t: torch.Tensor, delta: torch.Tensor, beta_min: float):
    """NeRF-W's static + transient composite (module doc): colour (R, 3) and uncertainty beta
    (R,) from the static alpha (R, S) and colour (R, S, 3), the static and transient densities
    (R, S), the transient colour (R, S, 3) and raw beta (R, S)."""
    alpha_t = 1.0 - torch.exp(-sigma_t * delta)
    _, trans = alpha_and_transmittance(sigma_s + sigma_t, delta)
    rgb = (trans[..., None] * (alpha_s[..., None] * rgb_s + alpha_t[..., None] * rgb_t)).sum(1)
    beta = beta_min + (trans * alpha_t * beta_t).sum(-1)
    return rgb, beta


@dataclass
class RenderOutput:
    """Per ray (R, ...).  Depths are world z-depths in normalised units (see module doc)."""

    rgb: torch.Tensor  # (R, 3) fine composite (static + transient when present)
    depth: torch.Tensor  # (R,) static fine depth (expected depth of the visible surface)
    opacity: torch.Tensor  # (R,) static fine accumulated opacity
    rgb_coarse: Optional[torch.Tensor] = None  # (R, 3) or None
    depth_coarse: Optional[torch.Tensor] = None  # (R,)
    opacity_coarse: Optional[torch.Tensor] = None
    rgb_static: Optional[torch.Tensor] = None  # (R, 3) static-only fine composite
    beta: Optional[torch.Tensor] = None  # (R,) beta_min + composited beta (transient on)
    transient_sigma: Optional[torch.Tensor] = None  # (R, S) fine transient densities


def _expand(code: torch.Tensor, s: int) -> torch.Tensor:
    """Per-ray codes (R, D) -> per-sample (R * s, D)."""
    return code[:, None, :].expand(-1, s, -1).reshape(code.shape[0] * s, code.shape[-1])


def render_rays(
    field: RadianceField, rays: Rays, n_coarse: int, n_fine: int, progress: float | None = None,
    perturb: bool = False, generator: torch.Generator | None = None, with_transient: bool = True,
    beta_min: float = 0.1, coarse_only: bool = False, need_coarse_rgb: bool = True,
) -> RenderOutput:
    """Render R rays: stratified coarse samples through the base network, ``n_fine`` more
    from the coarse weights, the fine (middle + top) networks on all coarse + fine samples.

    ``coarse_only``: only the base network's density (depth and opacity; rgb is zeros) -- the
    cheap path for depth renders.  The field's dtype decides the compute dtype; ray geometry
    may arrive in float64 (pose gradients flow through the cast).
    """
    rays, dnorm, vdir = rays_for_field(field, rays)
    o, d, scale, near, far = rays.origins, rays.dirs, rays.scale, rays.near, rays.far
    app, trn, tim = rays.appearance, rays.transient, rays.time_code
    r = o.shape[0]

    z_c = stratified_depths(near, far, n_coarse, perturb, generator)
    x_c = o[:, None, :] + z_c[..., None] * d[:, None, :]
    delta_c = _intervals(z_c, far) * dnorm[:, None]
    vdir_c = vdir[:, None, :].expand(-1, n_coarse, -1).reshape(-1, 3)
    if coarse_only or not need_coarse_rgb:
        sigma_c = field.density(x_c.reshape(-1, 3), progress).reshape(r, n_coarse)
        rgb_c = None
    else:
        co = field.coarse(x_c.reshape(-1, 3), vdir_c, _expand(app, n_coarse), _expand(tim, n_coarse), progress)
        sigma_c = co.sigma.reshape(r, n_coarse)
        rgb_c = None if co.rgb is None else co.rgb.reshape(r, n_coarse, 3)
    _, w_c, acc_c, depth_c = static_composite(sigma_c, delta_c, z_c, scale)
    out_rgb_c = None if rgb_c is None else (w_c[..., None] * rgb_c).sum(1)
    if coarse_only:
        zeros = torch.zeros(r, 3, dtype=o.dtype, device=o.device)
        return RenderOutput(rgb=zeros, depth=depth_c, opacity=acc_c, rgb_coarse=out_rgb_c,
                            depth_coarse=depth_c, opacity_coarse=acc_c)

    # hierarchical sampling: bin edges are midpoints between coarse samples
    if n_fine > 0:
        mids = 0.5 * (z_c[:, 1:] + z_c[:, :-1])
        edges = torch.cat([near[:, None], mids, far[:, None]], -1)
        z_f = sample_pdf(edges, w_c, n_fine, perturb, generator)
        z, _ = torch.sort(torch.cat([z_c.detach(), z_f], -1), -1)
    else:
        z = z_c
    s = z.shape[1]
    x = o[:, None, :] + z[..., None] * d[:, None, :]
    delta = _intervals(z, far) * dnorm[:, None]
    vdir_f = vdir[:, None, :].expand(-1, s, -1).reshape(-1, 3)
    fo = field(x.reshape(-1, 3), vdir_f, _expand(app, s), _expand(trn, s), _expand(tim, s), progress,
               with_transient=with_transient)
    sigma_s = fo.sigma.reshape(r, s)
    rgb_s = fo.rgb.reshape(r, s, 3)
    alpha_s, w_s, acc, depth = static_composite(sigma_s, delta, z, scale)
    rgb_static = (w_s[..., None] * rgb_s).sum(1)
    out = RenderOutput(rgb=rgb_static, depth=depth, opacity=acc, rgb_coarse=out_rgb_c, depth_coarse=depth_c,
                       opacity_coarse=acc_c, rgb_static=rgb_static)
    if with_transient and fo.transient_sigma is not None:
        sigma_t = fo.transient_sigma.reshape(r, s)
        out.rgb, out.beta = transient_composite(alpha_s, rgb_s, sigma_s, sigma_t, fo.transient_rgb.reshape(r, s, 3),
                                                fo.transient_beta.reshape(r, s), delta, beta_min)
        out.transient_sigma = sigma_t
    return out
