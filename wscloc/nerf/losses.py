"""The training losses of WFT-NeRF and the PSNR the colour loss is reported as.

* :func:`nerfw_loss` -- NeRF-W's colour loss with the transient uncertainty (the paper's loss);
* :func:`keypoint_reprojection_loss` -- beyond the paper: a matched keypoint's rendered depth,
  back-projected and projected into the matched frame, should land on the match;
* :func:`epipolar_loss` -- beyond the paper: the Sampson error of every verified match under
  the current poses (needs no depth);
* :func:`distortion` -- mip-NeRF 360's distortion prior on the sample weights (grid backend).
"""

from __future__ import annotations

import torch

from ..geometry import hat
from .render import RenderOutput, Rays


def nerfw_loss(out: RenderOutput, target: torch.Tensor, coarse_weight: float = 1.0,
               transient_weight: float = 0.01) -> dict:
    """NeRF-W loss terms (each a scalar tensor) and their sum ``total``.

    fine: mean((c_hat - c)^2 / (2 beta^2)) + 3 + mean(log beta) + 0.01 mean(sigma_t) when the
    transient head is on, else mean((c_hat - c)^2) / 2 (beta = 1); coarse:
    ``coarse_weight`` * mean((c_coarse - c)^2) / 2 when the base network renders colour.
    (NeRF-W's 3 keeps the loss positive; it has no gradient.)
    """
    terms: dict[str, torch.Tensor] = {}
    target = target.to(out.rgb.dtype)
    if out.beta is not None:
        beta = out.beta
        terms["colour"] = (((out.rgb - target) ** 2).sum(-1) / (2 * beta ** 2)).mean() / 3.0
        terms["log_beta"] = 3.0 + torch.log(beta).mean()
        terms["transient_density"] = transient_weight * out.transient_sigma.mean()
    else:
        terms["colour"] = 0.5 * ((out.rgb - target) ** 2).mean()
    if out.rgb_coarse is not None and coarse_weight > 0:
        terms["coarse"] = coarse_weight * 0.5 * ((out.rgb_coarse - target) ** 2).mean()
    terms["total"] = sum(terms.values())
    return terms


def psnr(rgb: torch.Tensor, target: torch.Tensor) -> float:
    mse = float(((rgb.detach().float() - target.float()) ** 2).mean())
    return float("inf") if mse <= 0 else -10.0 * torch.log10(torch.tensor(mse)).item()


def keypoint_reprojection_loss(rays: Rays, out: RenderOutput, partner: torch.Tensor, partner_xy: torch.Tensor,
                               c2w_all: torch.Tensor, focal: torch.Tensor, huber_px: float) -> torch.Tensor | None:
    """Mean Huber reprojection error (pixels) of the keypoint rays with a match: the point at
    the rendered depth, seen from the matched frame, against the match.

    partner (R,) long: the frame of each ray's match (-1: none); partner_xy (R, 2): the match in
    normalised camera coordinates; c2w_all (F, 4, 4) sim(3) poses; focal (F,) pixels per
    normalised unit.  Only rays the field already sees as opaque (opacity > 0.5) count, so an
    empty field's depth does not pull the poses.  None when no ray qualifies."""
    sel = partner >= 0
    if not bool(sel.any()):
        return None
    sel &= out.opacity.detach() > 0.5
    if not bool(sel.any()):
        return None
    o, d, s = rays.origins[sel], rays.dirs[sel], rays.scale[sel]
    X = o + (out.depth[sel].to(o.dtype) / s)[:, None] * d
    j = partner[sel]
    Pj = c2w_all[j]
    M = Pj[:, :3, :3]
    sj2 = (M * M).sum((-1, -2)) / 3.0  # s_j^2
    pc = (M.transpose(-1, -2) @ (X - Pj[:, :3, 3])[..., None])[..., 0] / sj2[:, None]
    ok = pc[:, 2] > 1e-6
    if not bool(ok.any()):
        return None
    xy = pc[ok, :2] / pc[ok, 2:]
    res = (xy - partner_xy[sel][ok]) * focal[j[ok]][:, None]
    hub = torch.nn.functional.huber_loss(res, torch.zeros_like(res), delta=huber_px, reduction="none").sum(-1)
    return hub.mean()


def epipolar_loss(c2w_all: torch.Tensor, i: torch.Tensor, j: torch.Tensor, xi: torch.Tensor, xj: torch.Tensor,
                  focal: torch.Tensor, huber_px: float) -> torch.Tensor:
    """Mean Huber Sampson distance (pixels) of verified matches under the current poses:
    x_j^T E x_i = 0 with E = [t]x R of the rigid motion from frame i to frame j.

    i, j (M,) long: the frames of each match; xi, xj (M, 2): its normalised camera coordinates
    there; c2w_all (F, 4, 4) sim(3) poses (their scale is dropped: it does not change the
    epipolar geometry); focal (F,) pixels per normalised unit."""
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
    dist = torch.sqrt(num / den.clamp_min(1e-18) + 1e-18) * (0.5 * (focal[i] + focal[j]))
    return torch.nn.functional.huber_loss(dist, torch.zeros_like(dist), delta=huber_px)


def distortion(w: torch.Tensor, t: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """mip-NeRF 360's distortion loss, mean over rays: for each ray
    sum_ij w_i w_j |t_i - t_j| + 1/3 sum_i w_i^2 delta_i, with the samples' weights w (R, K),
    midpoints t (R, K) sorted along each ray, and intervals delta (R, K) (padding: w = 0).
    Small when a ray's weight sits in one compact interval (a surface), large for fog.
    O(K) per ray: sum_ij w_i w_j |t_i - t_j| = 2 sum_i w_i (t_i W_<i - (wt)_<i)."""
    wt = w * t
    w_before = torch.cumsum(w, -1) - w
    wt_before = torch.cumsum(wt, -1) - wt
    inter = 2.0 * (w * (t * w_before - wt_before)).sum(-1)
    intra = (w ** 2 * delta).sum(-1) / 3.0
    return (inter + intra).mean()
