"""Pose geometry against scipy, closed forms, matrix exponentials and finite differences."""

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.linalg import expm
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


def test_real_7scenes_rotations_pass_check_and_project():
    data = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "7scenes_stairs_mini"
    files = sorted(data.glob("seq-*/*.pose.txt"))
    if not files:
        pytest.skip(f"7-Scenes sample not found under {data}")
    for f in files:
        T = np.loadtxt(f)
        R = G.check_rotation(T[:3, :3], where=str(f))
        assert G.orthonormality_error(R) < 1e-14
        # the raw matrices are close to, but not exactly, rotations (~1e-4)
        assert G.rotation_distance(R, T[:3, :3], degrees=True) < 0.05
        q = G.matrix_to_quat_wxyz(T[:3, :3])
        np.testing.assert_allclose(G.quat_wxyz_to_matrix(q), R, atol=1e-3)


# ------------------------------------------------------------------------------ Lie groups

SIGMAS = [0.0, 1e-12, 1e-9, -1e-9, 1e-5, 0.05, -0.2, 0.29, 0.31, 0.7, -1.5]


def _edge_sim3():
    """sim3 vectors covering all (angle, log-scale) regimes of the V coefficients."""
    rho = np.array([0.4, -1.1, 0.7])
    rows = [np.concatenate([rho, v, [s]]) for v in _edge_rotvecs() for s in SIGMAS]
    return np.array(rows)


def _random_sim3(n, rng=RNG):
    xi = np.concatenate([rng.normal(size=(n, 3)), _random_rotvecs(n, rng), rng.normal(scale=0.5, size=(n, 1))], -1)
    return xi


def _expm_all(H):
    return np.stack([expm(h) for h in H])


def _assert_close_scaled(a, b, rtol):
    """|a - b| <= rtol * max(1, |b|) entrywise."""
    err = np.abs(a - b) / np.maximum(1.0, np.abs(b))
    assert err.max() < rtol, err.max()


def test_sim3_exp_matches_matrix_exponential():
    xi = np.concatenate([_edge_sim3(), _random_sim3(100)])
    T = G.sim3_exp(xi)
    # scipy's expm is itself accurate to ~1e-13 here; ours agrees with mpmath to ~1e-15
    _assert_close_scaled(T, _expm_all(G.sim3_hat(xi)), 1e-12)
    s, R, t = G.sim3_to_srt(T)
    np.testing.assert_allclose(s, np.exp(xi[:, 6]), rtol=1e-14)
    np.testing.assert_allclose(R, SciRot.from_rotvec(xi[:, 3:6]).as_matrix(), atol=1e-14)
    np.testing.assert_allclose(T[:, 3], np.broadcast_to([0, 0, 0, 1.0], (len(xi), 4)), atol=0)


def test_se3_so3_exp_match_matrix_exponential():
    xi = np.concatenate([_edge_sim3()[:, :6], _random_sim3(50)[:, :6]])
    _assert_close_scaled(G.se3_exp(xi), _expm_all(G.se3_hat(xi)), 1e-12)
    np.testing.assert_allclose(G.so3_exp(xi[:, 3:]), _expm_all(G.hat(xi[:, 3:])), atol=1e-13)
    # Sim(3) with sigma = 0 is SE(3)
    xi7 = np.concatenate([xi, np.zeros((len(xi), 1))], -1)
    np.testing.assert_allclose(G.sim3_exp(xi7), G.se3_exp(xi), atol=1e-15)


def test_v_coefficients_closed_forms():
    # sigma = 0: SE(3) coefficients; theta = 0: 1D closed forms in sigma
    th = np.array([1e-6, 0.2, 1.0, 3.0])
    A, Bc, C = G.sim3_v_coefficients(np.zeros(4), th**2)
    np.testing.assert_allclose(A, 1.0, atol=0)
    np.testing.assert_allclose(Bc, 2 * np.sin(th / 2) ** 2 / th**2, rtol=1e-14)
    np.testing.assert_allclose(C[1:], (th - np.sin(th))[1:] / th[1:] ** 3, rtol=1e-12)
    s = np.array([0.5, -0.8, 2.0])
    A, Bc, C = G.sim3_v_coefficients(s, np.zeros(3))
    np.testing.assert_allclose(A, np.expm1(s) / s, rtol=1e-15)
    np.testing.assert_allclose(Bc, (np.exp(s) * (s - 1) + 1) / s**2, rtol=1e-13)
    np.testing.assert_allclose(C, (np.exp(s) * (s * s / 2 - s + 1) - 1) / s**3, rtol=1e-13)
    # continuity across the switch between series and closed form (r^2 = 0.09)
    r = 0.3
    for ang in np.linspace(0, np.pi / 2, 7):
        inside = G.sim3_v_coefficients(np.array((r - 1e-9) * np.sin(ang)), np.array(((r - 1e-9) * np.cos(ang)) ** 2))
        outside = G.sim3_v_coefficients(np.array((r + 1e-9) * np.sin(ang)), np.array(((r + 1e-9) * np.cos(ang)) ** 2))
        np.testing.assert_allclose(np.array(inside), np.array(outside), rtol=1e-8)


@pytest.mark.parametrize("group", ["se3", "sim3"])
def test_exp_log_round_trips(group):
    exp, log, n = (G.se3_exp, G.se3_log, 6) if group == "se3" else (G.sim3_exp, G.sim3_log, 7)
    xi = np.concatenate([_edge_sim3(), _random_sim3(100)])[:, :n]
    T = exp(xi)
    back = log(T)
    _assert_close_scaled(exp(back), T, 1e-13)
    angle = np.linalg.norm(xi[:, 3:6], axis=-1)
    inner = angle < math.pi - 1e-6  # at pi the axis sign (and with it rho) is ambiguous
    np.testing.assert_allclose(back[inner], xi[inner], rtol=1e-11, atol=1e-14)
    # tiny components keep their relative precision
    tiny = np.array([[1e-10, -2e-10, 3e-10, 1e-9, -1e-9, 2e-9, 1e-9][:n]])
    np.testing.assert_allclose(log(exp(tiny)), tiny, rtol=1e-6)


def test_group_operations():
    xi = _random_sim3(20)
    T = G.sim3_exp(xi)
    I4 = np.broadcast_to(np.eye(4), T.shape)
    np.testing.assert_allclose(G.pose_compose(T, G.sim3_inverse(T)), I4, atol=1e-12)
    np.testing.assert_allclose(G.sim3_inverse(T), G.sim3_exp(-xi), rtol=1e-12, atol=1e-12)
    P = G.se3_exp(xi[:, :6])
    np.testing.assert_allclose(G.pose_inverse(P), np.linalg.inv(P), atol=1e-12)
    np.testing.assert_allclose(G.pose_compose(P, G.pose_inverse(P), T), T, atol=1e-12)
    s, R, t = G.sim3_to_srt(T)
    np.testing.assert_allclose(G.sim3_from_srt(s, R, t), T, atol=1e-14)
    np.testing.assert_allclose(G.pose_from_rt(R, t)[:, :3, :3], R, atol=0)
    pts = RNG.normal(size=(7, 3))
    out = G.transform_points(T[0], pts)
    np.testing.assert_allclose(out, pts @ (s[0] * R[0]).T + t[0], atol=1e-13)
    # per-pose clouds broadcast through an explicit axis
    out_b = G.transform_points(T[:, None], pts)
    assert out_b.shape == (20, 7, 3)
    np.testing.assert_allclose(out_b[3], G.transform_points(T[3], pts), atol=0)
    h = np.concatenate([pts, np.ones((7, 1))], -1)
    np.testing.assert_allclose(out, (h @ T[0].T)[:, :3], atol=1e-13)


def test_lie_torch_matches_numpy():
    xi = np.concatenate([_edge_sim3(), _random_sim3(30)])
    xt = torch.tensor(xi)
    for f, g, n in ((G.sim3_exp, G.sim3_log, 7), (G.se3_exp, G.se3_log, 6)):
        T = f(xi[:, :n])
        Tt = f(xt[:, :n])
        assert isinstance(Tt, torch.Tensor) and Tt.dtype == torch.float64
        np.testing.assert_allclose(Tt.numpy(), T, rtol=1e-14, atol=1e-14)
        np.testing.assert_allclose(g(Tt).numpy(), g(T), rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(G.sim3_inverse(torch.tensor(G.sim3_exp(xi))).numpy(), G.sim3_inverse(G.sim3_exp(xi)), atol=1e-13)
    # float32 tensors stay float32
    assert G.sim3_exp(xt.float()).dtype == torch.float32


def test_sim3_exp_jacobian_at_zero_is_the_generators():
    z = torch.zeros(7, dtype=torch.float64)
    J = torch.autograd.functional.jacobian(G.sim3_exp, z)  # (4, 4, 7)
    gens = G.sim3_hat(np.eye(7))  # (7, 4, 4)
    np.testing.assert_allclose(J.permute(2, 0, 1).numpy(), gens, atol=1e-15)
    J6 = torch.autograd.functional.jacobian(G.se3_exp, z[:6])
    np.testing.assert_allclose(J6.permute(2, 0, 1).numpy(), G.se3_hat(np.eye(6)), atol=1e-15)
    # and log is the inverse: d log(exp(x)) / dx = I at 0
    Jl = torch.autograd.functional.jacobian(lambda x: G.sim3_log(G.sim3_exp(x)), z)
    np.testing.assert_allclose(Jl.numpy(), np.eye(7), atol=1e-14)


def test_lie_gradcheck_zero_edges_and_random():
    pts = [
        np.zeros((1, 7)),
        np.array([[0.3, -0.2, 0.1, 0, 0, 0, 0]]),  # zero angle and zero sigma, rho only
        np.array([[0.3, -0.2, 0.1, 0, 0, 0, 0.4]]),  # zero angle
        np.array([[0.3, -0.2, 0.1, 0.2, -0.3, 0.1, 0]]),  # zero sigma
        np.array([[0.3, -0.2, 0.1, 1e-9, 0, 0, 1e-9]]),
        np.array([[0.3, -0.2, 0.1, 0.3 * 0.6, 0.0, 0.0, 0.3 * 0.8]]),  # on the series switch
        _random_sim3(3, np.random.default_rng(7)),
    ]
    for x in pts:
        xt = torch.tensor(x, requires_grad=True)
        assert torch.autograd.gradcheck(G.sim3_exp, (xt,), eps=1e-6, atol=1e-8, rtol=1e-6)
        assert torch.autograd.gradcheck(lambda v: G.se3_exp(v[..., :6]), (xt,), eps=1e-6, atol=1e-8, rtol=1e-6)
        Tt = G.sim3_exp(xt).detach().requires_grad_(True)
        assert torch.autograd.gradcheck(G.sim3_log, (Tt,), eps=1e-7, atol=1e-7, rtol=1e-5)
        assert torch.autograd.gradcheck(lambda M: G.transform_points(G.sim3_inverse(M)[..., None, :, :], torch.ones(2, 3, dtype=M.dtype)), (Tt,))


def test_sim3_optimisation_from_zero_recovers_target():
    """What pose refinement does: optimise a sim(3) vector from 0 by autograd."""
    target = torch.tensor([0.2, -0.1, 0.3, 0.05, -0.02, 0.04, 0.1], dtype=torch.float64)
    pts = torch.tensor(RNG.normal(size=(10, 3)))
    goal = G.transform_points(G.sim3_exp(target), pts)
    xi = torch.zeros(7, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([xi], max_iter=100, tolerance_grad=1e-14, tolerance_change=1e-16, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = ((G.transform_points(G.sim3_exp(xi), pts) - goal) ** 2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    np.testing.assert_allclose(xi.detach().numpy(), target.numpy(), atol=1e-7)


# ------------------------------------------------------------------------------- alignment


def _random_similarity(rng=RNG):
    return float(rng.uniform(0.2, 5.0)), SciRot.random(random_state=rng).as_matrix(), rng.normal(size=3) * 3


def test_umeyama_recovers_known_similarity_exactly():
    for n in (3, 4, 50):
        src = RNG.normal(size=(n, 3)) * 2
        s, R, t = _random_similarity()
        dst = s * src @ R.T + t
        s2, R2, t2 = G.umeyama(src, dst)
        assert isinstance(s2, float)
        assert abs(s2 - s) < 1e-9 * s
        np.testing.assert_allclose(R2, R, atol=1e-9)
        np.testing.assert_allclose(t2, t, atol=1e-9)
        s3, R3, t3 = G.umeyama(src, src @ R.T + t, with_scale=False)
        assert s3 == 1.0
        np.testing.assert_allclose(R3, R, atol=1e-9)
        np.testing.assert_allclose(t3, t, atol=1e-9)
    # a mirrored target still gives a proper rotation (det +1)
    src = RNG.normal(size=(10, 3))
    _, Rm, _ = G.umeyama(src, src * np.array([1.0, 1.0, -1.0]))
    np.testing.assert_allclose(np.linalg.det(Rm), 1.0, atol=1e-12)


def test_umeyama_is_least_squares_with_noise_and_batches_and_torch():
    src = RNG.normal(size=(40, 3))
    s, R, t = _random_similarity()
    dst = s * src @ R.T + t + 0.01 * RNG.normal(size=src.shape)
    s2, R2, t2 = G.umeyama(src, dst)

    def cost(s_, R_, t_):
        return np.sum((dst - s_ * src @ R_.T - t_) ** 2)

    c0 = cost(s2, R2, t2)
    for _ in range(20):
        dR = SciRot.from_rotvec(1e-4 * RNG.normal(size=3)).as_matrix()
        assert cost(s2 * (1 + 1e-4 * RNG.normal()), dR @ R2, t2 + 1e-4 * RNG.normal(size=3)) > c0
    # batched and torch agree with the single numpy call
    batch_src, batch_dst = np.stack([src, src[::-1]]), np.stack([dst, dst[::-1]])
    sb, Rb, tb = G.umeyama(batch_src, batch_dst)
    np.testing.assert_allclose(sb, [s2, s2], rtol=1e-12)
    st, Rt, tt = G.umeyama(torch.tensor(src), torch.tensor(dst))
    np.testing.assert_allclose(Rt.numpy(), R2, atol=1e-12)
    np.testing.assert_allclose(tt.numpy(), t2, atol=1e-12)
    assert abs(float(st) - s2) < 1e-12


def test_umeyama_rejects_bad_point_sets():
    good = RNG.normal(size=(5, 3))
    with pytest.raises(WsclocError, match="at least 3"):
        G.umeyama(good[:2], good[:2])
    line = np.outer(np.arange(6.0), [1.0, 2.0, 3.0])
    with pytest.raises(WsclocError, match="source points are collinear"):
        G.umeyama(line, good.repeat(2, 0)[:6])
    with pytest.raises(WsclocError, match="target points coincide"):
        G.umeyama(good, np.ones((5, 3)))
    bad = good.copy()
    bad[2, 1] = np.nan
    with pytest.raises(WsclocError, match="NaN"):
        G.umeyama(bad, good)
    with pytest.raises(WsclocError, match="same shape"):
        G.umeyama(good, good[:4])
    with pytest.raises(WsclocError, match="label alignment: need at least 3"):
        G.umeyama(good[:1], good[:1], what="label alignment")


def test_align_poses_sim3_closed_form():
    c2w = G.se3_exp(_random_sim3(8)[:, :6])
    s, R, t = _random_similarity()
    out = G.align_poses_sim3(c2w, s, R, t)
    np.testing.assert_allclose(out[:, :3, :3], R @ c2w[:, :3, :3], atol=1e-14)
    np.testing.assert_allclose(out[:, :3, 3], s * c2w[:, :3, 3] @ R.T + t, atol=1e-13)
    # same as the similarity applied as a matrix, with the scale taken out of the rotation
    M = G.sim3_from_srt(s, R, t) @ c2w
    np.testing.assert_allclose(out[:, :3, 3], M[:, :3, 3], atol=1e-13)
    np.testing.assert_allclose(out[:, :3, :3], M[:, :3, :3] / s, atol=1e-14)
    np.testing.assert_allclose(G.orthonormality_error(out[:, :3, :3]), 0, atol=1e-14)
    outt = G.align_poses_sim3(torch.tensor(c2w), s, torch.tensor(R), torch.tensor(t))
    np.testing.assert_allclose(outt.numpy(), out, atol=1e-14)


# ----------------------------------------------------------------------------- pose errors


def test_pose_errors_closed_forms():
    gt = G.se3_exp(_random_sim3(6)[:, :6])
    angles = np.array([0.0, 1e-9, 1e-3, 0.5, math.pi - 1e-6, math.pi])
    axes = RNG.normal(size=(6, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    offsets = RNG.normal(size=(6, 3)) * np.array([[0], [1e-9], [1], [2], [3], [0.5]])
    est = gt.copy()
    est[:, :3, :3] = gt[:, :3, :3] @ G.axis_angle_to_matrix(axes * angles[:, None])
    est[:, :3, 3] += offsets
    te, re = G.pose_errors(est, gt)
    np.testing.assert_allclose(te, np.linalg.norm(offsets, axis=-1), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(re, np.degrees(angles), rtol=1e-6, atol=1e-12)
    assert abs(re[1] - np.degrees(1e-9)) < 1e-15  # tiny errors keep their digits
    # the textbook forms: arccos((trace(R_gt^T R_est) - 1) / 2) = 2 acos(|<q_gt, q_est>|)
    i = 3
    rel = gt[i, :3, :3].T @ est[i, :3, :3]
    assert abs(re[i] - np.degrees(np.arccos((np.trace(rel) - 1) / 2))) < 1e-9
    qd = abs(G.matrix_to_quat_wxyz(gt[i, :3, :3]) @ G.matrix_to_quat_wxyz(est[i, :3, :3]))
    assert abs(re[i] - np.degrees(2 * np.arccos(qd))) < 1e-9
    tt, rt = G.pose_errors(torch.tensor(est), torch.tensor(gt))
    np.testing.assert_allclose(tt.numpy(), te, atol=1e-14)
    np.testing.assert_allclose(rt.numpy(), re, atol=1e-10)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")
def test_geometry_runs_on_cuda():
    xi = torch.tensor(np.concatenate([_edge_sim3(), _random_sim3(10)]), device="cuda", requires_grad=True)
    T = G.sim3_exp(xi)
    assert T.device.type == "cuda"
    np.testing.assert_allclose(T.detach().cpu().numpy(), G.sim3_exp(xi.detach().cpu().numpy()), rtol=1e-13, atol=1e-13)
    T.sum().backward()
    assert torch.isfinite(xi.grad).all()
    back = G.sim3_log(T.detach())
    np.testing.assert_allclose(G.sim3_exp(back).cpu().numpy(), T.detach().cpu().numpy(), rtol=1e-12, atol=1e-12)
    te, re = G.pose_errors(G.se3_exp(xi[:, :6].detach()), G.se3_exp(xi[:, :6].detach()))
    assert float(te.max()) < 1e-12 and float(re.max()) < 1e-6
    s, R, t = G.umeyama(xi[:5, :3].detach() * 0 + torch.randn(5, 3, device="cuda", dtype=torch.float64), torch.randn(5, 3, device="cuda", dtype=torch.float64))
    assert R.device.type == "cuda"


def test_pixels_to_normalised_pinhole_and_distorted():
    import cv2

    K = np.array([[300.0, 0, 159.5], [0, 290.0, 119.5], [0, 0, 1]])
    uv = RNG.uniform(0, 320, size=(50, 2))
    for dist in ((), None, (0.0, 0.0, 0.0, 0.0)):
        xy = G.pixels_to_normalised(uv, K, dist)
        np.testing.assert_allclose(xy, (uv - [159.5, 119.5]) / [300.0, 290.0], rtol=0, atol=1e-15)
    # distorted: projecting the normalised points with the distortion gives the pixels back
    # (OpenCV's undistortion iterates a fixed number of times: mild distortion, sub-pixel check)
    dist = (-0.05, 0.01, 0.0005, -0.0005, 0.0)
    xy = G.pixels_to_normalised(uv, K, dist)
    assert xy.shape == (50, 2) and xy.dtype == np.float64
    pts = np.concatenate([xy, np.ones((50, 1))], 1)
    back, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, np.array(dist))
    np.testing.assert_allclose(back.reshape(-1, 2), uv, atol=1e-3)


def test_look_at_points_the_optical_axis_at_the_target_with_image_up_towards_up():
    from wscloc.geometry import Intrinsics, look_at, project

    centre, target, up = np.array([1.0, -2.0, 0.5]), np.array([4.0, 1.0, 1.5]), np.array([0.0, 0.0, 1.0])
    c2w = look_at(centre, target, up)
    R = c2w[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    K = Intrinsics(width=64, height=48, fx=50.0, fy=50.0, cx=31.5, cy=23.5)
    uv, z = project(target[None], K.K, c2w)
    assert np.allclose(uv[0], [31.5, 23.5]) and z[0] > 0  # the target lands on the principal point
    above, _ = project((target + 0.1 * up)[None], K.K, c2w)
    assert above[0, 1] < 23.5 and np.isclose(above[0, 0], 31.5)  # a point above it is higher in the image
    assert abs(R[:, 0] @ up) < 1e-12  # no roll: the image x axis is horizontal
