"""Rotation averaging (`wscloc.geometry.rotation_averaging`) against exact geometry."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from wscloc.geometry.camera import Intrinsics
from wscloc.geometry.rotation_averaging import RelativeRotation, average_rotations, relative_rotations


def _angle(A, B) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(A.T @ B) - 1) / 2, -1, 1))))


def _ring(n: int, rng) -> np.ndarray:
    """n cameras on a ring looking at the origin, turned a little at random."""
    out = []
    for a in np.linspace(0, 2 * np.pi, n, endpoint=False):
        c = np.array([3 * np.cos(a), 3 * np.sin(a), 0.3 * rng.standard_normal()])
        z = -c / np.linalg.norm(c)
        x = np.cross([0, 0, 1.0], z)
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z], 1) @ Rotation.from_rotvec(rng.normal(0, 0.05, 3)).as_matrix()
        P = np.eye(4)
        P[:3, :3], P[:3, 3] = R, c
        out.append(P)
    return np.stack(out)


def test_the_relative_rotation_of_a_pair_is_its_essential_matrix_s():
    rng = np.random.default_rng(0)
    K = Intrinsics(320, 240, 250.0, 250.0, 159.5, 119.5)
    P = _ring(12, rng)[[0, 1]]
    X = rng.uniform(-1, 1, (200, 3))
    pix = []
    for c2w in P:
        xc = (X - c2w[:3, 3]) @ c2w[:3, :3]
        pix.append(xc[:, :2] / xc[:, 2:] * 250.0 + [159.5, 119.5] + rng.normal(0, 0.3, (200, 2)))
    (r,) = relative_rotations([(0, 1, pix[0], pix[1])], [K, K])
    truth = P[1][:3, :3].T @ P[0][:3, :3]  # camera 0's axes in camera 1's frame
    assert (r.i, r.j) == (0, 1) and r.inliers > 180
    assert _angle(r.R, truth) < 0.5  # 0.3 px of noise, 30 deg apart
    # the same matches through a 10x longer lens cover a few degrees of the view: no rotation
    tele = Intrinsics(320, 240, 2500.0, 2500.0, 159.5, 119.5)
    assert relative_rotations([(0, 1, pix[0], pix[1])], [tele, tele]) == []


def test_averaging_recovers_the_rotations_from_any_start_and_ignores_a_wrong_pair():
    rng = np.random.default_rng(1)
    truth = _ring(12, rng)[:, :3, :3]
    rel = []
    for i in range(12):
        for j in (i + 1, i + 2):
            j %= 12
            noise = Rotation.from_rotvec(rng.normal(0, np.radians(0.3), 3)).as_matrix()
            rel.append(RelativeRotation(i, j, noise @ truth[j].T @ truth[i], 100))
    rel[5] = RelativeRotation(rel[5].i, rel[5].j, Rotation.from_rotvec([0, 0, 1.0]).as_matrix() @ rel[5].R, 100)  # 57 deg off
    for off_deg in (5.0, 15.0):
        start = np.stack([R @ Rotation.from_rotvec(rng.normal(0, 1, 3) * np.radians(off_deg) / np.sqrt(3)).as_matrix()
                          for R in truth])
        R, info = average_rotations(start, rel)
        # one global rotation is free: compare the relative rotations of all frames to the first
        err = [_angle(R[0].T @ R[i], truth[0].T @ truth[i]) for i in range(12)]
        assert max(err) < 1.0, err  # 0.3 deg of noise per pair
        assert info["pairs"] == len(rel) and info["frames"] == 12 and info["median_residual_deg"] < 0.5
        # turned as a whole onto the start: the mean change is what the start was off, not more
        assert np.median([_angle(a, b) for a, b in zip(R, start)]) < 2.5 * off_deg


def test_fixed_frames_keep_their_rotation_and_fix_the_gauge():
    rng = np.random.default_rng(2)
    truth = _ring(8, rng)[:, :3, :3]
    rel = [RelativeRotation(i, (i + 1) % 8, truth[(i + 1) % 8].T @ truth[i], 50) for i in range(8)]
    start = truth.copy()
    start[3] = truth[3] @ Rotation.from_rotvec([0.0, 0.2, 0.0]).as_matrix()  # 11.5 deg off
    fixed = np.ones(8, bool)
    fixed[3] = False
    R, info = average_rotations(start, rel, fixed=fixed)
    assert np.array_equal(R[fixed], start[fixed]) and info["frames"] == 1
    assert _angle(R[3], truth[3]) < 1e-6
