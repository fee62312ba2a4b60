"""Stage 2 (`wscloc label`): label sources, the quality report, interpolation, bad input."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from wscloc.cli import main
from wscloc.errors import WsclocError
from wscloc.geometry.camera import Intrinsics
from wscloc.geometry.interpolation import interpolate_in_time, interpolate_pose
from wscloc.io import atomic_write_json, write_image
from wscloc.run_dir import RunDir, RunFrame
from wscloc.stages.label import (
    LabelConfig,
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
    filled = interpolate_in_time(frames, known)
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
    assert main(["label", str(run), "--init", "gt"]) == 2  # labelled already: refused without --overwrite
    assert main(["label", str(run), "--init", "input", "--overwrite"]) == 2  # no input poses: fails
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

def _relative_rotation_errors(poses: dict, frames: list[RunFrame]) -> np.ndarray:
    from wscloc.geometry import rotation_distance

    out = []
    for a, b in zip(frames, frames[1:]):
        rel_est = poses[a.name][:3, :3].T @ poses[b.name][:3, :3]
        rel_gt = a.gt_c2w[:3, :3].T @ b.gt_c2w[:3, :3]
        out.append(float(rotation_distance(rel_est, rel_gt, degrees=True)))
    return np.array(out)


def test_sfm_labels_on_tiny_scene_register_and_match_ground_truth(tiny_run, tmp_path, capsys):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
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


def _run_with_a_blank_frame(tiny_run, tmp_path):
    """A copy of the tiny run, unlabelled, whose 6th kept frame is a flat grey image (COLMAP
    cannot register it): (run path, kept frames, that frame)."""
    import shutil

    from wscloc.io import read_image

    run = tmp_path / "run"
    shutil.copytree(tiny_run, run, ignore=shutil.ignore_patterns("labels"))
    frames = RunDir(run).frames("train")
    victim = frames[5]
    img = read_image(RunDir(run).image_path(victim))
    write_image(RunDir(run).image_path(victim), np.full_like(img, 120))
    return run, frames, victim


def test_frame_without_sfm_pose_is_interpolated_and_flagged(tiny_run, tmp_path):
    """A kept frame COLMAP cannot register (its image replaced by a flat grey one) gets a pose
    interpolated from its neighbours, flagged in the model and the report; with
    --drop-unregistered it is left out; with --require-all the command fails."""
    run, frames, victim = _run_with_a_blank_frame(tiny_run, tmp_path)
    assert main(["label", str(run), "--init", "sfm"]) == 0
    poses, flags, labels = _read_labels(run)
    status = {f["name"]: f for f in labels["frames"]}
    assert status[victim.name]["status"] == "interpolated" and "reason" in status[victim.name]
    assert flags[victim.name] == "interpolated"
    expected = interpolate_pose(poses[frames[4].name][1], poses[frames[6].name][1], 0.5)
    np.testing.assert_allclose(poses[victim.name][1], expected, atol=1e-9)
    q = json.loads((run / "labels" / "initial" / "quality.json").read_text())
    assert q["interpolated"] == 1 and q["registered"] == len(frames) - 1

    assert main(["label", str(run), "--init", "sfm", "--drop-unregistered", "--overwrite"]) == 0
    poses, _, labels = _read_labels(run)
    assert victim.name not in poses and labels["dropped"][0]["name"] == victim.name

    before = (run / "labels" / "initial" / "labels.json").read_bytes()
    assert main(["label", str(run), "--init", "sfm", "--require-all", "--overwrite"]) == 2
    assert (run / "labels" / "initial" / "labels.json").read_bytes() == before


def test_a_frame_sfm_knows_the_rotation_of_but_not_the_position_gets_an_oriented_label(tiny_run, tmp_path,
                                                                                       monkeypatch):
    """Where SfM gives a rotation without a position (`SfmResult.oriented`), the label takes
    that rotation with the centre interpolated in time, status "oriented"."""
    import wscloc.stages.label as label_stage

    run, frames, victim = _run_with_a_blank_frame(tiny_run, tmp_path)
    turn = _rot([0, 1, 0], 5)
    real = label_stage.run_sfm

    def with_rotation(*args, **kwargs):
        res = real(*args, **kwargs)
        res.oriented[victim.name] = (turn @ res.poses[frames[4].name][:3, :3], "a test's rotation")
        return res

    monkeypatch.setattr(label_stage, "run_sfm", with_rotation)
    assert main(["label", str(run), "--init", "sfm"]) == 0
    poses, status, labels = _read_labels(run)
    entry = {f["name"]: f for f in labels["frames"]}[victim.name]
    assert status[victim.name] == "oriented" and "rotation from a test's rotation" in entry["reason"]
    pose = poses[victim.name][1]
    np.testing.assert_allclose(pose[:3, :3], turn @ poses[frames[4].name][1][:3, :3], atol=1e-9)
    centre = interpolate_pose(poses[frames[4].name][1], poses[frames[6].name][1], 0.5)[:3, 3]
    np.testing.assert_allclose(pose[:3, 3], centre, atol=1e-9)
    q = json.loads((run / "labels" / "initial" / "quality.json").read_text())
    assert q["oriented"] == 1 and q["interpolated"] == 0 and q["alignment"]["fit_frames"] == len(frames) - 1
