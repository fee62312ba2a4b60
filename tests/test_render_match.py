"""Render-and-match against an exact map: the tiny synthetic room's ray caster."""

from __future__ import annotations

import numpy as np
import pytest

from wscloc.geometry import axis_angle_to_matrix, rotation_distance
from wscloc.geometry.camera import Intrinsics
from wscloc.render_match import RenderedView, RenderMatchConfig, matching_size, render_and_match
from wscloc.synth.renderer import render


def _exact_map(scene):
    calls = []

    def draw(c2w, K):
        calls.append(K)
        rgb, depth = render(scene, K, c2w)
        return RenderedView(rgb, depth)

    return draw, calls


def _offset(c2w: np.ndarray, shift: np.ndarray, axis_angle_deg: np.ndarray) -> np.ndarray:
    out = c2w.copy()
    out[:3, :3] = c2w[:3, :3] @ np.asarray(axis_angle_to_matrix(np.radians(axis_angle_deg)))
    out[:3, 3] = c2w[:3, 3] + shift
    return out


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
