"""Bundle adjustment of given labels (`wscloc.sfm.adjust`) against exact geometry."""

from __future__ import annotations

import math

import numpy as np

from wscloc.geometry.camera import Intrinsics, look_at, project
from wscloc.geometry.lie import so3_exp
from wscloc.geometry.rotations import rotation_distance
from wscloc.metrics import aligned_pose_errors
from wscloc.geometry.align import align_poses_sim3
from wscloc.sfm.adjust import AdjustOptions, _label_gauge, adjust_given_poses

K = Intrinsics(320, 240, 280.0, 280.0, 159.5, 119.5)


def walk(n: int = 8, low=(-3, -1.5, 3), high=(3, 1.5, 6), seed: int = 3):
    """n cameras along an arc, looking at a cloud of points in the box [low, high] ahead (3-6
    units by default)."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(low, high, size=(600, 3))
    P = np.stack([look_at(np.array([0.4 * i - 1.4, 0.05 * math.sin(i), 0.1 * math.cos(i)]), np.array([0.0, 0.0, 4.5]),
                          np.array([0.0, -1.0, 0.0])) for i in range(n)])
    return X, P


def exact_pairs(X, P, step: int = 2, select=None):
    """Every pair up to ``step`` frames apart: the pixels of the points both see (the same point
    has the same pixel in every pair, as prepare's keypoints do, so tracks chain)."""
    uv, ok = [], []
    for c in P:
        u, z = project(X, K.K, c)
        uv.append(u)
        ok.append((z > 0) & (u[:, 0] >= 0) & (u[:, 0] <= K.width - 1) & (u[:, 1] >= 0) & (u[:, 1] <= K.height - 1))
    pairs = []
    for i in range(len(P)):
        for j in range(i + 1, min(i + step + 1, len(P))):
            m = ok[i] & ok[j]
            if select is not None:
                m &= select(i, j)
            pairs.append((i, j, uv[i][m], uv[j][m]))
    return pairs


def noisy(P, t: float, r_deg: float, seed: int = 1):
    rng = np.random.default_rng(seed)
    out = P.copy()
    for i in range(len(P)):
        axis = rng.normal(size=3)
        out[i, :3, :3] = so3_exp(axis / np.linalg.norm(axis) * math.radians(r_deg)) @ P[i, :3, :3]
        d = rng.normal(size=3)
        out[i, :3, 3] += d / np.linalg.norm(d) * t
    return out


def test_noisy_labels_come_back_to_the_exact_geometry_and_held_frames_stay():
    X, P = walk(8)
    P0 = noisy(P, 0.1, 3.0)
    free = np.ones(8, bool)
    free[[0, 5]] = False
    P0[~free] = P[~free]  # the held frames (SfM's) are exact and fix the gauge with the priors
    seq, t = ["s"] * 8, list(range(8))
    res = adjust_given_poses(P0, [K] * 8, exact_pairs(X, P), free, np.ones(8, bool), seq, t)
    assert res.adjusted.tolist() == free.tolist(), res.info
    assert np.array_equal(res.c2w[~free], P0[~free])
    before = aligned_pose_errors(P0, P)
    after = aligned_pose_errors(res.c2w, P)
    # 0.1 units / 3 deg of noise on a 3-unit walk: exact matches place the cameras to ~1e-4
    assert np.max(after["trans_err"]) < 2e-3 and np.max(after["rot_err_deg"]) < 0.02, (after["trans_err"], after["rot_err_deg"])
    assert np.median(before["trans_err"]) > 0.05
    # the held frames fix the gauge: no Sim(3) needed
    err = [np.linalg.norm(res.c2w[i, :3, 3] - P[i, :3, 3]) for i in range(8)]
    assert max(err) < 5e-3, err
    assert res.info["adjusted"] == 6 and res.info["prior_sigma"] > 0


def test_without_held_frames_the_centre_priors_fix_the_gauge():
    X, P = walk(8)
    P0 = noisy(P, 0.1, 3.0, seed=2)
    res = adjust_given_poses(P0, [K] * 8, exact_pairs(X, P), np.ones(8, bool), np.ones(8, bool), ["s"] * 8,
                             list(range(8)))
    after = aligned_pose_errors(res.c2w, P)
    assert np.max(after["trans_err"]) < 2e-3 and np.max(after["rot_err_deg"]) < 0.02
    # the scene stays where the labels put it: its centroid within the noise of the labels'
    shift = np.linalg.norm(res.c2w[:, :3, 3].mean(0) - P0[:, :3, 3].mean(0))
    assert shift < 0.1, shift


def test_a_frame_whose_matches_cover_a_narrow_view_is_held_at_its_label():
    X, P = walk(8)
    P0 = noisy(P, 0.1, 3.0, seed=4)
    u3, _ = project(X, K.K, P[3])
    near_centre = np.linalg.norm(u3 - [159.5, 119.5], axis=1) < 20  # about 8 deg of the view

    def select(i, j):
        return near_centre if 3 in (i, j) else np.ones(len(X), bool)

    res = adjust_given_poses(P0, [K] * 8, exact_pairs(X, P, select=select), np.ones(8, bool), np.ones(8, bool),
                             ["s"] * 8, list(range(8)))
    assert not res.adjusted[3] and res.adjusted.sum() == 7 and res.info["held_narrow"] == 1
    assert np.array_equal(res.c2w[3], P0[3])
    others = aligned_pose_errors(res.c2w, P, fit_mask=res.adjusted)
    assert np.max(others["trans_err"][res.adjusted]) < 5e-3


def test_nothing_to_adjust_comes_back_unchanged_with_the_reason():
    X, P = walk(4)
    P0 = noisy(P, 0.1, 3.0)
    res = adjust_given_poses(P0, [K] * 4, [], np.ones(4, bool), np.ones(4, bool), ["s"] * 4, list(range(4)))
    assert np.array_equal(res.c2w, P0) and not res.adjusted.any() and "verified pair" in res.info["skipped"]
    # frames out of training (inactive) are neither adjusted nor used
    res = adjust_given_poses(P0, [K] * 4, exact_pairs(X, P), np.ones(4, bool), np.array([1, 0, 0, 0], bool),
                             ["s"] * 4, list(range(4)))
    assert np.array_equal(res.c2w, P0) and not res.adjusted.any()
    rot = [rotation_distance(a[:3, :3], b[:3, :3], degrees=True) for a, b in zip(res.c2w, P0)]
    assert max(rot) == 0.0


LONG = Intrinsics(320, 240, 1400.0, 1400.0, 159.5, 119.5)  # a 13-deg view, like the dino ring's long lens


def long_lens_walk(n: int = 8):
    """The walk's cameras looking at a small cloud 4-5 units ahead, which fills a long lens's view."""
    return walk(n, (-0.45, -0.35, 4.0), (0.45, 0.35, 5.0), seed=5)


def pairs_through(X, P, K_, links):
    """The exact matches of the frame pairs ``links``, as prepare's pairs."""
    uv, ok = [], []
    for c in P:
        u, z = project(X, K_.K, c)
        uv.append(u)
        ok.append((z > 0) & (u[:, 0] >= 0) & (u[:, 0] <= K_.width - 1) & (u[:, 1] >= 0) & (u[:, 1] <= K_.height - 1))
    return [(i, j, uv[i][ok[i] & ok[j]], uv[j][ok[i] & ok[j]]) for i, j in links]


def test_a_long_lens_whose_whole_view_is_narrow_is_still_adjusted():
    # the view-span guard is a share of the field of view and the first threshold an angle: a
    # 13-deg lens with labels 2 deg off (50 px) comes back to the exact geometry
    X, P = long_lens_walk(8)
    P0 = noisy(P, 0.05, 2.0, seed=6)
    links = [(i, j) for i in range(8) for j in range(i + 1, min(i + 3, 8))]
    res = adjust_given_poses(P0, [LONG] * 8, pairs_through(X, P, LONG, links), np.ones(8, bool), np.ones(8, bool),
                             ["s"] * 8, list(range(8)))
    assert res.adjusted.all() and res.info["held_narrow"] == 0, res.info
    assert res.info["start_px"] > 20.0  # labels 2 deg off leave tens of pixels at this focal
    after = aligned_pose_errors(res.c2w, P)
    assert np.max(after["rot_err_deg"]) < 0.05 and np.max(after["trans_err"]) < 5e-3, after
    assert np.median(aligned_pose_errors(P0, P)["rot_err_deg"]) > 1.5


def test_a_two_frame_group_over_a_narrow_view_keeps_its_labels():
    # frames 6 and 7 match only each other: two-view geometry over a long lens's 13 deg, where
    # a turn trades against a shift, so they are held; frames 0-5 are adjusted
    X, P = long_lens_walk(8)
    P0 = noisy(P, 0.05, 2.0, seed=7)
    links = [(i, j) for i in range(6) for j in range(i + 1, min(i + 3, 6))] + [(6, 7)]
    res = adjust_given_poses(P0, [LONG] * 8, pairs_through(X, P, LONG, links), np.ones(8, bool), np.ones(8, bool),
                             ["s"] * 8, list(range(8)))
    assert res.adjusted.tolist() == [True] * 6 + [False] * 2, res.info
    assert res.info["held_pair"] == 2 and np.array_equal(res.c2w[6:], P0[6:])
    after = aligned_pose_errors(res.c2w, P, fit_mask=res.adjusted)
    assert np.max(after["rot_err_deg"][:6]) < 0.05


def test_the_label_gauge_recovers_a_similarity_that_collinear_centres_leave_free():
    # a group's gauge from its labels: centres on one line fix no turn about it, the labels'
    # rotations do; with exact labels the similarity comes back exactly
    Rg = so3_exp(np.array([0.3, -0.5, 0.2]))
    s, t = 1.7, np.array([0.5, -2.0, 1.0])
    rng = np.random.default_rng(8)
    A = np.stack([np.eye(4) for _ in range(4)])
    for i in range(4):
        A[i, :3, :3] = so3_exp(rng.normal(size=3) * 0.3)
        A[i, :3, 3] = [0.7 * i, 0.0, 0.0]
    L = align_poses_sim3(A, s, Rg, t)
    s_, R_, t_ = _label_gauge(A, L, sigma=0.1)
    assert abs(s_ - s) < 1e-9 and rotation_distance(R_, Rg, degrees=True) < 1e-6 and np.allclose(t_, t, atol=1e-9)
    # label rotations 5 deg off each: the gauge's turn is their mean, far better than any one
    Ln = L.copy()
    for i in range(4):
        Ln[i, :3, :3] = so3_exp(rng.normal(size=3) * math.radians(5.0) / math.sqrt(3)) @ L[i, :3, :3]
    _, R_, _ = _label_gauge(A, Ln, sigma=0.1)
    one = np.median(rotation_distance(Ln[:, :3, :3], L[:, :3, :3], degrees=True))
    assert rotation_distance(R_, Rg, degrees=True) < one


def test_the_last_round_at_one_pixel_drops_the_matches_tail():
    # 8 % of the matches 2.5 px off (a tail of poor matches): kept by the 4-px rounds, they
    # pull the poses; the 1-px round drops them
    X, P = walk(8)
    P0 = noisy(P, 0.1, 3.0, seed=9)
    rng = np.random.default_rng(10)
    pairs = []
    for i, j, u, v in exact_pairs(X, P):
        v = v.copy()
        bad = rng.random(len(v)) < 0.08
        a = rng.uniform(0.0, 2.0 * math.pi, int(bad.sum()))
        v[bad] += 2.5 * np.stack([np.cos(a), np.sin(a)], -1)
        pairs.append((i, j, u, v))
    args = (P0, [K] * 8, pairs, np.ones(8, bool), np.ones(8, bool), ["s"] * 8, list(range(8)))
    with_last = aligned_pose_errors(adjust_given_poses(*args).c2w, P)
    without = aligned_pose_errors(adjust_given_poses(*args, options=AdjustOptions(polish_px=0.0)).c2w, P)
    assert np.median(with_last["rot_err_deg"]) < 0.5 * np.median(without["rot_err_deg"]), (with_last, without)
    assert np.median(with_last["trans_err"]) < 0.5 * np.median(without["trans_err"])
    assert np.max(with_last["rot_err_deg"]) < 0.02
