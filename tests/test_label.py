"""Stage 2 (`wscloc label`): label sources, the quality report, interpolation, bad input."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from wscloc.cli import main
from wscloc.errors import WsclocError
from wscloc.geometry.camera import Intrinsics, look_at
from wscloc.io import atomic_write_json, write_image
from wscloc.run_dir import RunDir, RunFrame
from wscloc.stages.label import (
    LabelConfig,
    interpolate_missing,
    interpolate_pose,
    noisy_poses,
)

K_SMALL = Intrinsics(64, 48, 60.0, 60.0, 31.5, 23.5)


def _rot(axis, deg):
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.asarray(axis, float) / np.linalg.norm(axis) * math.radians(deg)).as_matrix()


def _trajectory(n: int, seed: int = 0) -> list[np.ndarray]:
    """A smooth walk: centres on an arc, yaw turning, some pitch."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        c2w = np.eye(4)
        c2w[:3, :3] = _rot([0, 1, 0], 4.0 * i) @ _rot([1, 0, 0], 5 * math.sin(i / 3))
        c2w[:3, 3] = [math.cos(i / 8), 0.1 * math.sin(i / 2), math.sin(i / 8)] + 0.01 * rng.normal(size=3)
        out.append(c2w)
    return out


def make_run(tmp: Path, n: int = 12, sequences: int = 1, with_gt: bool = True, input_c2w: bool = False,
             textureless: bool = False) -> Path:
    """A run directory as `prepare` leaves it (run.json, frames.json, images), hand-made."""
    run = tmp / "run"
    (run / "prepare" / "images").mkdir(parents=True)
    RunDir.write_run_json(run, "hand-made")
    frames = []
    rng = np.random.default_rng(1)
    for s in range(sequences):
        for i, c2w in enumerate(_trajectory(n, seed=s)):
            name = f"seq-{s:02d}/frame-{i:06d}.png"
            image = f"seq-{s:02d}_frame-{i:06d}.png"
            pixels = np.full((48, 64, 3), 128, np.uint8) if textureless else rng.integers(0, 255, (48, 64, 3), np.uint8)
            write_image(run / "prepare" / "images" / image, pixels)
            noisy = c2w.copy()
            noisy[:3, 3] += 0.05
            frames.append(RunFrame(name=name, image=image, sequence=f"seq-{s:02d}", time_index=i, split="train",
                                   intrinsics=K_SMALL, histogram=[10] * 10, gt_c2w=c2w if with_gt else None,
                                   input_c2w=noisy if input_c2w else None).to_dict())
    atomic_write_json(run / "prepare" / "frames.json", {"frames": frames})
    return run


def _read_labels(run: Path):
    from wscloc.formats.colmap import read_colmap_poses
    from wscloc.metrics import label_status

    d = run / "labels" / "initial"
    return read_colmap_poses(d), label_status(d), json.loads((d / "labels.json").read_text())


# -- interpolation ---------------------------------------------------------------------------

def test_interpolate_pose_is_linear_and_geodesic():
    a, b = np.eye(4), np.eye(4)
    b[:3, :3] = _rot([0, 0, 1], 60)
    b[:3, 3] = [2.0, 0.0, -4.0]
    m = interpolate_pose(a, b, 0.25)
    np.testing.assert_allclose(m[:3, 3], [0.5, 0.0, -1.0], atol=1e-12)
    np.testing.assert_allclose(m[:3, :3], _rot([0, 0, 1], 15), atol=1e-12)


def test_interpolate_missing_frames_in_time_and_at_the_ends():
    frames = [RunFrame(f"f{i}", f"f{i}.png", "s", 10 * i, "train", K_SMALL, [0] * 10) for i in range(6)]
    traj = _trajectory(6)
    known = {f"f{i}": traj[i] for i in (1, 2, 4)}
    filled = interpolate_missing(frames, known)
    assert sorted(filled) == ["f0", "f3", "f5"]
    np.testing.assert_allclose(filled["f0"], traj[1])  # before the first: nearest
    np.testing.assert_allclose(filled["f5"], traj[4])  # after the last: nearest
    np.testing.assert_allclose(filled["f3"][:3, 3], (traj[2][:3, 3] + traj[4][:3, 3]) / 2, atol=1e-12)


# -- noisy / gt / input through the command --------------------------------------------------

def test_gt_labels_have_zero_error_and_roundtrip_through_colmap(tmp_path):
    run = make_run(tmp_path)
    assert main(["label", str(run), "--init", "gt"]) == 0
    poses, flags, labels = _read_labels(run)
    frames = RunDir(run).frames("train")
    assert [f["status"] for f in labels["frames"]] == ["given"] * len(frames)
    for f in frames:
        np.testing.assert_allclose(poses[f.name][1], f.gt_c2w, atol=1e-9)
        assert poses[f.name][0] == f.intrinsics
    q = json.loads((run / "labels" / "initial" / "quality.json").read_text())
    assert q["errors"]["trans_median"] < 1e-9 and q["errors"]["rot_median_deg"] < 1e-6
    assert q["alignment"]["scale"] == pytest.approx(1.0)
    assert json.loads((run / "labels" / "initial" / "config.json").read_text())["init"] == "gt"


def test_noisy_labels_have_the_requested_error_size(tmp_path):
    run = make_run(tmp_path, n=40, sequences=2)
    assert main(["label", str(run), "--init", "noisy", "--noise-t", "0.1", "--noise-r", "5", "--seed", "3"]) == 0
    q = json.loads((run / "labels" / "initial" / "quality.json").read_text())
    assert q["errors"]["trans_median"] == pytest.approx(0.1, rel=0.15)
    assert q["errors"]["rot_median_deg"] == pytest.approx(5.0, rel=0.1)
    # Independent check on the written model: per-frame errors before alignment are exact.
    poses, _, _ = _read_labels(run)
    from wscloc.geometry import pose_errors

    for f in RunDir(run).frames("train"):
        t, r = pose_errors(poses[f.name][1], f.gt_c2w)
        assert t == pytest.approx(0.1, abs=1e-9) and r == pytest.approx(5.0, abs=1e-6)


def test_noisy_is_seeded_and_scale_drift_stretches_the_sequence():
    frames = [RunFrame(f"f{i}", f"f{i}.png", "s", i, "train", K_SMALL, [0] * 10, gt_c2w=p)
              for i, p in enumerate(_trajectory(20))]
    a = noisy_poses(frames, 0.1, 5.0, seed=7)
    b = noisy_poses(frames, 0.1, 5.0, seed=7)
    c = noisy_poses(frames, 0.1, 5.0, seed=8)
    assert all(np.array_equal(a[n], b[n]) for n in a)
    assert not all(np.allclose(a[n], c[n]) for n in a)
    drift = noisy_poses(frames, 0.0, 0.0, scale_drift=0.5, seed=0)
    gt_steps = np.linalg.norm(np.diff([f.gt_c2w[:3, 3] for f in frames], axis=0), axis=1)
    steps = np.linalg.norm(np.diff([drift[f.name][:3, 3] for f in frames], axis=0), axis=1)
    np.testing.assert_allclose(steps / gt_steps, 1 + 0.5 * np.linspace(0, 1, 20)[1:], rtol=1e-9)


def test_input_labels_and_missing_input_is_an_error(tmp_path, capsys):
    run = make_run(tmp_path, input_c2w=True)
    assert main(["label", str(run), "--init", "input"]) == 0
    poses, _, _ = _read_labels(run)
    for f in RunDir(run).frames("train"):
        np.testing.assert_allclose(poses[f.name][1], f.input_c2w, atol=1e-9)
    run2 = make_run(tmp_path / "b")
    assert main(["label", str(run2), "--init", "input"]) == 2
    assert "no input poses" in capsys.readouterr().err
    assert not (run2 / "labels").exists()


def test_rerun_replaces_labels_only_on_success(tmp_path):
    run = make_run(tmp_path)
    assert main(["label", str(run), "--init", "gt"]) == 0
    before = {p.name: p.read_bytes() for p in (run / "labels" / "initial").iterdir()}
    assert main(["label", str(run), "--init", "input"]) == 2  # no input poses: fails
    after = {p.name: p.read_bytes() for p in (run / "labels" / "initial").iterdir()}
    assert before == after


# -- bad run directories ---------------------------------------------------------------------

def test_missing_run_directory(tmp_path, capsys):
    assert main(["label", str(tmp_path / "nope"), "--init", "gt"]) == 2
    assert "run directory not found" in capsys.readouterr().err


def test_wrong_version_run_directory(tmp_path, capsys):
    run = make_run(tmp_path)
    meta = json.loads((run / "run.json").read_text())
    meta["format_version"] = 999
    (run / "run.json").write_text(json.dumps(meta))
    assert main(["label", str(run), "--init", "gt"]) == 2
    assert "format version" in capsys.readouterr().err
    assert not (run / "labels").exists()


def test_prepare_not_done(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    RunDir.write_run_json(run, "x")
    assert main(["label", str(run), "--init", "gt"]) == 2
    assert "wscloc prepare" in capsys.readouterr().err
    assert sorted(p.name for p in run.iterdir()) == ["run.json"]


def test_bad_options():
    with pytest.raises(WsclocError, match="--noise-t"):
        LabelConfig(init="noisy", noise_t=-1)
    with pytest.raises(WsclocError, match="exclude"):
        LabelConfig(require_all=True, drop_unregistered=True)
    with pytest.raises(WsclocError, match="preset"):
        LabelConfig(sfm_preset="fast")
    with pytest.raises(WsclocError, match="--threads"):
        LabelConfig(threads=0)


def test_sfm_on_textureless_images_is_a_clear_error_and_leaves_run_as_it_was(tmp_path, capsys):
    run = make_run(tmp_path, n=6, textureless=True)
    before = sorted(p.relative_to(run) for p in run.rglob("*"))
    assert main(["label", str(run), "--init", "sfm"]) == 2
    err = capsys.readouterr().err
    assert "COLMAP" in err and "--every" in err
    assert sorted(p.relative_to(run) for p in run.rglob("*")) == before


# -- the COLMAP path on a tiny synthetic scene -----------------------------------------------

@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A prepared run of the built-in tiny scene: one training sequence of 12 clean frames,
    240 x 180 (the preset's 64 x 48 is too small for SIFT)."""
    root = tmp_path_factory.mktemp("tiny")
    data, run = root / "data", root / "run"
    assert main(["synth", str(data), "--preset", "tiny", "--width", "240", "--sequences", "2", "--frames", "12",
                 "--test-sequences", "2", "--quiet"]) == 0
    assert main(["prepare", str(data), str(run)]) == 0
    return run


def _relative_rotation_errors(poses: dict, frames: list[RunFrame]) -> np.ndarray:
    from wscloc.geometry import rotation_distance

    out = []
    for a, b in zip(frames, frames[1:]):
        rel_est = poses[a.name][:3, :3].T @ poses[b.name][:3, :3]
        rel_gt = a.gt_c2w[:3, :3].T @ b.gt_c2w[:3, :3]
        out.append(float(rotation_distance(rel_est, rel_gt, degrees=True)))
    return np.array(out)


def test_sfm_labels_on_tiny_scene_register_and_match_ground_truth(tiny_run, capsys):
    import shutil

    run = tiny_run
    shutil.rmtree(run / "labels", ignore_errors=True)
    assert main(["label", str(run), "--init", "sfm"]) == 0
    frames = RunDir(run).frames("train")
    poses, flags, labels = _read_labels(run)
    assert {f["status"] for f in labels["frames"]} == {"registered"} and len(poses) == len(frames)
    c2w = {n: p[1] for n, p in poses.items()}
    # Frame-to-frame rotations agree with ground truth (independent of the alignment, which is
    # poorly conditioned on the short straight path of the tiny scene).
    assert _relative_rotation_errors(c2w, frames).max() < 3.0
    # Independent recomputation of the report from the written model.
    from wscloc.metrics import aligned_pose_errors

    est = np.stack([c2w[f.name] for f in frames])
    gt = np.stack([f.gt_c2w for f in frames])
    ref = aligned_pose_errors(est, gt)
    q = json.loads((run / "labels" / "initial" / "quality.json").read_text())
    assert q["errors"]["trans_median"] == pytest.approx(float(np.median(ref["trans_err"])), rel=1e-6, abs=1e-9)
    assert q["errors"]["rot_median_deg"] == pytest.approx(float(np.median(ref["rot_err_deg"])), rel=1e-6, abs=1e-9)
    assert q["alignment"]["scale"] == pytest.approx(ref["sim3"][0], rel=1e-6)
    extent = np.linalg.norm(gt[:, :3, 3].max(0) - gt[:, :3, 3].min(0))
    assert q["errors"]["trans_median"] < 0.06 * extent
    # SfM points are written for the NeRF stage's scene normalisation.
    pts = (run / "labels" / "initial" / "points3D.txt").read_text().splitlines()
    assert sum(1 for line in pts if line and not line.startswith("#")) > 50
    cfg = json.loads((run / "labels" / "initial" / "config.json").read_text())
    assert cfg["init"] == "sfm" and labels["sfm"]["steps"]


def test_frame_without_sfm_pose_is_interpolated_and_flagged(tiny_run, tmp_path):
    """A kept frame COLMAP cannot register (its image replaced by a flat grey one) gets a pose
    interpolated from its neighbours, flagged in the model and the report; with
    --drop-unregistered it is left out; with --require-all the command fails."""
    import shutil

    from wscloc.io import read_image

    run = tmp_path / "run"
    shutil.copytree(tiny_run, run, ignore=shutil.ignore_patterns("labels"))
    frames = RunDir(run).frames("train")
    victim = frames[5]
    img = read_image(RunDir(run).image_path(victim))
    write_image(RunDir(run).image_path(victim), np.full_like(img, 120))
    assert main(["label", str(run), "--init", "sfm"]) == 0
    poses, flags, labels = _read_labels(run)
    status = {f["name"]: f for f in labels["frames"]}
    assert status[victim.name]["status"] == "interpolated" and "reason" in status[victim.name]
    assert flags[victim.name] == "interpolated"
    expected = interpolate_pose(poses[frames[4].name][1], poses[frames[6].name][1], 0.5)
    np.testing.assert_allclose(poses[victim.name][1], expected, atol=1e-9)
    q = json.loads((run / "labels" / "initial" / "quality.json").read_text())
    assert q["interpolated"] == 1 and q["registered"] == len(frames) - 1

    assert main(["label", str(run), "--init", "sfm", "--drop-unregistered"]) == 0
    poses, _, labels = _read_labels(run)
    assert victim.name not in poses and labels["dropped"][0]["name"] == victim.name

    before = (run / "labels" / "initial" / "labels.json").read_bytes()
    assert main(["label", str(run), "--init", "sfm", "--require-all"]) == 2
    assert (run / "labels" / "initial" / "labels.json").read_bytes() == before


def test_colmap_defaults_preset_runs_on_the_same_frames(tiny_run, tmp_path):
    from wscloc.sfm import SfmImage, SfmOptions, run_sfm

    rd = RunDir(tiny_run)
    frames = rd.frames("train")
    images = [SfmImage(f.name, f.image, f.sequence, f.time_index, f.intrinsics) for f in frames]
    res = run_sfm(images, rd.images_dir, tmp_path / "w", SfmOptions.from_preset("colmap-defaults"))
    assert set(res.poses) <= {f.name for f in frames} and len(res.poses) >= 3
    assert [s.name for s in res.steps] == ["features", "matching", "mapping"]


# -- sfm helpers -----------------------------------------------------------------------------

def test_pairs_capture_order_plus_keyframes():
    from wscloc.sfm import SfmImage, SfmOptions, _pairs

    ims = [SfmImage(f"{s}/{i}", f"{s}_{i:03d}.png", s, 10 * i, K_SMALL) for s in "ab" for i in range(50)]
    few = _pairs(ims[:12], SfmOptions())
    assert len(few) == 12 * 11 // 2  # small set: every pair
    many = set(_pairs(ims, SfmOptions(exhaustive_max_images=20, keyframes=20, sequential_overlap=3)))
    assert all(frozenset(p) for p in many) and len({frozenset(p) for p in many}) == len(many)
    # Capture order: each frame with its next 3 in its own sequence.
    assert {("a_010.png", "a_011.png"), ("a_010.png", "a_013.png")} <= many
    assert ("a_010.png", "a_014.png") not in many
    # Keyframes (every 5th of 100) link the two sequences.
    assert ("a_000.png", "b_000.png") in many and ("a_005.png", "b_045.png") in many
    assert not any(a[0] != b[0] and (int(a[2:5]) % 5 or int(b[2:5]) % 5) for a, b in many)


def test_colmap_conventions():
    from wscloc.sfm import c2w_from_cam_from_world, colmap_camera_params, sift_descriptors_to_colmap

    model, params = colmap_camera_params(K_SMALL)
    assert model == "PINHOLE" and params == [60.0, 60.0, 32.0, 24.0]  # COLMAP's pixel centres at +0.5
    model, params = colmap_camera_params(Intrinsics(64, 48, 60.0, 61.0, 31.5, 23.5, (0.1, -0.01, 0.0, 0.001)))
    assert model == "OPENCV" and params[4:] == [0.1, -0.01, 0.0, 0.001]
    import pycolmap

    c2w = _trajectory(3)[2]
    R, t = c2w[:3, :3].T, -c2w[:3, :3].T @ c2w[:3, 3]
    cam_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(R), t)
    np.testing.assert_allclose(c2w_from_cam_from_world(cam_from_world), c2w, atol=1e-12)
    d = np.abs(np.random.default_rng(0).normal(size=(5, 128))) * 40
    u8 = sift_descriptors_to_colmap(d)
    ref = np.sqrt(d / d.sum(1, keepdims=True))  # L1-root: unit L2 norm
    np.testing.assert_allclose(u8 / 512.0, np.minimum(ref, 255 / 512), atol=1 / 1024 + 1e-12)


def _look_at(centre, target):
    """c2w (OpenCV axes) at ``centre`` looking at ``target``, world y down."""
    return look_at(centre, target, up=[0.0, -1.0, 0.0])


def _project(K, c2w, X):
    cam = (X - c2w[:3, 3]) @ c2w[:3, :3]
    uv = cam @ K.T
    return uv[:, :2] / uv[:, 2:]


def _anchored_case(wrong_scale_copy: bool = False):
    """Main-model frames (world), a sub-model = the world through a known similarity, sharing
    the anchor frame; evidence = exact matches of the sub-model's new frames with main frames."""
    from wscloc.sfm import _sim3_pose

    rng = np.random.default_rng(0)
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    X = rng.uniform([-2, -1, 4], [2, 1, 7], size=(150, 3))
    world = {n: _look_at(np.array([x, 0.1 * i, 0.0]), [0.0, 0.0, 5.5])
             for i, (n, x) in enumerate([("anchor", 0.0), ("m1", 1.0), ("m2", -1.2), ("n1", 0.5), ("n2", -0.6)])}
    s_true, R_true, t_true = 0.4, _rot([1, 2, 3], 35.0), np.array([3.0, -1.0, 2.0])  # source -> main
    src = {n: _sim3_pose(c, 1 / s_true, R_true.T, -R_true.T @ t_true / s_true) for n, c in world.items()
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
    from wscloc.sfm import _sim3_pose, anchored_scale, anchored_sim3

    world, src, evidence, s_true, _ = _anchored_case()
    s, support, rival = anchored_scale(src["anchor"], world["anchor"], evidence, max_px=1.0, s0=1.0)
    assert abs(s / s_true - 1) < 2e-3
    assert support == 4 * 150 and rival < 0.2 * support  # one clear peak
    sim = anchored_sim3(src["anchor"], world["anchor"], s)
    np.testing.assert_allclose(_sim3_pose(src["anchor"], *sim), world["anchor"], atol=1e-9)  # the anchor exactly
    for n in ("n1", "n2"):
        moved = _sim3_pose(src[n], *sim)
        np.testing.assert_allclose(moved[:3, :3], world[n][:3, :3], atol=1e-9)
        assert np.linalg.norm(moved[:3, 3] - world[n][:3, 3]) < 2e-3


def test_anchored_merge_scale_is_not_fixed_by_the_anchor_nor_by_two_peaks():
    from wscloc.sfm import SfmOptions, anchored_scale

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


# -- leftover frames posed from relative poses ------------------------------------------------

def _normalised(c2w, X):
    cam = (X - c2w[:3, 3]) @ c2w[:3, :3]
    return cam[:, :2] / cam[:, 2:]


def test_translation_given_rotation_recovers_direction_and_sign_among_outliers():
    from wscloc.sfm import translation_given_rotation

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
    from wscloc.sfm import closest_point_to_rays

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


def test_link_poses_refuse_cameras_on_a_line_and_a_dropped_frame_goes_back_into_the_model(tiny_run, tmp_path):
    """On COLMAP's model of the tiny scene (one nearly straight path): a registered frame taken
    out of the model is not re-posed from relative poses, because rays from cameras on one line
    leave its position along the line free, and the reasons say so.  Put back at its pose, the
    frame is registered again and COLMAP triangulates its matches."""
    import pycolmap

    from wscloc.sfm import (SfmImage, SfmOptions, _add_posed_images, _c2w_by_image_name, _link_poses,
                            _verified_matches, run_sfm)

    run = RunDir(tiny_run)
    frames = run.frames("train")
    images = [SfmImage(f.name, f.image, f.sequence, f.time_index, f.intrinsics) for f in frames]
    work = tmp_path / "sfm"
    res = run_sfm(images, run.images_dir, work, SfmOptions())
    assert len(res.poses) == len(frames) and not res.linked  # nothing left to link
    model = max((pycolmap.Reconstruction(str(p.parent)) for p in work.rglob("images.bin")),
                key=lambda r: r.num_reg_images())
    before = _c2w_by_image_name(model)
    db = work / "database.db"
    for victim in (frames[3].image, frames[6].image):
        model.deregister_frame(model.find_image_with_name(victim).frame_id)
        linked, why = _link_poses(db, run.images_dir, model, images, [victim], _verified_matches(db), SfmOptions(), {})
        assert victim not in linked
        assert "parallax" in why[victim] or "fix the position to" in why[victim], why[victim]
        _add_posed_images(model, db, {victim: before[victim]})
        np.testing.assert_allclose(_c2w_by_image_name(model)[victim], before[victim], atol=1e-9)
    out = tmp_path / "tri"
    out.mkdir()
    model = pycolmap.triangulate_points(model, str(db), str(run.images_dir), str(out), clear_points=False)
    assert model.find_image_with_name(frames[6].image).num_points3D > 50
