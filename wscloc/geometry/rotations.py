"""Rotations: skew matrices, axis-angle, quaternions, projection onto SO(3), angle metrics.

Every function takes numpy arrays or torch tensors (batched over leading dimensions) and
returns the same kind, dtype and device; the torch versions are differentiable (also at zero
angle).  Quaternion order is in the name: ``wxyz`` (COLMAP, Cambridge, hloc files) or ``xyzw``
(scipy, pycolmap's Rotation3d.quat).  Returned quaternions are unit and canonical (w >= 0).
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import WsclocError
from . import _backend as B

# Below this squared angle the Rodrigues coefficients come from their Taylor series; above it
# the closed forms lose at most ~1e-14 relative to cancellation.
_SMALL_THETA2 = 1e-2
_N_TAYLOR = 8

# Taylor coefficients in x = theta^2 of sin(t)/t, (1 - cos t)/t^2 and (t - sin t)/t^3.
_A_SERIES = [(-1) ** k / math.factorial(2 * k + 1) for k in range(_N_TAYLOR)]
_B_SERIES = [(-1) ** k / math.factorial(2 * k + 2) for k in range(_N_TAYLOR)]
_C_SERIES = [(-1) ** k / math.factorial(2 * k + 3) for k in range(_N_TAYLOR)]
# 2 atan(r) / r = 2 sum_k (-1)^k r^(2k) / (2k + 1), used in x = r^2 for small r.
_ATAN_SERIES = [2.0 * (-1) ** k / (2 * k + 1) for k in range(12)]


def hat(phi):
    """Skew-symmetric matrix of 3-vectors: (..., 3) -> (..., 3, 3), hat(a) @ b = a x b."""
    phi = B.as_float(phi)
    xp = B.xp_of(phi)
    x, y, z = phi[..., 0], phi[..., 1], phi[..., 2]
    o = xp.zeros_like(x)
    return xp.stack(
        [xp.stack([o, -z, y], -1), xp.stack([z, o, -x], -1), xp.stack([-y, x, o], -1)], -2
    )


def vee(W):
    """Inverse of :func:`hat` for (..., 3, 3) matrices, reading the antisymmetric part."""
    W = B.as_float(W)
    xp = B.xp_of(W)
    return 0.5 * xp.stack(
        [W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0], W[..., 1, 0] - W[..., 0, 1]], -1
    )


def so3_coefficients(theta2, with_c: bool = False):
    """Rodrigues coefficients from the squared angle theta2 (...):
    a = sin(t)/t, b = (1 - cos t)/t^2 and, if ``with_c``, c = (t - sin t)/t^3.

    Near zero they come from Taylor series in theta2, so values and autograd gradients are
    exact to float64 precision there (no sqrt of zero is ever differentiated).
    """
    xp = B.xp_of(theta2)
    small = theta2 < _SMALL_THETA2
    t = xp.sqrt(xp.where(small, xp.ones_like(theta2), theta2))
    x = xp.where(small, theta2, xp.zeros_like(theta2))
    s, half = xp.sin(t), xp.sin(0.5 * t)
    a = xp.where(small, B.poly(x, _A_SERIES), s / t)
    b = xp.where(small, B.poly(x, _B_SERIES), 2.0 * half * half / (t * t))
    if not with_c:
        return a, b
    c = xp.where(small, B.poly(x, _C_SERIES), (t - s) / (t * t * t))
    return a, b, c


def axis_angle_to_matrix(rotvec):
    """Rotation vectors (..., 3) (axis * angle in radians) -> rotation matrices (..., 3, 3)."""
    rotvec = B.as_float(rotvec)
    W = hat(rotvec)
    a, b = so3_coefficients((rotvec * rotvec).sum(-1))
    return B.eye(3, rotvec) + a[..., None, None] * W + b[..., None, None] * (W @ W)


def matrix_to_axis_angle(R):
    """Rotation matrices (..., 3, 3) -> rotation vectors (..., 3) with angle in [0, pi].

    Goes through the quaternion (largest-pivot extraction), which stays accurate for angles
    near and at pi (where either of the two opposite axes is returned).
    """
    return quat_wxyz_to_axis_angle(matrix_to_quat_wxyz(R))


def quat_wxyz_to_axis_angle(q_wxyz):
    """Quaternions (..., 4) wxyz (any norm > 0, either sign) -> rotation vectors (..., 3)."""
    q = _normalize_quat(B.as_float(q_wxyz))
    xp = B.xp_of(q)
    sign = xp.where(q[..., :1] < 0, -xp.ones_like(q[..., :1]), xp.ones_like(q[..., :1]))
    q = q * sign
    w, v = q[..., 0], q[..., 1:]
    n2 = (v * v).sum(-1)
    small = n2 < _SMALL_THETA2
    # small branch: angle/|v| = (2/w) * atan(r)/r with r = |v|/w, w > 0.99 there
    w_small = xp.where(small, w, xp.ones_like(w))
    r2 = xp.where(small, n2, xp.zeros_like(n2)) / (w_small * w_small)
    f_small = B.poly(r2, _ATAN_SERIES) / w_small
    n = xp.sqrt(xp.where(small, xp.ones_like(n2), n2))
    f_big = 2.0 * xp.arctan2(n, w) / n
    return xp.where(small, f_small, f_big)[..., None] * v


def axis_angle_to_quat_wxyz(rotvec):
    """Rotation vectors (..., 3) -> unit quaternions (..., 4) wxyz, canonical w >= 0."""
    rotvec = B.as_float(rotvec)
    xp = B.xp_of(rotvec)
    theta2 = (rotvec * rotvec).sum(-1)
    # q = (cos(t/2), sin(t/2)/t * v); reuse a(t) with sin(t/2)/t = a(t/2)/2
    a_half, _ = so3_coefficients(0.25 * theta2)
    small = theta2 < _SMALL_THETA2
    t = xp.sqrt(xp.where(small, xp.ones_like(theta2), theta2))
    x = xp.where(small, 0.25 * theta2, xp.zeros_like(theta2))
    # cos(t/2) = 1 - 2 sin^2(t/4); Taylor near zero keeps the gradient finite
    cos_series = [(-1) ** k / math.factorial(2 * k) for k in range(_N_TAYLOR)]
    w = xp.where(small, B.poly(x, cos_series), xp.cos(0.5 * t))
    q = xp.concatenate([w[..., None], 0.5 * a_half[..., None] * rotvec], -1)
    return canonical_quat_wxyz(q)


def _normalize_quat(q):
    xp = B.xp_of(q)
    n = xp.sqrt((q * q).sum(-1, keepdims=True))
    if not B.is_torch(q) and np.any(n == 0):
        raise ValueError("zero-norm quaternion")
    return q / n


def canonical_quat_wxyz(q_wxyz):
    """Unit-normalise quaternions (..., 4) wxyz and flip their sign so that w >= 0."""
    q = _normalize_quat(B.as_float(q_wxyz))
    xp = B.xp_of(q)
    w = q[..., :1]
    return q * xp.where(w < 0, -xp.ones_like(w), xp.ones_like(w))


def quat_wxyz_to_xyzw(q_wxyz):
    """Reorder (..., 4) quaternions from wxyz to xyzw (no normalisation)."""
    q = B.as_float(q_wxyz)
    return q[..., [1, 2, 3, 0]]


def quat_xyzw_to_wxyz(q_xyzw):
    """Reorder (..., 4) quaternions from xyzw to wxyz (no normalisation)."""
    q = B.as_float(q_xyzw)
    return q[..., [3, 0, 1, 2]]


def quat_wxyz_to_matrix(q_wxyz):
    """Quaternions (..., 4) wxyz (normalised here; either sign) -> rotations (..., 3, 3)."""
    q = _normalize_quat(B.as_float(q_wxyz))
    xp = B.xp_of(q)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return xp.stack([xp.stack(r, -1) for r in rows], -2)


def quat_xyzw_to_matrix(q_xyzw):
    """Quaternions (..., 4) xyzw (normalised here; either sign) -> rotations (..., 3, 3)."""
    return quat_wxyz_to_matrix(quat_xyzw_to_wxyz(q_xyzw))


def matrix_to_quat_wxyz(R):
    """Rotation matrices (..., 3, 3) -> unit quaternions (..., 4) wxyz with w >= 0.

    Uses the largest of 4w^2, 4x^2, 4y^2, 4z^2 as pivot, so it is accurate for every angle.
    Inputs only approximately orthonormal (e.g. 7-Scenes poses, ~1e-4) give the normalised
    quaternion of their nearly-rotation; use :func:`project_to_so3` first for far-off inputs.
    """
    R = B.as_float(R)
    xp = B.xp_of(R)
    r00, r01, r02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    r10, r11, r12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    r20, r21, r22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    t = xp.stack(
        [1 + r00 + r11 + r22, 1 + r00 - r11 - r22, 1 - r00 + r11 - r22, 1 - r00 - r11 + r22], -1
    )
    # row k is 4 q_k * (w, x, y, z)
    cand = xp.stack(
        [
            xp.stack([t[..., 0], r21 - r12, r02 - r20, r10 - r01], -1),
            xp.stack([r21 - r12, t[..., 1], r10 + r01, r02 + r20], -1),
            xp.stack([r02 - r20, r10 + r01, t[..., 2], r21 + r12], -1),
            xp.stack([r10 - r01, r02 + r20, r21 + r12, t[..., 3]], -1),
        ],
        -2,
    )
    # the chosen pivot is >= 1 (the four sum to 4); the clamp only keeps the unused
    # candidates finite so that their zero gradients stay zero (not 0 * inf)
    cand = cand / (2.0 * xp.sqrt(B.clamp(t, 0.1)))[..., None]
    idx = t.argmax(-1)
    if B.is_torch(R):
        q = xp.take_along_dim(cand, idx[..., None, None].expand(*idx.shape, 1, 4), -2)[..., 0, :]
    else:
        q = np.take_along_axis(cand, idx[..., None, None], -2)[..., 0, :]
    return canonical_quat_wxyz(q)


def matrix_to_quat_xyzw(R):
    """Rotation matrices (..., 3, 3) -> unit quaternions (..., 4) xyzw with w >= 0."""
    return quat_wxyz_to_xyzw(matrix_to_quat_wxyz(R))


def project_to_so3(M):
    """Nearest rotation (Frobenius norm) to each (..., 3, 3) matrix: U diag(1, 1, det) V^T."""
    M = B.as_float(M)
    xp = B.xp_of(M)
    U, _, Vh = xp.linalg.svd(M)
    d = xp.linalg.det(U @ Vh)
    ones = xp.ones_like(d)
    D = xp.stack([ones, ones, xp.where(d < 0, -ones, ones)], -1)
    return (U * D[..., None, :]) @ Vh


def orthonormality_error(R):
    """max |R^T R - I| over entries, per matrix: (..., 3, 3) -> (...)."""
    R = B.as_float(R)
    xp = B.xp_of(R)
    E = xp.swapaxes(R, -1, -2) @ R - B.eye(3, R)
    return xp.amax(xp.abs(E), (-1, -2))


def check_rotation(R, tol: float = 1e-3, where: str = "rotation"):
    """Validate rotation matrices read from user files and return their projection onto SO(3).

    R: (..., 3, 3).  Raises WsclocError naming ``where`` (e.g. ``"seq-01/frame-000000.pose.txt"``)
    if the shape is wrong, an entry is not finite, max |R^T R - I| > ``tol`` or det(R) <= 0.
    7-Scenes poses are orthonormal to ~1.5e-4, so the default tolerance accepts them.
    Returns project_to_so3(R) (same array kind as R).
    """
    Rn = np.asarray(B.to_numpy(R), dtype=np.float64)
    if Rn.ndim < 2 or Rn.shape[-2:] != (3, 3):
        raise WsclocError(f"{where}: expected a 3x3 rotation matrix, got shape {Rn.shape}")
    batch = Rn.reshape(-1, 3, 3)
    for i, Ri in enumerate(batch):
        label = where if batch.shape[0] == 1 else f"{where} (matrix {i})"
        if not np.all(np.isfinite(Ri)):
            raise WsclocError(f"{label}: rotation matrix has non-finite entries: {Ri.tolist()}")
        err = float(np.abs(Ri.T @ Ri - np.eye(3)).max())
        if err > tol:
            raise WsclocError(
                f"{label}: rotation matrix is not orthonormal (max |R^T R - I| = {err:.3g}, "
                f"allowed {tol:g}): {np.round(Ri, 6).tolist()}"
            )
        det = float(np.linalg.det(Ri))
        if det <= 0:
            raise WsclocError(f"{label}: rotation matrix has det {det:.6g}, expected +1 (a reflection?)")
    return project_to_so3(B.as_float(R))


def rotation_angle(R, degrees: bool = False):
    """Rotation angle in [0, pi] of (..., 3, 3) matrices, as atan2(sin, cos) of its parts:
    sin = |vee(R - R^T)| / 2 and cos = (trace R - 1) / 2 (accurate at 0 and at pi, and
    tolerant of slightly non-orthonormal inputs).  Gradient at exactly zero angle is 0."""
    R = B.as_float(R)
    xp = B.xp_of(R)
    v = vee(R)
    s2 = (v * v).sum(-1)
    pos = s2 > 0
    s = xp.where(pos, xp.sqrt(xp.where(pos, s2, xp.ones_like(s2))), xp.zeros_like(s2))
    c = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    ang = xp.arctan2(s, c)
    return ang * (180.0 / math.pi) if degrees else ang


def rotation_distance(R_a, R_b, degrees: bool = False):
    """Angle of the relative rotation R_a^T R_b for (..., 3, 3) inputs (geodesic distance)."""
    R_a, R_b = B.common(R_a, R_b)
    xp = B.xp_of(R_a)
    return rotation_angle(xp.swapaxes(R_a, -1, -2) @ R_b, degrees=degrees)
