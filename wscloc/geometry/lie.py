"""Lie groups SO(3), SE(3), Sim(3): exponential / logarithm maps, composition, inverses.

Conventions (docs/CONVENTIONS.md): se3 vectors are (rho, phi) (..., 6), sim3 vectors are
(rho, phi, sigma) (..., 7) with rho the translation part, phi the rotation vector and sigma
the log-scale.  Group elements are (..., 4, 4) matrices: SE(3) [[R, t], [0, 1]], Sim(3)
[[s R, t], [0, 1]] with s = exp(sigma).  The generator of sim3 is
[[hat(phi) + sigma I, rho], [0, 0]], and Exp is its matrix exponential (Strasdat 2010):

    R = exp(hat(phi)),  s = e^sigma,  t = V rho,  V = A I + B W + C W^2,  W = hat(phi),
    A = (e^s - 1)/s,  B = int_0^1 e^(s u) sin(u t)/t du,  C = int_0^1 e^(s u) (1 - cos(u t))/t^2 du

(s = sigma, t = |phi| in the integrals).  Closed forms of B and C are written with the SO(3)
coefficients a = sin(t)/t, b = (1 - cos t)/t^2, so they are regular at t = 0; near
sigma = t = 0 a two-variable Taylor series is used.  Every function takes numpy arrays or
torch tensors (batched over leading dimensions) and is differentiable under torch autograd,
with exact gradients at zero angle and zero log-scale.  Use float64.
"""

from __future__ import annotations

import math

import numpy as np

from . import _backend as B
from .rotations import axis_angle_to_matrix, hat, matrix_to_axis_angle, so3_coefficients

# Inside sigma^2 + theta^2 < _SIM3_R2 the V coefficients come from a Taylor series in
# (sigma, theta^2) of total degree _SIM3_ORDER (truncation < 1e-18); outside, the closed
# forms lose at most ~6 eps / r^2 ~ 2e-14 relative in C (~1e-16 absolute in V).
_SIM3_R2 = 0.09
_SIM3_ORDER = 16
_SMALL_SIGMA = 0.1


def _series_table(shift_fact: int, shift_den: int) -> np.ndarray:
    """table[k, j] = (-1)^k / ((2k + shift_fact)! j! (2k + j + shift_den)) for 2k + j <= order."""
    table = np.zeros((_SIM3_ORDER // 2 + 1, _SIM3_ORDER + 1))
    for k in range(table.shape[0]):
        for j in range(_SIM3_ORDER - 2 * k + 1):
            table[k, j] = (-1) ** k / (
                math.factorial(2 * k + shift_fact) * math.factorial(j) * (2 * k + j + shift_den)
            )
    return table


# B = sum_k (-t^2)^k/(2k+1)! int_0^1 u^(2k+1) e^(s u) du, expanded in s; C likewise with
# (-t^2)^k/(2k+2)! int u^(2k+2) e^(s u) du.
_B_TABLE = _series_table(1, 2)
_C_TABLE = _series_table(2, 3)
_A_SERIES = [1.0 / math.factorial(j + 1) for j in range(16)]  # (e^s - 1)/s


def _powers(x, n: int):
    """(..., n) stack of x^0 .. x^(n-1)."""
    xp = B.xp_of(x)
    out = [xp.ones_like(x)]
    for _ in range(n - 1):
        out.append(out[-1] * x)
    return xp.stack(out, -1)


def _series2(x, y, table: np.ndarray):
    """sum_{k, j} table[k, j] x^k y^j, vectorised (few autograd nodes)."""
    xp = B.xp_of(x)
    X, Y = _powers(x, table.shape[0]), _powers(y, table.shape[1])
    return xp.einsum("...k,kj,...j->...", X, B.constant(table, x), Y)


def _scale_coefficient(sigma):
    """A = (e^sigma - 1) / sigma, Taylor series near zero."""
    xp = B.xp_of(sigma)
    small = xp.abs(sigma) < _SMALL_SIGMA
    s_big = xp.where(small, xp.ones_like(sigma), sigma)
    s_small = xp.where(small, sigma, xp.zeros_like(sigma))
    return xp.where(small, B.poly(s_small, _A_SERIES), xp.expm1(s_big) / s_big)


def sim3_v_coefficients(sigma, theta2):
    """Coefficients (A, B, C) of V = A I + B W + C W^2 for log-scale sigma (...) and squared
    rotation angle theta2 (...).  At sigma = 0 they reduce to the SE(3) ones (1, b, c)."""
    sigma, theta2 = B.common(sigma, theta2)
    xp = B.xp_of(sigma)
    A = _scale_coefficient(sigma)
    near = sigma * sigma + theta2 < _SIM3_R2
    # Taylor branch near (0, 0)
    s0 = xp.where(near, sigma, xp.zeros_like(sigma))
    x0 = xp.where(near, theta2, xp.zeros_like(theta2))
    B_near = _series2(x0, s0, _B_TABLE)
    C_near = _series2(x0, s0, _C_TABLE)
    # closed form: B = (1 - e^s (1 - s a - t^2 b)) / r^2, C = (A - e^s (a - s b)) / r^2
    s1 = xp.where(near, xp.ones_like(sigma), sigma)
    A1 = xp.where(near, _scale_coefficient(s1), A)
    a, b = so3_coefficients(theta2)
    e = xp.exp(s1)
    r2 = s1 * s1 + theta2
    B_far = (e * (s1 * a + theta2 * b) - xp.expm1(s1)) / r2
    C_far = (A1 - e * (a - s1 * b)) / r2
    return A, xp.where(near, B_near, B_far), xp.where(near, C_near, C_far)


def _check_vectors(xi, n):
    xi = B.as_float(xi)
    if xi.shape[-1] != n:
        raise ValueError(f"expected (..., {n}) vectors, got shape {tuple(xi.shape)}")
    return xi


_LAST_ROW = np.array([[0.0, 0.0, 0.0, 1.0]])


def _assemble(M, t):
    """[[M, t], [0, 0, 0, 1]] from (..., 3, 3) and (..., 3)."""
    xp = B.xp_of(M)
    top = xp.concatenate([M, t[..., None]], -1)
    bottom = B.constant(_LAST_ROW, M) + B.zeros(M.shape[:-2] + (1, 4), M)
    return xp.concatenate([top, bottom], -2)


def pose_from_rt(R, t):
    """Rigid 4x4 matrices from rotations (..., 3, 3) and translations (..., 3)."""
    R, t = B.common(R, t)
    xp = B.xp_of(R)
    shape = np.broadcast_shapes(tuple(R.shape[:-2]), tuple(t.shape[:-1]))
    R = R + B.zeros(shape + (3, 3), R)
    t = t + B.zeros(shape + (3,), t)
    return _assemble(R, t)


def sim3_from_srt(s, R, t):
    """Sim(3) 4x4 matrices [[s R, t], [0, 1]] from scales (...), rotations (..., 3, 3), t (..., 3)."""
    s, R, t = B.common(s, R, t)
    return pose_from_rt(s[..., None, None] * R, t)


def sim3_to_srt(T):
    """Split Sim(3) matrices (..., 4, 4) into (s (...), R (..., 3, 3), t (..., 3)).

    s is the RMS column norm of the 3x3 block, so a rigid input gives s = 1 (up to its own
    orthonormality error)."""
    T = B.as_float(T)
    xp = B.xp_of(T)
    M = T[..., :3, :3]
    s = xp.sqrt((M * M).sum((-1, -2)) / 3.0)
    return s, M / s[..., None, None], T[..., :3, 3]


# ------------------------------------------------------------------------------------- SO(3)


def so3_exp(phi):
    """Rotation vectors (..., 3) -> rotation matrices (..., 3, 3) (Rodrigues)."""
    return axis_angle_to_matrix(phi)


def so3_log(R):
    """Rotation matrices (..., 3, 3) -> rotation vectors (..., 3), angle in [0, pi]."""
    return matrix_to_axis_angle(R)


# ------------------------------------------------------------------------------------- SE(3)


def se3_hat(xi):
    """se3 vectors (..., 6) = (rho, phi) -> 4x4 Lie-algebra matrices [[hat(phi), rho], [0, 0]]."""
    xi = _check_vectors(xi, 6)
    xp = B.xp_of(xi)
    top = xp.concatenate([hat(xi[..., 3:]), xi[..., :3, None]], -1)
    return xp.concatenate([top, B.zeros(xi.shape[:-1] + (1, 4), xi)], -2)


def se3_v_matrix(phi):
    """V(phi) = I + b W + c W^2 (..., 3, 3): the translation Jacobian of SE(3) Exp."""
    phi = B.as_float(phi)
    W = hat(phi)
    _, b, c = so3_coefficients((phi * phi).sum(-1), with_c=True)
    return B.eye(3, phi) + b[..., None, None] * W + c[..., None, None] * (W @ W)


def se3_exp(xi):
    """se3 vectors (..., 6) = (rho, phi) -> SE(3) matrices (..., 4, 4)."""
    xi = _check_vectors(xi, 6)
    rho, phi = xi[..., :3], xi[..., 3:]
    t = (se3_v_matrix(phi) @ rho[..., None])[..., 0]
    return _assemble(axis_angle_to_matrix(phi), t)


def se3_log(T):
    """SE(3) matrices (..., 4, 4) -> se3 vectors (..., 6) = (rho, phi), |phi| in [0, pi]."""
    T = B.as_float(T)
    xp = B.xp_of(T)
    phi = matrix_to_axis_angle(T[..., :3, :3])
    rho = xp.linalg.solve(se3_v_matrix(phi), T[..., :3, 3:4])[..., 0]
    return xp.concatenate([rho, phi], -1)


# ------------------------------------------------------------------------------------ Sim(3)


def sim3_hat(xi):
    """sim3 vectors (..., 7) = (rho, phi, sigma) -> [[hat(phi) + sigma I, rho], [0, 0]]."""
    xi = _check_vectors(xi, 7)
    xp = B.xp_of(xi)
    M = hat(xi[..., 3:6]) + xi[..., 6, None, None] * B.eye(3, xi)
    top = xp.concatenate([M, xi[..., :3, None]], -1)
    return xp.concatenate([top, B.zeros(xi.shape[:-1] + (1, 4), xi)], -2)


def sim3_v_matrix(phi, sigma):
    """V(phi, sigma) = A I + B W + C W^2 (..., 3, 3), so that Exp(rho, phi, sigma) has t = V rho."""
    phi, sigma = B.common(phi, sigma)
    W = hat(phi)
    A, Bc, C = sim3_v_coefficients(sigma, (phi * phi).sum(-1))
    return A[..., None, None] * B.eye(3, phi) + Bc[..., None, None] * W + C[..., None, None] * (W @ W)


def sim3_exp(xi):
    """sim3 vectors (..., 7) = (rho, phi, sigma) -> Sim(3) matrices (..., 4, 4) [[e^sigma R, t], [0, 1]]."""
    xi = _check_vectors(xi, 7)
    xp = B.xp_of(xi)
    rho, phi, sigma = xi[..., :3], xi[..., 3:6], xi[..., 6]
    t = (sim3_v_matrix(phi, sigma) @ rho[..., None])[..., 0]
    return _assemble(xp.exp(sigma)[..., None, None] * axis_angle_to_matrix(phi), t)


def sim3_log(T):
    """Sim(3) matrices (..., 4, 4) -> sim3 vectors (..., 7) = (rho, phi, sigma), |phi| in [0, pi].

    sigma = log of the RMS column norm of the 3x3 block (exact for [[s R, t], [0, 1]])."""
    T = B.as_float(T)
    xp = B.xp_of(T)
    M = T[..., :3, :3]
    sq = (M * M).sum((-1, -2)) / 3.0
    sigma = 0.5 * xp.log(sq)
    phi = matrix_to_axis_angle(M / xp.sqrt(sq)[..., None, None])
    rho = xp.linalg.solve(sim3_v_matrix(phi, sigma), T[..., :3, 3:4])[..., 0]
    return xp.concatenate([rho, phi, sigma[..., None]], -1)


# ------------------------------------------------------------------------ group operations


def pose_compose(*Ts):
    """Product T_1 @ T_2 @ ... of (..., 4, 4) SE(3) / Sim(3) matrices (broadcast)."""
    if not Ts:
        raise ValueError("pose_compose needs at least one matrix")
    Ts = B.common(*Ts)
    out = Ts[0]
    for T in Ts[1:]:
        out = out @ T
    return out


def pose_inverse(T):
    """Inverse of rigid (..., 4, 4) poses: [[R^T, -R^T t], [0, 1]] (use sim3_inverse for scaled)."""
    T = B.as_float(T)
    xp = B.xp_of(T)
    Rt = xp.swapaxes(T[..., :3, :3], -1, -2)
    return _assemble(Rt, -(Rt @ T[..., :3, 3:4])[..., 0])


def sim3_inverse(T):
    """Inverse of Sim(3) (..., 4, 4) matrices [[s R, t], [0, 1]]: [[R^T / s, -R^T t / s], [0, 1]]."""
    T = B.as_float(T)
    xp = B.xp_of(T)
    M = T[..., :3, :3]
    s2 = (M * M).sum((-1, -2)) / 3.0
    Minv = xp.swapaxes(M, -1, -2) / s2[..., None, None]
    return _assemble(Minv, -(Minv @ T[..., :3, 3:4])[..., 0])


def transform_points(T, points):
    """Apply (..., 4, 4) SE(3) / Sim(3) matrices to points (..., 3): M p + t.

    Leading dimensions broadcast numpy-style: a single (4, 4) transforms an (N, 3) cloud;
    for per-pose clouds (B, N, 3) pass T[:, None] of shape (B, 1, 4, 4)."""
    T, points = B.common(T, points)
    xp = B.xp_of(T)
    return xp.einsum("...ij,...j->...i", T[..., :3, :3], points) + T[..., :3, 3]
