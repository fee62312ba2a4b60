"""Pose geometry against scipy, closed forms, matrix exponentials and finite differences."""

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation as SciRot

import wscloc.geometry as G
from wscloc.errors import WsclocError

RNG = np.random.default_rng(1234)


def _random_rotvecs(n, rng=RNG):
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    return axes * rng.uniform(0, math.pi, size=(n, 1))


def _edge_rotvecs():
    """Angles 0, tiny, small, at the Taylor switch, near pi and exactly pi."""
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    angles = [0.0, 1e-12, 1e-8, 1e-4, 0.0999, 0.1, 0.1001, 1.0, math.pi - 1e-3, math.pi - 1e-7, math.pi]
    vs = [a * axis for a in angles] + [math.pi * np.eye(3)[i] for i in range(3)]
    return np.array(vs)


# ---------------------------------------------------------------------------------- rotations


def test_hat_vee_cross_product():
    a, b = RNG.normal(size=(5, 3)), RNG.normal(size=(5, 3))
    np.testing.assert_allclose((G.hat(a) @ b[..., None])[..., 0], np.cross(a, b), atol=1e-14)
    np.testing.assert_allclose(G.vee(G.hat(a)), a, atol=0)


def test_axis_angle_matches_scipy_random_and_edges():
    v = np.concatenate([_random_rotvecs(200), _edge_rotvecs()])
    R = G.axis_angle_to_matrix(v)
    np.testing.assert_allclose(R, SciRot.from_rotvec(v).as_matrix(), atol=1e-14)
    back = G.matrix_to_axis_angle(R)
    # back to the same rotation (at exactly pi the axis sign is arbitrary)
    np.testing.assert_allclose(G.axis_angle_to_matrix(back), R, atol=1e-14)
    ang = np.linalg.norm(v, axis=-1)
    np.testing.assert_allclose(np.linalg.norm(back, axis=-1), ang, atol=1e-12)
    inner = ang < math.pi - 1e-6
    np.testing.assert_allclose(back[inner], v[inner], rtol=1e-12, atol=1e-15)
    # tiny angles keep full relative precision
    np.testing.assert_allclose(back[1], v[1], rtol=1e-14, atol=0)


def test_quaternions_match_scipy_both_orders():
    v = np.concatenate([_random_rotvecs(200), _edge_rotvecs()])
    R = SciRot.from_rotvec(v).as_matrix()
    q_xyzw_ref = SciRot.from_matrix(R).as_quat()
    q_xyzw_ref *= np.where(q_xyzw_ref[:, 3:] < 0, -1, 1)
    q_xyzw = G.matrix_to_quat_xyzw(R)
    q_wxyz = G.matrix_to_quat_wxyz(R)
    assert np.all(q_wxyz[:, 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(q_wxyz, axis=-1), 1.0, atol=1e-15)
    at_pi = np.abs(q_xyzw_ref[:, 3]) < 1e-12  # both signs valid there
    np.testing.assert_allclose(q_xyzw[~at_pi], q_xyzw_ref[~at_pi], atol=1e-15)
    np.testing.assert_allclose(G.quat_xyzw_to_wxyz(q_xyzw), q_wxyz, atol=0)
    np.testing.assert_allclose(G.quat_wxyz_to_xyzw(q_wxyz), q_xyzw, atol=0)
    # scaled and sign-flipped quaternions are normalised and map to the same matrix
    scale = RNG.uniform(0.1, 10, size=(len(v), 1)) * RNG.choice([-1, 1], size=(len(v), 1))
    np.testing.assert_allclose(G.quat_xyzw_to_matrix(q_xyzw_ref * scale), R, atol=1e-14)
    np.testing.assert_allclose(G.quat_wxyz_to_matrix(q_wxyz * scale), R, atol=1e-14)
    np.testing.assert_allclose(G.canonical_quat_wxyz(q_wxyz * scale), q_wxyz, atol=1e-15)
    np.testing.assert_allclose(G.axis_angle_to_quat_wxyz(v)[~at_pi], q_wxyz[~at_pi], atol=1e-15)
    np.testing.assert_allclose(G.quat_wxyz_to_axis_angle(q_wxyz * scale)[:-4], v[:-4], atol=1e-12)


def test_project_to_so3_nearest_rotation():
    R = SciRot.from_rotvec(_random_rotvecs(50)).as_matrix()
    noisy = R + 1e-4 * RNG.normal(size=R.shape)
    P = G.project_to_so3(noisy)
    np.testing.assert_allclose(np.swapaxes(P, -1, -2) @ P, np.broadcast_to(np.eye(3), P.shape), atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(P), 1.0, atol=1e-14)
    assert np.max(G.rotation_distance(P, R)) < 1e-3
    # nearest: no random small rotation of P is closer to the noisy matrix in Frobenius norm
    d0 = np.linalg.norm(noisy - P, axis=(-1, -2))
    for _ in range(5):
        Q = P @ SciRot.from_rotvec(1e-5 * RNG.normal(size=(50, 3))).as_matrix()
        assert np.all(np.linalg.norm(noisy - Q, axis=(-1, -2)) >= d0 - 1e-15)
    # a reflection is turned into the closest proper rotation
    flip = np.diag([1.0, 1.0, -1.0])
    np.testing.assert_allclose(np.linalg.det(G.project_to_so3(flip)), 1.0)


def test_check_rotation_accepts_7scenes_level_noise_rejects_bad():
    R = SciRot.from_rotvec([0.3, 0.2, -1.0]).as_matrix()
    out = G.check_rotation(R + 1.4e-4, where="seq-01/frame-000000.pose.txt")
    assert G.orthonormality_error(out) < 1e-14
    with pytest.raises(WsclocError, match=r"frame-000007.pose.txt.*not orthonormal"):
        G.check_rotation(1.05 * R, where="frame-000007.pose.txt")
    with pytest.raises(WsclocError, match="det"):
        G.check_rotation(R @ np.diag([1.0, -1.0, 1.0]), where="x")
    with pytest.raises(WsclocError, match="non-finite"):
        G.check_rotation(np.full((3, 3), np.nan), where="x")
    with pytest.raises(WsclocError, match="shape"):
        G.check_rotation(np.eye(4), where="x")
    with pytest.raises(WsclocError, match=r"poses.txt \(matrix 1\)"):
        G.check_rotation(np.stack([R, 2 * R]), where="poses.txt")


def test_rotation_angle_and_distance_vs_scipy():
    v = np.concatenate([_random_rotvecs(100), _edge_rotvecs()])
    R = SciRot.from_rotvec(v).as_matrix()
    np.testing.assert_allclose(G.rotation_angle(R), np.linalg.norm(v, axis=-1), atol=1e-14, rtol=1e-12)
    Ra, Rb = R[:50], R[50:100]
    ref = (SciRot.from_matrix(Ra).inv() * SciRot.from_matrix(Rb)).magnitude()
    np.testing.assert_allclose(G.rotation_distance(Ra, Rb, degrees=True), np.degrees(ref), atol=1e-11)
    # tiny angles: the atan2 formula keeps relative precision (arccos of the trace would not)
    tiny = SciRot.from_rotvec([1e-9, 0, 0]).as_matrix()
    assert abs(G.rotation_angle(tiny) - 1e-9) < 1e-22


def test_rotations_torch_matches_numpy_and_gradients_at_zero():
    v = np.concatenate([_random_rotvecs(20), _edge_rotvecs()])
    vt = torch.tensor(v)
    for f in (G.axis_angle_to_matrix, G.axis_angle_to_quat_wxyz):
        out = f(vt)
        assert isinstance(out, torch.Tensor) and out.dtype == torch.float64
        np.testing.assert_allclose(out.numpy(), f(v), atol=1e-15)
    R = G.axis_angle_to_matrix(v)
    for f in (G.matrix_to_axis_angle, G.matrix_to_quat_wxyz, G.matrix_to_quat_xyzw, G.rotation_angle):
        np.testing.assert_allclose(f(torch.tensor(R)).numpy(), f(R), atol=1e-15)
    z = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    J = torch.autograd.functional.jacobian(lambda x: G.matrix_to_axis_angle(G.axis_angle_to_matrix(x)), z)
    np.testing.assert_allclose(J.numpy(), np.eye(3), atol=1e-15)
    for x0 in (torch.zeros(2, 3, dtype=torch.float64), torch.tensor(_random_rotvecs(2))):
        x0.requires_grad_(True)
        assert torch.autograd.gradcheck(G.axis_angle_to_matrix, (x0,))
        assert torch.autograd.gradcheck(G.axis_angle_to_quat_wxyz, (x0,))
        assert torch.autograd.gradcheck(lambda x: G.matrix_to_axis_angle(G.axis_angle_to_matrix(x)), (x0,))
