"""Render-and-match against an exact map: the tiny synthetic room's ray caster."""

from __future__ import annotations


import numpy as np
import pytest
import torch

from wscloc.geometry import rotation_distance
from wscloc.geometry.camera import Intrinsics
from wscloc.render_match import RenderedView, RenderMatchConfig, matching_size, render_and_match
from wscloc.synth.renderer import render

from conftest import ExactField
from conftest import offset_pose as _offset


def _exact_map(scene):
    calls = []

    def draw(c2w, K):
        calls.append(K)
        rgb, depth = render(scene, K, c2w)
        return RenderedView(rgb, depth)

    return draw, calls


@pytest.fixture(scope="module")
def query(tiny_room):
    K = Intrinsics(160, 120, 130.0, 130.0, 79.5, 59.5)
    c2w = tiny_room.trajectory(3)[1]
    image, _ = render(tiny_room.scene, K, c2w)
    return K, c2w, image


def test_render_and_match_recovers_a_known_pose_offset(tiny_room, query):
    K, truth, image = query
    start = _offset(truth, np.array([0.12, -0.08, 0.05]), np.array([3.0, -4.0, 2.0]))
    draw, calls = _exact_map(tiny_room.scene)
    res = render_and_match(image, K, start, draw)
    assert res.accepted, res.reason
    assert res.inliers >= 25 and res.inlier_ratio > 0.5 and res.reprojection_px < 1.0
    assert np.linalg.norm(res.c2w[:3, 3] - truth[:3, 3]) < 0.01  # from 15 cm off
    assert rotation_distance(res.c2w[:3, :3], truth[:3, :3], degrees=True) < 0.3  # from 5.4 deg off
    assert 2 <= res.rounds == len(calls) <= 4
    # a big image is matched at the configured width, with the intrinsics scaled to it
    assert matching_size(Intrinsics(640, 480, 520.0, 520.0, 319.5, 239.5), 160).K == pytest.approx(K.K, abs=1e-9)


def test_render_and_match_refuses_when_the_render_shows_something_else(tiny_room, query):
    K, truth, image = query
    away = _offset(truth, np.zeros(3), np.array([0.0, 180.0, 0.0]))  # facing the opposite wall
    draw, _ = _exact_map(tiny_room.scene)
    res = render_and_match(image, K, away, draw, RenderMatchConfig(iterations=2))
    assert not res.accepted and res.reason
    assert res.to_dict()["accepted"] is False


def test_completion_places_an_interpolated_frame_and_drops_what_it_cannot(tiny_room, monkeypatch):
    from wscloc.features import luminance_histogram
    from wscloc.nerf import completion
    from wscloc.nerf.config import make_config
    from wscloc.nerf.data import TrainingData
    from wscloc.nerf.trainer import Trainer
    from wscloc.stages.nerf import refined_status

    K = Intrinsics(160, 120, 130.0, 130.0, 79.5, 59.5)
    truth = tiny_room.trajectory(5, span=0.6)
    images = [(render(tiny_room.scene, K, P)[0] * 255).round().astype(np.uint8) for P in truth]
    init = truth.copy()
    init[2] = _offset(truth[2], np.array([0.1, 0.05, -0.05]), np.array([0.0, 8.0, 3.0]))  # a poor interpolation
    images[4] = np.full_like(images[4], 128)  # a frame nothing can place: a blank image
    flags = {f"f{i}": ("interpolated" if i in (2, 4) else "registered") for i in range(5)}
    data = TrainingData(names=[f"f{i}" for i in range(5)], images=images, intrinsics=[K] * 5, init_c2w=init,
                        histograms=np.stack([luminance_histogram(im) for im in images]), sequences=["s"] * 5,
                        time_indices=list(range(0, 50, 10)), flags=flags, points=None)
    tr = Trainer(data, make_config("tiny", steps=10), tensorboard=False)
    assert tr.active.tolist() == [True, True, False, True, False]
    drawn = []
    sample = tr.rays.sample
    monkeypatch.setattr(tr.rays, "sample", lambda g, frames, *a: drawn.append(frames.tolist()) or sample(g, frames, *a))
    tr.train_step()
    assert drawn == [[0, 1, 3]]  # frames with interpolated labels train nothing until placed
    monkeypatch.setattr(completion, "NerfRenderer", ExactField(tiny_room.scene))
    results = completion.complete_frames(tr)
    assert results["f2"].accepted and "f2" in tr.placements
    placed = tr.refined_c2w()[2]
    assert np.linalg.norm(placed[:3, 3] - truth[2][:3, 3]) < 0.01
    assert rotation_distance(placed[:3, :3], truth[2][:3, :3], degrees=True) < 0.3
    assert not results["f4"].accepted and tr.active.tolist() == [True, True, True, True, False]
    status, dropped = refined_status(tr)
    assert status == {"f0": "registered", "f1": "registered", "f2": "completed", "f3": "registered"}
    assert [d["name"] for d in dropped] == ["f4"]
    assert "not placed by the radiance field: only 0 SIFT keypoints" in dropped[0]["reason"]
    # a frame whose rotation alone is known stays a (rotation-only) label, never trained on here
    tr.data.flags["f4"] = "oriented"
    status, dropped = refined_status(tr)
    assert status["f4"] == "oriented" and dropped == [] and not bool(tr.active[4])


def test_completion_starts_once_per_distinct_pose_and_first_from_a_known_rotation():
    from types import SimpleNamespace

    from wscloc.nerf.completion import _starts

    poses = np.stack([np.eye(4)] * 4)
    for k in range(4):
        poses[k, :3, 3] = [0.1 * k, 0.0, 0.0]
    known = _offset(poses[0], np.zeros(3), np.array([0.0, 20.0, 0.0]))
    init = poses.copy()
    init[0] = known
    data = SimpleNamespace(names=["a", "b", "c", "d"], sequences=["s"] * 4, time_indices=[0, 10, 20, 30],
                           init_c2w=init, flags={"a": "interpolated"})
    tr = SimpleNamespace(data=data, active=torch.tensor([False, True, True, True]))
    # before the first placed frame the interpolation is that frame's pose: one start, not two
    starts = _starts(tr, 0, poses)
    assert len(starts) == 1 and np.allclose(starts[0], poses[1])
    data.flags["a"] = "oriented"  # its rotation is known: tried first, at the interpolated centre
    starts = _starts(tr, 0, poses)
    assert len(starts) == 2
    np.testing.assert_allclose(starts[0][:3, :3], known[:3, :3])
    np.testing.assert_allclose(starts[0][:3, 3], poses[1][:3, 3])
    assert np.allclose(starts[1], poses[1])


def test_completion_places_frames_against_placed_ones_outward_along_the_sequence(tiny_room, monkeypatch):
    """Frames 1 and 2 unregistered; frame 2 shares matches with registered frame 3 only, frame
    1 with frame 2 only.  Frame 2 is placed from frame 3's keypoints lifted by the field's
    depth; then frame 1 from frame 2's."""
    from wscloc.features import luminance_histogram
    from wscloc.nerf import completion
    from wscloc.nerf.config import make_config
    from wscloc.nerf.data import TrainingData
    from wscloc.nerf.trainer import Trainer

    K = tiny_room.intrinsics
    truth = tiny_room.trajectory(5, span=0.6)
    images = [(render(tiny_room.scene, K, P)[0] * 255).round().astype(np.uint8) for P in truth]
    init = truth.copy()
    init[1] = _offset(truth[1], np.array([0.1, 0.05, -0.05]), np.array([0.0, 8.0, 3.0]))
    init[2] = _offset(truth[2], np.array([-0.1, 0.05, 0.0]), np.array([5.0, -6.0, 0.0]))
    pairs = [(a, b, *tiny_room.exact_matches(truth[a], truth[b], step=2)) for a, b in ((1, 2), (2, 3))]
    flags = {f"f{i}": ("interpolated" if i in (1, 2) else "registered") for i in range(5)}
    data = TrainingData(names=[f"f{i}" for i in range(5)], images=images, intrinsics=[K] * 5, init_c2w=init,
                        histograms=np.stack([luminance_histogram(im) for im in images]), sequences=["s"] * 5,
                        time_indices=list(range(0, 50, 10)), flags=flags, points=None, match_pairs=pairs)
    tr = Trainer(data, make_config("tiny", steps=10), tensorboard=False)
    monkeypatch.setattr(completion, "NerfRenderer", ExactField(tiny_room.scene))
    monkeypatch.setattr(completion, "render_and_match", lambda *a, **k: pytest.fail("render-and-match was not needed"))
    results = completion.complete_frames(tr)
    assert results["f1"].accepted and results["f2"].accepted and tr.active.all()
    assert {tr.placements[n]["method"] for n in ("f1", "f2")} == {"against placed frames"}
    for i in (1, 2):
        placed = tr.refined_c2w()[i]
        assert np.linalg.norm(placed[:3, 3] - truth[i][:3, 3]) < 3e-3  # from 12 cm off; depth read at whole pixels
        assert rotation_distance(placed[:3, :3], truth[i][:3, :3], degrees=True) < 0.05  # from 8 deg off


def test_pose_spread_matches_monte_carlo_and_flags_bunched_points():
    import cv2

    from wscloc.render_match import pose_spread

    rng = np.random.default_rng(0)
    c2w = _offset(np.eye(4), np.array([0.2, -0.1, 0.3]), np.array([5.0, -3.0, 8.0]))

    def points(half_width):  # points 2-4 units in front of the camera, within +-half_width of the view
        xy = rng.uniform(-half_width, half_width, (60, 2))
        z = rng.uniform(2.0, 4.0, 60)
        pc = np.concatenate([xy * z[:, None], z[:, None]], 1)
        return pc @ c2w[:3, :3].T + c2w[:3, 3], xy

    sigma = 1e-3
    X, xy = points(0.5)
    centre, rot = pose_spread(X, xy, c2w, sigma)
    assert pose_spread(X, xy, c2w, 2 * sigma) == pytest.approx((2 * centre, 2 * rot), rel=1e-6)
    # against repeated PnP on noisy observations
    found = []
    for _ in range(300):
        noisy = xy + sigma * rng.normal(size=xy.shape)
        ok, rvec, tvec = cv2.solvePnP(X.reshape(-1, 1, 3), noisy.reshape(-1, 1, 2), np.eye(3), None,
                                      flags=cv2.SOLVEPNP_ITERATIVE)
        R, _ = cv2.Rodrigues(rvec)
        found.append(-R.T @ tvec.ravel())
    mc = float(np.sqrt(np.trace(np.cov(np.array(found).T))))
    assert centre == pytest.approx(mc, rel=0.25)
    # as many points bunched in a small part of the view leave the centre far looser
    Xb, xyb = points(0.05)
    assert pose_spread(Xb, xyb, c2w, sigma)[0] > 3 * centre
