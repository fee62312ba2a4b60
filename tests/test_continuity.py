"""The pose self-check along a capture (`wscloc.geometry.continuity`), the robust Sim(3) fit
(`wscloc.geometry.align.consistent_frames`) and how the label stage and the quality report use
them."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import numpy as np
from scipy.spatial.transform import Rotation

from wscloc.cli import main
from wscloc.geometry.align import consistent_frames
from wscloc.geometry.continuity import pose_breaks, untrusted_frames
from wscloc.metrics import label_quality
from wscloc.run_dir import RunDir
from wscloc.sfm.options import SfmResult

from test_label import make_run


def _orbit(n: int, step_deg: float = 12.0, radius: float = 3.0) -> list[np.ndarray]:
    """Cameras on a horizontal circle, each looking at the centre."""
    out = []
    for i in range(n):
        a = math.radians(step_deg * i)
        c2w = np.eye(4)
        c2w[:3, :3] = Rotation.from_euler("y", -a).as_matrix()  # turns with the orbit
        c2w[:3, 3] = radius * np.array([math.sin(a), 0.0, -math.cos(a)])
        out.append(c2w)
    return out


def _flipped(c2w: np.ndarray) -> np.ndarray:
    """The pose on the other side of the object: half a turn about the vertical axis through it
    (what SfM does to a stretch of an orbit around a symmetric object)."""
    F = np.eye(4)
    F[:3, :3] = Rotation.from_euler("y", 180, degrees=True).as_matrix()
    return F @ c2w


def _frames(n: int, every: int = 1):
    return [SimpleNamespace(name=f"{i:04d}.jpg", sequence="s", time_index=i * every) for i in range(n)]


def test_a_flipped_stretch_of_an_orbit_is_found_and_only_it_is_untrusted():
    poses = _orbit(30)
    frames = _frames(30)
    bad = range(18, 26)
    est = {f.name: (_flipped(p) if i in bad else p) for i, (f, p) in enumerate(zip(frames, poses))}
    breaks = pose_breaks(frames, est)
    assert [(b.before, b.after) for b in breaks] == [("0017.jpg", "0018.jpg"), ("0025.jpg", "0026.jpg")]
    assert all(b.turn_deg > 150 for b in breaks)
    untrusted = untrusted_frames(frames, est)
    assert sorted(untrusted) == [f"{i:04d}.jpg" for i in bad]
    # the stretch beyond the flipped one continues the path: trusted again
    assert "0017.jpg and 0018.jpg" in untrusted["0018.jpg"] and "0000.jpg to 0017.jpg" in untrusted["0018.jpg"]


def test_smooth_noisy_and_gappy_paths_have_no_break():
    frames = _frames(30, every=3)
    poses = dict(zip((f.name for f in frames), _orbit(30)))
    assert pose_breaks(frames, poses) == []
    # 15 deg / 10 cm of noise on every frame is noise, not a jump
    rng = np.random.default_rng(0)
    noisy = {}
    for n, p in poses.items():
        q = p.copy()
        q[:3, :3] = p[:3, :3] @ Rotation.from_rotvec(rng.normal(size=3) / math.sqrt(3) * math.radians(15)).as_matrix()
        q[:3, 3] += 0.1 * rng.normal(size=3)
        noisy[n] = q
    assert pose_breaks(frames, noisy) == []
    # frames without a pose are skipped: the neighbours across the gap are compared, per time step
    gappy = {n: p for i, (n, p) in enumerate(poses.items()) if i not in (10, 11, 12)}
    assert pose_breaks(frames, gappy) == []


def test_a_leap_of_the_camera_centre_is_a_break():
    frames = _frames(20)
    poses = dict(zip((f.name for f in frames), _orbit(20, radius=3.0)))
    for n in list(poses)[12:]:
        poses[n] = poses[n].copy()
        poses[n][:3, 3] += [15.0, 0.0, 0.0]  # the tail moved 25 strides away, not turned
    (b,) = pose_breaks(frames, poses)
    assert (b.before, b.after) == ("0011.jpg", "0012.jpg") and b.stride_ratio > 10
    assert sorted(untrusted_frames(frames, poses)) == [f"{i:04d}.jpg" for i in range(12, 20)]


def test_consistent_frames_fits_the_larger_block_and_the_report_says_so():
    gt = np.stack(_orbit(24))
    S = np.eye(4)
    S[:3, :3] = Rotation.from_euler("xyz", [10, 40, -5], degrees=True).as_matrix()
    S[:3, 3] = [1.0, 2.0, 3.0]
    est = np.stack([S @ p for p in gt])
    est[:, :3, 3] *= 0.5  # another scale: SfM units
    bad = np.zeros(24, bool)
    bad[14:] = True
    est[bad] = np.stack([_flipped(p) for p in est[bad]])
    mask = consistent_frames(est, gt, max_trans=0.75, max_rot_deg=30)
    np.testing.assert_array_equal(mask, ~bad)
    names = [f"{i:04d}.jpg" for i in range(24)]
    q = label_quality(dict(zip(names, est)), dict(zip(names, gt)), {n: "registered" for n in names})
    assert q["errors"]["rot_median_deg"] > 20  # the plain fit fits neither block
    rob = q["robust"]
    assert rob["fit_frames"] == 14 and rob["inconsistent"] == names[14:]
    assert rob["errors"]["trans_median"] < 1e-9 and rob["errors"]["rot_median_deg"] < 1e-6
    # all consistent: the robust fit is the plain one
    q = label_quality(dict(zip(names, gt)), dict(zip(names, gt)), {n: "registered" for n in names})
    assert q["robust"]["fit_frames"] == 24 and q["robust"]["inconsistent"] == []


def test_label_stage_withdraws_untrusted_sfm_poses(tmp_path, monkeypatch):
    """SfM that places a stretch of the sequence on the wrong side: those frames are handed on
    as unregistered (interpolated, with the reason), and the quality report counts them so."""
    run = make_run(tmp_path, n=16)
    frames = RunDir(run).frames("train")
    orbit = _orbit(16)
    poses = {f.name: (_flipped(p) if 10 <= i < 13 else p) for i, (f, p) in enumerate(zip(frames, orbit))}

    def fake_sfm(images, *args, **kwargs):
        return SfmResult(poses=poses, intrinsics={}, points_xyz=np.zeros((0, 3)), points_rgb=np.zeros((0, 3), np.uint8),
                         points_error=np.zeros(0), unregistered={})

    monkeypatch.setattr("wscloc.stages.label.run_sfm", fake_sfm)
    # the hand-made run's ground truth is another path: give it the orbit
    frames_json = run / "prepare" / "frames.json"
    d = json.loads(frames_json.read_text())
    for f, p in zip(d["frames"], orbit):
        f["gt_c2w"] = p.tolist()
    frames_json.write_text(json.dumps(d))
    assert main(["label", str(run), "--init", "sfm"]) == 0
    labels = json.loads((run / "labels" / "initial" / "labels.json").read_text())
    status = {f["name"]: f for f in labels["frames"]}
    flipped = [frames[i].name for i in (10, 11, 12)]
    for n in flipped:
        assert status[n]["status"] == "interpolated"
        assert status[n]["reason"].startswith("SfM pose not trusted: off the capture's path")
    assert sum(1 for f in labels["frames"] if f["status"] == "registered") == 13
    q = json.loads((run / "labels" / "initial" / "quality.json").read_text())
    assert q["registered"] == 13 and q["interpolated"] == 3
    # interpolated between the good neighbours, so far better than the flipped poses were
    per = {e["name"]: e for e in q["per_frame"]}
    assert max(per[n]["rotation_deg"] for n in flipped) < 20


def test_a_dense_reference_leaves_out_its_own_untrusted_poses(tmp_path, monkeypatch):
    from wscloc import dense_reference

    run = RunDir(make_run(tmp_path, n=16))
    frames = run.frames()
    orbit = _orbit(16)
    poses = {f.name: (_flipped(p) if i >= 11 else p) for i, (f, p) in enumerate(zip(frames, orbit))}

    def fake_sfm(images, *args, **kwargs):
        return SfmResult(poses=poses, intrinsics={im.name: im.intrinsics for im in images},
                         points_xyz=np.zeros((0, 3)), points_rgb=np.zeros((0, 3), np.uint8),
                         points_error=np.zeros(0), unregistered={})

    monkeypatch.setattr(dense_reference, "run_sfm", fake_sfm)
    said = []
    ref = dense_reference.build_dense_reference(run, said.append)
    flipped = {f.name for f in frames[11:]}
    assert set(ref) == {f.name for f in frames} - flipped
    assert set(dense_reference.reference_summary(run, "dense")["untrusted"]) == flipped
    assert sum("not used" in s for s in said) == len(flipped)
