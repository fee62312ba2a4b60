"""SfM (`wscloc.sfm`): COLMAP's conventions, pair choice, the merge, the relative-pose step and
the two-view geometry it rests on (`wscloc.geometry.twoview`)."""

from __future__ import annotations

import math

import numpy as np
import pycolmap
import pytest

from wscloc.geometry import rotation_distance, so3_exp
from wscloc.geometry.camera import Intrinsics, look_at, project
from wscloc.geometry.twoview import (
    closest_point_to_rays,
    closest_point_uncertainty,
    epipolar_distances,
    fundamental_from_poses,
    sampson_distances,
    translation_given_rotation,
)
from wscloc.run_dir import RunDir
from wscloc.sfm import SfmImage, SfmOptions, run_sfm
from wscloc.sfm.database import (
    c2w_from_cam_from_world,
    colmap_camera_params,
    image_pairs,
    sift_descriptors_to_colmap,
    verified_matches,
)
from wscloc.sfm.link import add_posed_images, link_poses
from wscloc.sfm.mapping import c2w_by_image_name
from wscloc.sfm.merge import anchored_scale, anchored_sim3, shared_frame_rotations, sim3_pose

K_SMALL = Intrinsics(64, 48, 60.0, 60.0, 31.5, 23.5)


def _rot(axis, deg):
    return np.asarray(so3_exp(np.asarray(axis, float) / np.linalg.norm(axis) * math.radians(deg)))


def _look_at(centre, target):
    """c2w (OpenCV axes) at ``centre`` looking at ``target``, world y down."""
    return look_at(centre, target, up=[0.0, -1.0, 0.0])


def _project(K, c2w, X):
    cam = (X - c2w[:3, 3]) @ c2w[:3, :3]
    uv = cam @ K.T
    return uv[:, :2] / uv[:, 2:]


def _normalised(c2w, X):
    cam = (X - c2w[:3, 3]) @ c2w[:3, :3]
    return cam[:, :2] / cam[:, 2:]


def _sfm_images(run: RunDir) -> list[SfmImage]:
    return [SfmImage(f.name, f.image, f.sequence, f.time_index, f.intrinsics) for f in run.frames("train")]


# -- run_sfm on the tiny scene -------------------------------------------------------------

def test_colmap_defaults_preset_runs_on_the_same_frames(tiny_run, tmp_path):
    rd = RunDir(tiny_run)
    frames = rd.frames("train")
    res = run_sfm(_sfm_images(rd), rd.images_dir, tmp_path / "w", SfmOptions.from_preset("colmap-defaults"))
    assert set(res.poses) <= {f.name for f in frames} and len(res.poses) >= 3
    assert [s.name for s in res.steps] == ["features", "matching", "mapping"]


# -- database: pairs and COLMAP's conventions ----------------------------------------------

def test_pairs_capture_order_plus_keyframes():
    ims = [SfmImage(f"{s}/{i}", f"{s}_{i:03d}.png", s, 10 * i, K_SMALL) for s in "ab" for i in range(50)]
    few = image_pairs(ims[:12], SfmOptions())
    assert len(few) == 12 * 11 // 2  # small set: every pair
    many = set(image_pairs(ims, SfmOptions(exhaustive_max_images=20, keyframes=20, sequential_overlap=3)))
    assert all(frozenset(p) for p in many) and len({frozenset(p) for p in many}) == len(many)
    # Capture order: each frame with its next 3 in its own sequence.
    assert {("a_010.png", "a_011.png"), ("a_010.png", "a_013.png")} <= many
    assert ("a_010.png", "a_014.png") not in many
    # Keyframes (every 5th of 100) link the two sequences.
    assert ("a_000.png", "b_000.png") in many and ("a_005.png", "b_045.png") in many
    assert not any(a[0] != b[0] and (int(a[2:5]) % 5 or int(b[2:5]) % 5) for a, b in many)


def test_colmap_conventions():
    model, params = colmap_camera_params(K_SMALL)
    assert model == "PINHOLE" and params == [60.0, 60.0, 32.0, 24.0]  # COLMAP's pixel centres at +0.5
    model, params = colmap_camera_params(Intrinsics(64, 48, 60.0, 61.0, 31.5, 23.5, (0.1, -0.01, 0.0, 0.001)))
    assert model == "OPENCV" and params[4:] == [0.1, -0.01, 0.0, 0.001]

    c2w = _look_at(np.array([0.9, 0.2, 0.4]), [0.0, 0.1, 5.0])
    R, t = c2w[:3, :3].T, -c2w[:3, :3].T @ c2w[:3, 3]
    cam_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(R), t)
    np.testing.assert_allclose(c2w_from_cam_from_world(cam_from_world), c2w, atol=1e-12)
    d = np.abs(np.random.default_rng(0).normal(size=(5, 128))) * 40
    u8 = sift_descriptors_to_colmap(d)
    ref = np.sqrt(d / d.sum(1, keepdims=True))  # L1-root: unit L2 norm
    np.testing.assert_allclose(u8 / 512.0, np.minimum(ref, 255 / 512), atol=1 / 1024 + 1e-12)


# -- merge anchored on one shared frame ----------------------------------------------------

def _anchored_case(wrong_scale_copy: bool = False):
    """Main-model frames (world), a sub-model = the world through a known similarity, sharing
    the anchor frame; evidence = exact matches of the sub-model's new frames with main frames."""
    rng = np.random.default_rng(0)
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    X = rng.uniform([-2, -1, 4], [2, 1, 7], size=(150, 3))
    world = {n: _look_at(np.array([x, 0.1 * i, 0.0]), [0.0, 0.0, 5.5])
             for i, (n, x) in enumerate([("anchor", 0.0), ("m1", 1.0), ("m2", -1.2), ("n1", 0.5), ("n2", -0.6)])}
    s_true, R_true, t_true = 0.4, _rot([1, 2, 3], 35.0), np.array([3.0, -1.0, 2.0])  # source -> main
    src = {n: sim3_pose(c, 1 / s_true, R_true.T, -R_true.T @ t_true / s_true) for n, c in world.items()
           if n in ("anchor", "n1", "n2")}
    evidence = []
    for n in ("n1", "n2"):
        for m in ("m1", "m2"):
            evidence.append((K, src[n], _project(K, world[n], X), K, world[m], _project(K, world[m], X)))
            if wrong_scale_copy:
                # Repeated texture: a second, self-consistent set of matches that fits twice the scale.
                wrong = world[n].copy()
                wrong[:3, 3] = world["anchor"][:3, 3] + 2.0 * (world[n][:3, 3] - world["anchor"][:3, 3])
                evidence.append((K, src[n], _project(K, wrong, X), K, world[m], _project(K, world[m], X)))
    return world, src, evidence, s_true, K


def test_anchored_merge_recovers_a_known_similarity_from_one_shared_frame():
    world, src, evidence, s_true, _ = _anchored_case()
    s, support, rival = anchored_scale(src["anchor"], world["anchor"], evidence, max_px=1.0, s0=1.0)
    assert abs(s / s_true - 1) < 2e-3
    assert support == 4 * 150 and rival < 0.2 * support  # one clear peak
    sim = anchored_sim3(src["anchor"], world["anchor"], s)
    np.testing.assert_allclose(sim3_pose(src["anchor"], *sim), world["anchor"], atol=1e-9)  # the anchor exactly
    for n in ("n1", "n2"):
        moved = sim3_pose(src[n], *sim)
        np.testing.assert_allclose(moved[:3, :3], world[n][:3, :3], atol=1e-9)
        assert np.linalg.norm(moved[:3, 3] - world[n][:3, 3]) < 2e-3


def test_anchored_merge_scale_is_not_fixed_by_the_anchor_nor_by_two_peaks():
    world, src, evidence, _, K = _anchored_case()
    margin = SfmOptions().merge_min_inliers
    # Matches with the anchor itself fit every scale (the epipolar geometry ignores scale).
    X = np.random.default_rng(1).uniform([-2, -1, 4], [2, 1, 7], size=(100, 3))
    only_anchor = [(K, src["n1"], _project(K, world["n1"], X), K, world["anchor"], _project(K, world["anchor"], X))]
    _, support, rival = anchored_scale(src["anchor"], world["anchor"], only_anchor, max_px=1.0)
    assert support == 100 and support - rival < margin
    # Two self-consistent geometries (repeated texture) at scales 2x apart: no unique scale.
    _, _, evidence2, _, _ = _anchored_case(wrong_scale_copy=True)
    _, support, rival = anchored_scale(src["anchor"], world["anchor"], evidence2, max_px=1.0)
    assert support >= 4 * 150 and support - rival < margin
    assert anchored_scale(src["anchor"], world["anchor"], [], max_px=1.0)[1:] == (0, 0)


def test_an_unmerged_models_frames_get_their_rotation_through_the_shared_frames():
    world, src, _, _, _ = _anchored_case()
    opt = SfmOptions()
    main = {n: world[n] for n in ("anchor", "m1", "m2")}
    rot = shared_frame_rotations(src, main, ["n1", "n2"], opt)
    assert sorted(rot) == ["n1", "n2"]
    for n in ("n1", "n2"):  # whatever the sub-model's scale, its rotations carry over exactly
        assert rotation_distance(rot[n][0], world[n][:3, :3], degrees=True) < 1e-6
    # a second shared frame that agrees: the same rotations
    src2 = {**src, "m1": sim3_pose(world["m1"], 1 / 0.4, _rot([1, 2, 3], 35.0).T, np.zeros(3))}
    src2["m1"][:3, :3] = src["anchor"][:3, :3] @ world["anchor"][:3, :3].T @ world["m1"][:3, :3]
    rot2 = shared_frame_rotations(src2, main, ["n1"], opt)
    assert rotation_distance(rot2["n1"][0], world["n1"][:3, :3], degrees=True) < 1e-6
    # one that disagrees by 10 deg: the models contradict each other, no rotation is given
    src2["m1"][:3, :3] = _rot([0, 0, 1], 10.0) @ src2["m1"][:3, :3]
    assert shared_frame_rotations(src2, main, ["n1"], opt) == {}
    assert shared_frame_rotations({n: src[n] for n in ("n1", "n2")}, main, ["n1", "n2"], opt) == {}


# -- two-view geometry -----------------------------------------------------------------------

def test_fundamental_from_poses_satisfies_projections():
    rng = np.random.default_rng(3)
    K = Intrinsics(320, 240, 260.0, 260.0, 159.5, 119.5).K
    c1, c2 = np.eye(4), np.eye(4)
    c1[:3, :3], c1[:3, 3] = _rot([0, 1, 0], 5.0), [0.1, -0.2, 0.0]
    c2[:3, :3], c2[:3, 3] = _rot([0, 1, 0], -8.0), [0.6, 0.1, 0.3]
    X = rng.uniform([-1, -1, 3], [1, 1, 5], (30, 3))
    x1, _ = project(X, K, c1)
    x2, _ = project(X, K, c2)
    F = fundamental_from_poses(K, c1, K, c2)
    assert np.max(epipolar_distances(F, x1, x2)) < 1e-8
    assert np.max(sampson_distances(F, x1, x2)) < 1e-8
    assert np.min(epipolar_distances(F, x1, x2 + [0.0, 3.0])) > 0.5  # an offset point is off its line


def test_translation_given_rotation_recovers_direction_and_sign_among_outliers():
    rng = np.random.default_rng(3)
    X = rng.uniform([-3, -2, 2], [3, 2, 12], size=(60, 3))  # depth varies: the direction is well fixed
    a = _look_at(np.array([0.0, 0.0, 0.0]), [0.0, 0.0, 5.5])
    b = _look_at(np.array([0.8, -0.2, 0.3]), [0.3, 0.0, 5.5])
    R = b[:3, :3].T @ a[:3, :3]  # x_b = R x_a + t
    t_true = b[:3, :3].T @ (a[:3, 3] - b[:3, 3])
    t_true /= np.linalg.norm(t_true)
    y_a, y_b = _normalised(a, X), _normalised(b, X)
    y_b[:40] = rng.uniform(-0.5, 0.5, size=(40, 2))  # two thirds outliers
    t, inl, std = translation_given_rotation(R, y_a, y_b, max_err=1.0 / 300)
    # Within a fraction of a degree (an outlier may fall within the threshold), the sign too
    # (in front of both cameras).
    assert np.degrees(np.arccos(np.clip(t @ t_true, -1, 1))) < 0.2
    assert inl[40:].all() and inl[:40].sum() <= 3
    t_clean, inl_clean, std_clean = translation_given_rotation(R, y_a[40:], y_b[40:], max_err=1.0 / 300)
    np.testing.assert_allclose(t_clean, t_true, atol=1e-9)
    # The same matches under a rotation 10 degrees off fit no direction well.
    _, inl_wrong, _ = translation_given_rotation(_rot([0, 1, 0], 10.0) @ R, y_a, y_b, max_err=1.0 / 300)
    assert inl_wrong.sum() < 10
    assert translation_given_rotation(R, y_a[:1], y_b[:1], 1.0)[0] is None


def test_closest_point_to_rays_meets_crossing_rays_and_measures_skew_ones():
    p = np.array([1.0, 2.0, 3.0])
    o = np.array([[0.0, 0.0, 0.0], [4.0, 0.0, 1.0]])
    x, along, gap = closest_point_to_rays(o, (p - o) * [[2.0], [0.5]])  # lengths do not matter
    np.testing.assert_allclose(x, p, atol=1e-12)
    np.testing.assert_allclose(along, np.linalg.norm(p - o, axis=1), atol=1e-12)
    np.testing.assert_allclose(gap, 0.0, atol=1e-12)
    # Two skew lines 2 apart: x axis at z = 0, y axis at z = 2; the point is midway.
    x, along, gap = closest_point_to_rays([[-5.0, 0.0, 0.0], [0.0, -3.0, 2.0]], [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    np.testing.assert_allclose(x, [0.0, 0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(along, [5.0, 3.0], atol=1e-12)
    np.testing.assert_allclose(gap, [1.0, 1.0], atol=1e-12)


def test_closest_point_uncertainty_grows_as_the_rays_become_parallel():
    # Perpendicular rays, each 10 from the point, 0.01 rad each: 0.1 across each ray; along
    # one ray only the other fixes the point, to 0.1.
    d = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    u = closest_point_uncertainty(d, np.array([10.0, 10.0]), np.array([0.01, 0.01]))
    assert u == pytest.approx(0.1, rel=1e-12)
    # 10 deg apart: along their bisector the point is fixed only through the angle between them,
    # 0.1 / sqrt(1 - cos 10 deg).
    narrow = np.array([[1.0, 0.0, 0.0], [math.cos(math.radians(10)), math.sin(math.radians(10)), 0.0]])
    u_narrow = closest_point_uncertainty(narrow, np.array([10.0, 10.0]), np.array([0.01, 0.01]))
    assert u_narrow == pytest.approx(0.1 / math.sqrt(2) / math.sin(math.radians(5)), rel=1e-9)
    assert closest_point_uncertainty(np.array([[1.0, 0, 0], [2.0, 0, 0]]), np.array([1.0, 2.0]),
                                     np.array([0.01, 0.01])) == math.inf


# -- leftover frames posed from relative poses ---------------------------------------------

def test_link_poses_refuse_cameras_on_a_line_and_a_dropped_frame_goes_back_into_the_model(tiny_run, tmp_path):
    """On COLMAP's model of the tiny scene (one nearly straight path): a registered frame taken
    out of the model is not re-posed from relative poses, because rays from cameras on one line
    leave its position along the line free, and the reasons say so.  Put back at its pose, the
    frame is registered again and COLMAP triangulates its matches."""
    run = RunDir(tiny_run)
    frames = run.frames("train")
    images = _sfm_images(run)
    work = tmp_path / "sfm"
    res = run_sfm(images, run.images_dir, work, SfmOptions())
    assert len(res.poses) == len(frames) and not res.linked  # nothing left to link
    model = max((pycolmap.Reconstruction(str(p.parent)) for p in work.rglob("images.bin")),
                key=lambda r: r.num_reg_images())
    before = c2w_by_image_name(model)
    db = work / "database.db"
    for victim in (frames[3].image, frames[6].image):
        model.deregister_frame(model.find_image_with_name(victim).frame_id)
        linked, why, rotated = link_poses(db, run.images_dir, model, images, [victim], verified_matches(db),
                                          SfmOptions(), {})
        assert victim not in linked
        assert "parallax" in why[victim] or "fix the position to" in why[victim], why[victim]
        if "fix the position to" in why[victim]:  # a rotation without a position: an orientation
            R, how = rotated[victim]
            assert rotation_distance(R, before[victim][:3, :3], degrees=True) < 1.5, how
        else:
            assert victim not in rotated
        add_posed_images(model, db, {victim: before[victim]})
        np.testing.assert_allclose(c2w_by_image_name(model)[victim], before[victim], atol=1e-9)
    out = tmp_path / "tri"
    out.mkdir()
    model = pycolmap.triangulate_points(model, str(db), str(run.images_dir), str(out), clear_points=False)
    assert model.find_image_with_name(frames[6].image).num_points3D > 50
