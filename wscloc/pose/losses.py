"""Losses of WFT-Pose: the regressors' pose losses and the inter-frame geometric loss.

Inter-frame loss (paper section III-B, eq. 9-11), for a pair of consecutive kept frames
(i, j = i + 1) with matched pixels X_i, X_j:

* d_i, d_j: z-depth rendered by the frozen radiance field at X_i, X_j from the regressor's
  predicted poses P_i, P_j (camera-to-world), so gradients reach the poses through the depth;
* C_i = d_i K^-1 [X_i, 1], C_j likewise: point clouds in their own cameras;
* P_(j,i) = P_j^-1 P_i maps camera-i coordinates to camera-j coordinates (paper: P_(i+1,i) =
  P_(i+1)^-1 P_i), so the gradient also flows through the relative pose;
* point loss: mean over matches of || C_j - P_(j,i) C_i || (the paper's "dist"; Euclidean),
  divided by the label scale so that it is unit free;
* KL( N(C_j) || N(P_(j,i) C_i) ) between Gaussians fitted to the two clouds (mean and
  covariance + eps I, eps relative to the label scale).

L_IF = point_weight * point + kl_weight * KL, averaged over pairs.  At the true poses with
exact depth and exact matches both terms are zero.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..geometry import pose_compose, pose_inverse


def quaternion_distance(q_pred, q_gt) -> torch.Tensor:
    """(B,) ||q - q_hat / |q_hat| ||_2 for unnormalised q_pred (B, 4) and unit q_gt (B, 4) (wxyz).
    q and -q are the same rotation, so each sample uses the nearer of +-q_gt (no hemisphere
    discontinuity)."""
    q_hat = q_pred / q_pred.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    q_gt = q_gt.to(q_hat)
    return torch.minimum((q_hat - q_gt).norm(dim=-1), (q_hat + q_gt).norm(dim=-1))


def weighted_pose_loss(dt, dr, rotation_weight: float = 1.0, log_vars: torch.Tensor | None = None) -> torch.Tensor:
    """Combine per-sample translation and rotation distances (B,).

    Fixed weighting (PoseNet, 2015): mean(dt + beta dr).  Learned weighting (``log_vars`` =
    (s_t, s_r), trained with the network; Kendall and Cipolla 2017, homoscedastic uncertainty):
    mean(dt) exp(-s_t) + s_t + mean(dr) exp(-s_r) + s_r, so no beta has to be tuned per scene."""
    if log_vars is None:
        return (dt + rotation_weight * dr.to(dt)).mean()
    s = log_vars.to(dt)
    return dt.mean() * torch.exp(-s[0]) + s[0] + dr.to(dt).mean() * torch.exp(-s[1]) + s[1]


def posenet_loss(t_pred, q_pred, t_gt, q_gt, rotation_weight: float = 1.0) -> torch.Tensor:
    """PoseNet loss, batch mean of ||t - t_hat||_2 + beta * ||q - q_hat / |q_hat| ||_2.

    t_*: (B, 3); q_pred: (B, 4) unnormalised wxyz; q_gt: (B, 4) unit wxyz (sign-invariant, see
    :func:`quaternion_distance`)."""
    dt = (t_pred - t_gt.to(t_pred)).norm(dim=-1)
    return weighted_pose_loss(dt, quaternion_distance(q_pred, q_gt), rotation_weight)


def dfnet_loss(raw12, R_gt, t_gt) -> torch.Tensor:
    """DFNet loss: MSE between the 12 regressed values and [R_gt | t_gt] (row-major 3x4).
    raw12: (B, 12); R_gt: (B, 3, 3); t_gt: (B, 3)."""
    target = torch.cat([R_gt, t_gt[..., None]], -1).reshape(-1, 12).to(raw12)
    return torch.mean((raw12 - target) ** 2)


def backproject(uv: torch.Tensor, depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Pixels (B, M, 2) with z-depth (B, M) -> camera-frame points (B, M, 3); K (3, 3) or (B, 3, 3)."""
    K = K.to(depth)
    if K.ndim == 2:
        K = K.expand(depth.shape[0], 3, 3)
    x = (uv[..., 0].to(depth) - K[:, None, 0, 2]) / K[:, None, 0, 0]
    y = (uv[..., 1].to(depth) - K[:, None, 1, 2]) / K[:, None, 1, 1]
    return torch.stack([x * depth, y * depth, depth], -1)


def relative_pose(c2w_i: torch.Tensor, c2w_j: torch.Tensor) -> torch.Tensor:
    """P_(j,i) = P_j^-1 P_i (B, 4, 4): camera-i coordinates -> camera-j coordinates."""
    return pose_compose(pose_inverse(c2w_j), c2w_i)


def fit_gaussian(points: torch.Tensor, weights: torch.Tensor, eps: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Weighted mean (B, 3) and covariance (B, 3, 3) (+ eps I) of clouds (B, M, 3), weights (B, M)."""
    w = weights / weights.sum(-1, keepdim=True).clamp_min(1e-12)
    mu = (w[..., None] * points).sum(1)
    d = points - mu[:, None]
    cov = torch.einsum("bm,bmi,bmj->bij", w, d, d)
    return mu, cov + eps * torch.eye(3, dtype=cov.dtype, device=cov.device)


def gaussian_kl(mu1, cov1, mu2, cov2) -> torch.Tensor:
    """KL( N(mu1, cov1) || N(mu2, cov2) ) for batches (B, k), (B, k, k) -> (B,)."""
    k = mu1.shape[-1]
    L2 = torch.linalg.cholesky(cov2)
    trace = torch.cholesky_solve(cov1, L2).diagonal(dim1=-2, dim2=-1).sum(-1)
    diff = (mu2 - mu1)[..., None]
    maha = (diff * torch.cholesky_solve(diff, L2)).sum((-2, -1))
    logdet2 = 2 * torch.log(L2.diagonal(dim1=-2, dim2=-1)).sum(-1)
    logdet1 = torch.linalg.slogdet(cov1)[1]
    return 0.5 * (trace + maha - k + logdet2 - logdet1)


@dataclass
class InterFrameTerms:
    total: torch.Tensor  # scalar
    point: torch.Tensor  # scalar, mean point distance / scale
    kl: torch.Tensor  # scalar


def interframe_loss(
    c2w_i: torch.Tensor,
    c2w_j: torch.Tensor,
    uv_i: torch.Tensor,
    uv_j: torch.Tensor,
    depth_i: torch.Tensor,
    depth_j: torch.Tensor,
    K_i: torch.Tensor,
    K_j: torch.Tensor,
    mask: torch.Tensor | None = None,
    scale: float = 1.0,
    point_weight: float = 1.0,
    kl_weight: float = 0.1,
    cov_eps: float = 1e-4,
) -> InterFrameTerms:
    """Inter-frame geometric loss of B frame pairs (see the module docstring).

    c2w_*: (B, 4, 4) predicted poses (label frame); uv_*: (B, M, 2) matched pixels (match m of
    pair b is uv_i[b, m] <-> uv_j[b, m]); depth_*: (B, M) rendered z-depth at those pixels;
    K_*: (3, 3) or (B, 3, 3); mask: (B, M) 1 for real matches (pairs have different match
    counts, so they are padded), also used to drop pixels without valid depth; scale: label
    units per unit of loss (the label scale); cov_eps: covariance regulariser in units of
    scale^2.  Computed in float64.
    """
    f64 = torch.float64
    depth_i, depth_j = depth_i.to(f64), depth_j.to(f64)
    valid = torch.isfinite(depth_i) & torch.isfinite(depth_j) & (depth_i > 0) & (depth_j > 0)
    m = valid.to(f64) if mask is None else mask.to(f64) * valid.to(f64)
    # keep NaN depth out of the graph: the masked entries must not poison the gradient
    depth_i = torch.where(valid, depth_i, torch.ones_like(depth_i))
    depth_j = torch.where(valid, depth_j, torch.ones_like(depth_j))
    C_i = backproject(uv_i, depth_i, K_i.to(f64)) / scale
    C_j = backproject(uv_j, depth_j, K_j.to(f64)) / scale
    T = relative_pose(c2w_i.to(f64), c2w_j.to(f64))
    C_i_in_j = (T[:, None, :3, :3] @ C_i[..., None])[..., 0] + T[:, None, :3, 3] / scale
    # sqrt(d^2 + e^2) - e: the distance, but smooth (finite gradient) where it is 0
    e = 1e-9
    dist = ((C_j - C_i_in_j).square().sum(-1) + e * e).sqrt() - e
    count = m.sum(-1)
    has = count > 0
    point = (dist * m).sum(-1) / count.clamp_min(1)
    mu_j, cov_j = fit_gaussian(C_j, m + (~has[:, None]).to(f64), cov_eps)
    mu_i, cov_i = fit_gaussian(C_i_in_j, m + (~has[:, None]).to(f64), cov_eps)
    kl = gaussian_kl(mu_j, cov_j, mu_i, cov_i)
    n = has.to(f64).sum().clamp_min(1)
    point_mean = (point * has).sum() / n
    kl_mean = (kl * has).sum() / n
    return InterFrameTerms(point_weight * point_mean + kl_weight * kl_mean, point_mean, kl_mean)
