"""The synthetic scene generator: exact geometry, photo-consistency, determinism, degradations,
the 7-Scenes layout and the ``wscloc synth`` command."""

import json
from dataclasses import replace

import numpy as np
import pytest

from wscloc.cli import build_parser, main
from wscloc.errors import WsclocError
from wscloc.geometry.camera import Intrinsics, look_at, pixel_grid, pixel_to_ray, project
from wscloc.io import read_depth_png, read_image
from wscloc.synth import (
    Degradations, capture_frame, capture_schedule, make_paths, make_scene, path_stats, preset_config,
    render, synthesize, trace,
)
from wscloc.synth.command import config_from_args
from wscloc.synth.degrade import SWITCHES
from wscloc.synth.renderer import _rays


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "tiny"
    cfg = preset_config("tiny", 0).with_overrides({"width": 96, "height": 72})
    synthesize(out, cfg, progress=False)
    return out, cfg


def _look_at(centre, target):
    return look_at(centre, target, up=[0.0, 0.0, 1.0])


def _brute_force_hits(scene, o, d):
    """Nearest hit over every face rectangle by plain ray-plane intersection."""
    best_t = np.full(len(d), np.inf)
    best_f = np.full(len(d), -1)
    for f in range(len(scene.face_origin)):
        n = scene.face_normal[f]
        denom = d @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((scene.face_origin[f] - o) @ n) / denom
        p = o + t[:, None] * d
        s = (p - scene.face_origin[f]) @ scene.face_u[f]
        v = (p - scene.face_origin[f]) @ scene.face_v[f]
        a, b = scene.face_size[f]
        ok = (t > 1e-9) & (s >= -1e-9) & (s <= a + 1e-9) & (v >= -1e-9) & (v <= b + 1e-9)
        closer = ok & (t < best_t)
        best_t[closer] = t[closer]
        best_f[closer] = f
    return best_t, best_f


def test_trace_matches_brute_force_face_intersection(tiny_scene):
    rng = np.random.default_rng(1)
    centres = []
    while len(centres) < 20:  # camera centres in free space
        p = rng.uniform(-1, 1, 3) * tiny_scene.room.half + tiny_scene.room.centre
        if tiny_scene.is_free(p[None], 0.1)[0]:
            centres.append(p)
    o = np.repeat(np.array(centres), 200, axis=0)
    d = rng.normal(size=o.shape)
    t, face = trace(tiny_scene, o, d)
    t_ref, face_ref = _brute_force_hits(tiny_scene, o, d)
    assert np.all(np.isfinite(t)) and np.all(face >= 0)  # a closed room: every ray hits
    np.testing.assert_allclose(t, t_ref, rtol=1e-9, atol=1e-9)
    assert np.mean(face == face_ref) > 0.999  # only exact edge ties may differ


def test_screen_space_culling_is_exact(tiny_scene):
    """render() traces each box only inside its projected rectangle; the result must equal
    tracing every box against every ray, for global and per-row (rolling shutter) poses,
    including cameras right next to a box."""
    K = Intrinsics(48, 36, 40.0, 40.0, 23.5, 17.5)
    rng = np.random.default_rng(3)
    cases = []
    for box in tiny_scene.objects[:3]:  # a camera 15 cm from a box face, looking past it
        centre = box.centre + box.rotation[:, 0] * (box.half[0] + 0.15)
        cases.append(_look_at(centre, centre + box.rotation[:, 1] + [0, 0, -0.2]))
    for _ in range(4):
        centre = np.array([*(rng.uniform(-0.6, 0.6, 2) * tiny_scene.room.half[:2]), 1.3])
        if tiny_scene.is_free(centre[None], 0.1)[0]:
            cases.append(_look_at(centre, rng.uniform(-1, 1, 3) * 0.5 + [0, 0, 0.8]))
    for c2w in cases:
        # per-row poses: a 10 cm, 8 degree sweep from the top row to the bottom one
        rows = np.repeat(c2w[None], K.height, 0)
        ang = np.radians(np.linspace(-4, 4, K.height))
        for r, a in enumerate(ang):
            rows[r, :3, :3] = c2w[:3, :3] @ np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
            rows[r, :3, 3] += c2w[:3, 0] * 0.1 * (r / K.height - 0.5)
        for pose in (c2w, rows):
            _, depth = render(tiny_scene, K, pose, with_rgb=False)
            t_all, _ = trace(tiny_scene, *_rays(K, pose))
            np.testing.assert_array_equal(depth.reshape(-1), t_all)


def test_untextured_scene_has_the_same_geometry(tiny_scene):
    flat = make_scene("tiny", 0, textures=False)
    assert [b.to_dict() for b in flat.boxes] == [b.to_dict() for b in tiny_scene.boxes]
    np.testing.assert_array_equal(flat.light_position, tiny_scene.light_position)
    assert not np.allclose(make_scene("tiny", 1, textures=False).room.half, flat.room.half)  # another seed, another room


def test_depth_is_z_depth_against_a_wall(tiny_scene):
    room_only = replace(tiny_scene, boxes=[tiny_scene.room])
    K = Intrinsics(40, 30, 30.0, 30.0, 19.5, 14.5)
    centre = np.array([0.3, -0.2, 1.2])
    c2w = _look_at(centre, centre + [1.0, 0.0, 0.0])  # facing the +x wall squarely
    rgb, depth = render(room_only, K, c2w)
    expected = tiny_scene.room.half[0] - centre[0]
    np.testing.assert_allclose(depth, expected, rtol=0, atol=1e-9)  # z-depth, not ray length
    assert rgb.shape == (30, 40, 3) and rgb.dtype == np.float32
    assert 0.0 <= rgb.min() and rgb.max() <= 1.0 and rgb.std() > 0.02  # textured, not flat


def _read_frame(root, seq, i):
    stem = root / f"seq-{seq:02d}" / f"frame-{i:06d}"
    return (
        read_image(f"{stem}.color.png").astype(np.float64) / 255.0,
        read_depth_png(f"{stem}.depth.png"),
        np.loadtxt(f"{stem}.pose.txt"),
    )


def _bilinear(img, uv):
    h, w = img.shape[:2]
    x = np.clip(uv[:, 0], 0, w - 1.001)
    y = np.clip(uv[:, 1], 0, h - 1.001)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    return (img[y0, x0] * (1 - fx) * (1 - fy) + img[y0, x0 + 1] * fx * (1 - fy)
            + img[y0 + 1, x0] * (1 - fx) * fy + img[y0 + 1, x0 + 1] * fx * fy)


def _reprojection_check(scene, K, rgb_a, depth_a, pose_a, rgb_b, depth_b, pose_b):
    """Back-project frame a's depth, project the points into frame b and compare them with b.

    Returns a dict: ``inside`` (points landing in b's image), ``depth_ok`` (fraction whose z in
    b matches b's depth image at the projected location, where that depth is smooth),
    ``visible`` (fraction whose ray from b, traced exactly, ends on the point: not occluded),
    ``behind`` (fraction whose traced ray goes past the point: impossible) and ``colour_err``
    (median colour difference of the visible points)."""
    uv = pixel_grid(K.width, K.height).reshape(-1, 2)
    o, d = pixel_to_ray(uv, K.K, pose_a)
    pts = o + depth_a.reshape(-1, 1) * d
    uv_b, z_b = project(pts, K.K, pose_b)
    inside = (z_b > 0.05) & (uv_b[:, 0] > 0) & (uv_b[:, 0] < K.width - 1) & (uv_b[:, 1] > 0) & (uv_b[:, 1] < K.height - 1)
    uv_b, z_b, colour_a = uv_b[inside], z_b[inside], rgb_a.reshape(-1, 3)[inside]
    # b's depth image at the projected location, where its 2x2 neighbourhood is smooth.
    x0, y0 = np.floor(uv_b[:, 0]).astype(int), np.floor(uv_b[:, 1]).astype(int)
    quad = np.stack([depth_b[y0, x0], depth_b[y0, x0 + 1], depth_b[y0 + 1, x0], depth_b[y0 + 1, x0 + 1]], 1)
    smooth = quad.max(1) - quad.min(1) < 0.03 * quad.min(1)
    z_img = _bilinear(depth_b[..., None], uv_b)[:, 0]
    depth_ok = np.abs(z_img - z_b)[smooth] < 0.004 + 0.003 * z_b[smooth]
    ob, db = pixel_to_ray(uv_b, K.K, pose_b)
    t_b, _ = trace(scene, ob, db)
    visible = np.abs(t_b - z_b) < 3e-3
    colour_err = np.abs(_bilinear(rgb_b, uv_b[visible]) - colour_a[visible]).mean(1)
    return {
        "inside": int(inside.sum()), "depth_ok": float(depth_ok.mean()), "visible": float(visible.mean()),
        "behind": float(np.mean(t_b > z_b + 3e-3)), "colour_err": float(np.median(colour_err)),
    }


def test_consecutive_frames_agree_in_depth_and_colour(tiny_dataset):
    root, cfg = tiny_dataset
    scene = make_scene(cfg.preset, cfg.seed)
    K = cfg.intrinsics
    for seq, i in ((1, 0), (2, 4), (3, 1)):  # (3, 1): a test (revisit) frame whose walls show both negative controls
        rgb_a, depth_a, pose_a = _read_frame(root, seq, i)
        rgb_b, depth_b, pose_b = _read_frame(root, seq, i + 1)
        assert np.all(np.isfinite(depth_a))  # inside a closed room every pixel has depth
        r = _reprojection_check(scene, K, rgb_a, depth_a, pose_a, rgb_b, depth_b, pose_b)
        assert r["inside"] > 0.5 * K.width * K.height, r  # the frames overlap substantially
        assert r["depth_ok"] > 0.97, r
        assert r["visible"] > 0.85, r
        assert r["behind"] < 0.005, r  # a surface point is never behind what b sees
        assert r["colour_err"] < 0.01, r  # same colour: view-independent shading
        # Negative controls: the stored poses, not any poses, make the frames agree.
        c, s = np.cos(np.radians(2)), np.sin(np.radians(2))
        turned = pose_b.copy()
        turned[:3, :3] = pose_b[:3, :3] @ np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        shifted = pose_b.copy()
        shifted[:3, 3] += [0.03, 0.0, 0.0]
        for wrong in (turned, shifted):
            w = _reprojection_check(scene, K, rgb_a, depth_a, pose_a, rgb_b, depth_b, wrong)
            assert w["depth_ok"] < 0.7 and w["colour_err"] > 1.3 * r["colour_err"], (r, w)


def test_layout_poses_and_splits(tiny_dataset):
    root, cfg = tiny_dataset
    intr = json.loads((root / "intrinsics.json").read_text())
    assert set(intr) == {"width", "height", "fx", "fy", "cx", "cy"}
    assert Intrinsics.from_dict(intr) == cfg.intrinsics
    meta = json.loads((root / "synth.json").read_text())
    assert meta["preset"] == "tiny" and meta["seed"] == 0
    assert set(meta["config"]["degradations"]) >= set(SWITCHES)
    splits = {}
    for name in ("TrainSplit.txt", "TestSplit.txt"):
        lines = (root / name).read_text().split()
        assert all(line.startswith("sequence") for line in lines)
        splits[name] = [int(line[len("sequence"):]) for line in lines]
        for n in splits[name]:
            assert (root / f"seq-{n:02d}").is_dir()
    assert splits["TrainSplit.txt"] == [1, 2] and splits["TestSplit.txt"] == [3]
    for seq in (1, 2, 3):
        files = sorted(p.name for p in (root / f"seq-{seq:02d}").iterdir())
        assert len(files) == 3 * cfg.frames
        for i in range(cfg.frames):
            pose = np.loadtxt(root / f"seq-{seq:02d}" / f"frame-{i:06d}.pose.txt")
            R = pose[:3, :3]
            np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-10)
            assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-10)
            np.testing.assert_array_equal(pose[3], [0, 0, 0, 1])
            depth = read_depth_png(root / f"seq-{seq:02d}" / f"frame-{i:06d}.depth.png")
            assert depth.shape == (cfg.height, cfg.width)
            assert np.nanmin(depth) > 0.2 and np.nanmax(depth) < 6.0  # inside a room of a few metres


def test_paths_are_handheld_like_and_test_runs_near_train():
    cfg = preset_config("room", 3)
    scene = make_scene("room", 3, textures=False)  # geometry only: fast
    paths = make_paths(scene, cfg)
    poses = [p.frame_poses() for p in paths]
    for p, P in zip(paths, poses):
        fine = p.centre_at(np.linspace(0, cfg.frames - 1, 4 * cfg.frames))
        assert np.all(scene.is_free(fine, margin=0.2))  # never inside or grazing a box or wall
        st = path_stats(P)
        assert 0.025 < st["step_m_median"] < 0.07, st
        assert 0.5 < st["turn_deg_median"] < 6.0, st
        # Looking roughly level: the optical axis stays within 50 degrees of horizontal.
        assert np.all(np.abs(P[:, 2, 2]) < np.sin(np.radians(50.001)))
    train = np.concatenate([poses[i - 1] for i in cfg.train_sequences])
    for i in cfg.test_sequences:
        test = poses[i - 1]
        gaps = np.linalg.norm(test[:, None, :3, 3] - train[None, :, :3, 3], axis=-1).min(1)
        cos = (np.einsum("nij,mij->nm", test[:, :3, :3], train[:, :3, :3]) - 1) / 2
        turns = np.degrees(np.arccos(np.clip(cos, -1, 1))).min(1)
        # A test path revisits a training path: each view near one training view in place and
        # direction (as in 7-Scenes), but not a copy of it.
        assert np.median(gaps) < 0.3 and np.median(turns) < 8.0, (np.median(gaps), np.median(turns))
        assert np.median(gaps) > 0.02 and np.median(turns) > 0.5, (np.median(gaps), np.median(turns))
        assert np.percentile(gaps, 90) < 0.5 and np.percentile(turns, 90) < 15.0


def test_training_paths_are_those_of_earlier_versions():
    # Test paths draw from their own random stream, so a seed's training frames (and every
    # label / NeRF benchmark measured on them) stay those of earlier versions: the last frame
    # of room's last training sequence, as version 0.1.0 wrote it before test paths revisited.
    cfg = preset_config("room", 0)
    paths = make_paths(make_scene("room", 0, textures=False), cfg)
    np.testing.assert_allclose(paths[5].frame_poses()[79][:3, 3],
                               [-0.9023023287697551, -1.0003285390606242, 1.0438689280990852], atol=1e-9)
    assert [type(p).__name__ for p in paths] == ["Trajectory"] * 2 + ["Revisit", "Trajectory", "Revisit", "Trajectory"]


def test_synthesis_is_deterministic_and_seed_dependent(tmp_path):
    cfg = preset_config("tiny", 5).with_overrides({"frames": 3, "sequences": 2, "test_sequences": [2]})
    synthesize(tmp_path / "a", cfg, progress=False, workers=1)
    synthesize(tmp_path / "b", cfg, progress=False, workers=2)  # processes do not change the bytes
    synthesize(tmp_path / "c", replace(cfg, seed=6), progress=False)
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    assert len(files) == 2 * 3 * 3 + 4
    for f in files:
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f
    for f in ("seq-01/frame-000000.color.png", "seq-01/frame-000000.pose.txt", "seq-02/frame-000002.depth.png"):
        assert (tmp_path / "a" / f).read_bytes() != (tmp_path / "c" / f).read_bytes(), f


def test_each_degradation_changes_only_the_image(tiny_scene):
    cfg = preset_config("tiny", 0).with_overrides({"width": 80, "height": 60, "frames": 6})
    K = cfg.intrinsics
    path = make_paths(tiny_scene, cfg)[0]
    off = Degradations()

    def shot(deg, i=3):
        cap = capture_schedule(np.random.default_rng(7), cfg.frames, deg)[i]
        return capture_frame(tiny_scene, K, path, i, cap, deg)

    clean, depth0, pose0 = shot(off)
    again, _, _ = shot(off)
    np.testing.assert_array_equal(clean, again)
    grad = lambda im: np.abs(np.diff(im.astype(float), axis=1)).mean()  # noqa: E731
    for name in SWITCHES:
        img, depth, pose = shot(replace(off, **{name: True}))
        assert np.abs(img.astype(int) - clean).max() > 10, name  # visibly different
        np.testing.assert_array_equal(depth, depth0)  # depth and pose: the nominal instant
        np.testing.assert_array_equal(pose, pose0)
        diff = np.abs(img.astype(float) - clean).mean(2)
        if name == "motion_blur":
            assert grad(img) < grad(clean)  # blur removes detail
        elif name == "noise":
            assert abs((img.astype(float) - clean).mean()) < 1.0  # zero-mean
            assert diff.mean() > 1.0
        elif name == "rolling_shutter":
            H = K.height
            mid = diff[H // 2 - 2:H // 2 + 2].mean()
            edge = np.concatenate([diff[:4], diff[-4:]]).mean()
            assert edge > 3 * mid  # rows far from the middle were exposed at other instants
    # Exposure drifts within a sequence: gains differ between frames.
    log_gains = np.array([[np.log(c.gain) for c in capture_schedule(np.random.default_rng(s), 80, replace(off, exposure=True))]
                          for s in range(5)])
    assert log_gains.std() > 0.1  # brightness really changes ...
    assert np.abs(np.diff(log_gains, axis=1)).max() < 0.15  # ... but drifts smoothly, like auto-exposure


def test_degradation_config_validation():
    cfg = preset_config("room", 0)
    assert cfg.degradations.any() and not preset_config("tiny", 0).degradations.any()
    c2 = cfg.with_overrides({"degradations": {"noise": False, "readout": 0.5}})
    assert not c2.degradations.noise and c2.degradations.readout == 0.5 and c2.degradations.motion_blur
    with pytest.raises(WsclocError, match="unknown key"):
        cfg.with_overrides({"degradations": {"blurr": True}})
    with pytest.raises(WsclocError, match="motion_blur: expected true or false"):
        cfg.with_overrides({"degradations": {"motion_blur": "yes"}})
    with pytest.raises(WsclocError, match="test_sequences"):
        cfg.with_overrides({"test_sequences": [9]})
    with pytest.raises(WsclocError, match="width"):
        cfg.with_overrides({"width": 0})


def test_cli_writes_layout_and_refuses_non_empty_out(tmp_path, capsys):
    out = tmp_path / "synth"
    rc = main(["synth", str(out), "--preset", "tiny", "--frames", "2", "--quiet"])
    assert rc == 0
    assert (out / "TrainSplit.txt").exists() and (out / "seq-03" / "frame-000001.color.png").exists()
    meta = json.loads((out / "synth.json").read_text())
    assert meta["preset"] == "tiny" and meta["seed"] == 0 and meta["config"]["frames"] == 2  # --frames wins
    assert len([p for p in out.rglob("*") if p.is_file()]) == 3 * 2 * 3 + 4  # colour, depth, pose per frame
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    rc = main(["synth", str(out), "--preset", "tiny", "--seed", "1", "--quiet"])
    assert rc == 2
    assert "already exists" in capsys.readouterr().err
    after = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["synth"]  # no temporary left behind


def test_cli_switches_and_config_file(tmp_path, capsys):
    parse = build_parser().parse_args
    cfg = config_from_args(parse(["synth", "x", "--preset", "room", "--no-rolling-shutter"]))
    assert cfg.degradations.motion_blur and not cfg.degradations.rolling_shutter
    cfg = config_from_args(parse(["synth", "x", "--preset", "room", "--no-degrade", "--noise"]))
    assert cfg.degradations.noise and not cfg.degradations.motion_blur and not cfg.degradations.exposure
    cfg = config_from_args(parse(["synth", "x", "--preset", "tiny", "--degrade", "--width", "128"]))
    assert cfg.degradations.any() and (cfg.width, cfg.height) == (128, 96)
    assert cfg.intrinsics.fx == pytest.approx(585.0 * 128 / 640)
    conf = tmp_path / "c.json"
    conf.write_text(json.dumps({"frames": 4, "degradations": {"exposure": True}}))
    cfg = config_from_args(parse(["synth", "x", "--preset", "tiny", "--config", str(conf)]))
    assert cfg.frames == 4 and cfg.degradations.exposure and not cfg.degradations.noise
    conf.write_text(json.dumps({"frame": 4}))
    rc = main(["synth", str(tmp_path / "o"), "--preset", "tiny", "--config", str(conf)])
    assert rc == 2 and "unknown key" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


# -- the street and object scenes ---------------------------------------------------------------


@pytest.fixture(scope="module")
def street_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("street") / "data"
    assert main(["synth", str(out), "--preset", "street-tiny", "--quiet"]) == 0
    return out, preset_config("street-tiny", 0)


@pytest.fixture(scope="module")
def object_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("object") / "data"
    assert main(["synth", str(out), "--preset", "object-tiny", "--quiet"]) == 0
    return out, preset_config("object-tiny", 0)


def _frames(root, cfg):
    """(sequence index from 0, frame, rgb, depth, pose) of every frame of a dataset."""
    for s in range(cfg.sequences):
        for i in range(cfg.frames):
            rgb, depth, pose = _read_frame(root, s + 1, i)
            yield s, i, rgb, depth, pose


def _surface_distance(boxes, points):
    """(N,) distance of each point (N, 3) to the nearest box surface."""
    best = np.full(len(points), np.inf)
    for box in boxes:
        q = np.abs((points - box.centre) @ box.rotation) - box.half
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
        inside = -np.max(q, axis=1)
        best = np.minimum(best, np.where(np.all(q <= 0, axis=1), inside, outside))
    return best


def _depth_points(depth, pose, K):
    """World points (N, 3) of the pixels with valid depth."""
    ok = np.isfinite(depth).reshape(-1)
    o, d = pixel_to_ray(pixel_grid(K.width, K.height).reshape(-1, 2)[ok], K.K, pose)
    return o + depth.reshape(-1)[ok, None] * d


@pytest.mark.parametrize("which", ["street", "object"])
def test_new_scenes_have_the_layout_and_exact_poses(which, street_dataset, object_dataset):
    """Every valid depth pixel, lifted with its frame's stored pose, lies on a surface of the
    scene (the transients placed for that frame); with the pose 3 cm off, most do not."""
    root, cfg = street_dataset if which == "street" else object_dataset
    assert (root / "TrainSplit.txt").read_text().split() == ["sequence1", "sequence2"]
    assert (root / "TestSplit.txt").read_text().split() == ["sequence3"]
    assert json.loads((root / "synth.json").read_text())["scene"]["layout"] == which
    assert Intrinsics.from_dict(json.loads((root / "intrinsics.json").read_text())) == cfg.intrinsics
    scene, K = make_scene(cfg.preset, cfg.seed, textures=False), cfg.intrinsics
    for s, i, _rgb, depth, pose in _frames(root, cfg):
        boxes = scene.at_time(s, i).objects + ([scene.room] if scene.enclosed else [])
        gap = _surface_distance(boxes, _depth_points(depth, pose, K))
        assert np.all(gap < 2e-3), (s, i, gap.max())  # millimetre depth quantisation
        shifted = pose.copy()
        shifted[:3, 3] += [0.03, -0.02, 0.01]
        assert np.mean(_surface_distance(boxes, _depth_points(depth, shifted, K)) > 2e-3) > 0.5, (s, i)


def test_street_has_sky_far_depths_and_walks_along_the_street(street_dataset):
    root, cfg = street_dataset
    scene = make_scene(cfg.preset, cfg.seed, textures=False)
    sky_fractions = []
    for s, i, rgb, depth, pose in _frames(root, cfg):
        _, exact = render(scene.at_time(s, i), cfg.intrinsics, pose, with_rgb=False)
        t_all, _ = trace(scene.at_time(s, i), *_rays(cfg.intrinsics, pose))  # every box against every ray
        np.testing.assert_array_equal(np.nan_to_num(exact.reshape(-1), nan=np.inf), t_all)
        sky = ~np.isfinite(exact)
        # The sky: nothing hit, in the upper part of the image, blue, invalid in the depth
        # image, as is what lies past the 16-bit millimetre range.
        sky_fractions.append(sky.mean())
        assert sky[: cfg.height // 3].sum() >= 3 * sky[-cfg.height // 3:].sum()
        inner = sky[1:-1, 1:-1] & sky[:-2, 1:-1] & sky[2:, 1:-1] & sky[1:-1, :-2] & sky[1:-1, 2:]  # not mixed by AA
        assert np.all(rgb[1:-1, 1:-1][inner][:, 2] > rgb[1:-1, 1:-1][inner][:, 0] + 0.05)
        far = np.where(sky, np.inf, exact) > 65.535
        np.testing.assert_array_equal(np.isfinite(depth), ~far)
        np.testing.assert_allclose(depth[~far], exact[~far], atol=5e-4)
    assert np.mean(np.array(sky_fractions) > 0.01) > 0.6 and 0.03 < np.mean(sky_fractions) < 0.5, sky_fractions
    # The full preset's walks: along the street at a walking pace, on lanes of their own,
    # seeing from a couple of metres to the street's far end.
    full = preset_config("street", 0)
    scene = make_scene("street", 0, textures=False)
    walks = [p.frame_poses() for p in make_paths(scene, full)]
    depths = []
    for s, P in enumerate(walks):
        for i in range(0, full.frames, 10):
            _, exact = render(scene.at_time(s, i), cfg.intrinsics, P[i], with_rgb=False)
            depths.append(exact[np.isfinite(exact)])
        kept = P[::10, :3, 3]
        spacing = np.linalg.norm(np.diff(kept, axis=0), axis=1)
        assert 1.0 < np.median(spacing) < 2.0, spacing
        assert kept[-1, 0] - kept[0, 0] > 25.0  # forwards along the street (x)
    depths = np.concatenate(depths)
    assert depths.min() < 3.0 and np.percentile(depths, 99) > 60.0, (depths.min(), np.percentile(depths, 99))
    lanes = [np.median(P[:, 1, 3]) for P in walks]
    heights = [np.median(P[:, 2, 3]) for P in walks]
    assert min(abs(a - b) for k, a in enumerate(lanes) for b in lanes[k + 1:]) > 1.0
    assert len({round(h, 1) for h in heights}) == 3


def test_street_transients_come_go_and_move(street_dataset):
    root, cfg = street_dataset
    scene = make_scene(cfg.preset, cfg.seed, textures=False)
    mover = next(m for m in scene.movers if m.sequence == 0 and m.end - m.start > 1.0)
    t0, t1 = mover.start + 0.25, mover.end - 0.25
    a, b = scene.at_time(0, t0), scene.at_time(0, t1)
    assert mover.box in a.object_indices and mover.box in b.object_indices
    np.testing.assert_allclose(b.boxes[mover.box].centre[:2] - a.boxes[mover.box].centre[:2],
                               mover.velocity * (t1 - t0))
    assert mover.box not in scene.at_time(0, mover.end + 1.0).object_indices
    assert mover.box not in scene.at_time(1, t0).object_indices  # another walk: not there
    # Seen from 6 m away: there at t0, gone after its end, the street behind it instead.
    centre = a.boxes[mover.box].centre
    c2w = _look_at(centre + [0.0, 6.0, 0.6], centre)
    K = Intrinsics(40, 30, 36.0, 36.0, 19.5, 14.5)
    _, with_it = render(a, K, c2w, with_rgb=False)
    _, without = render(scene.at_time(0, mover.end + 1.0), K, c2w, with_rgb=False)
    assert with_it[15, 20] == pytest.approx(6.0 - a.boxes[mover.box].half[1], abs=0.05)
    assert not np.isclose(without[15, 20], with_it[15, 20])
    # No transient ever comes within half a metre of a walk's camera.
    walks = make_paths(scene, cfg)
    for s, path in enumerate(walks):
        for i, pose in enumerate(path.frame_poses()):
            at = scene.at_time(s, i)
            assert not any(at.boxes[m.box].contains(pose[None, :3, 3], 0.5)[0] for m in scene.movers
                           if m.box in at.object_indices)
    # The dataset's frames see transients in some frames and not in others: the stored depth
    # differs from the street's without them there only.
    seen = []
    for s, i, _rgb, depth, pose in _frames(root, cfg):
        _, empty = render(scene, cfg.intrinsics, pose, with_rgb=False)
        stored = np.where(np.isfinite(depth), depth, 0.0)
        seen.append(np.abs(stored - np.where(empty < 65.535, empty, 0.0)).max() > 0.01)
    assert 0 < sum(seen) < len(seen), seen


def test_object_views_look_at_the_object(object_dataset):
    root, cfg = object_dataset
    scene = make_scene(cfg.preset, cfg.seed, textures=False)
    centre = np.asarray(scene.info["object_centre"])
    K = cfg.intrinsics
    elevations, azimuths = [[] for _ in range(cfg.sequences)], [[] for _ in range(cfg.sequences)]
    for s, _i, _rgb, depth, pose in _frames(root, cfg):
        uv, z = project(centre[None], K.K, pose)
        assert z[0] > 0 and np.all(np.abs(uv[0] - [K.cx, K.cy]) < [0.25 * K.width, 0.25 * K.height])
        # What the centre's pixel sees is the object (within its size of the centre), not the studio.
        u, v = np.round(uv[0]).astype(int)
        assert abs(depth[v, u] - z[0]) < 0.3
        offset = pose[:3, 3] - centre
        elevations[s].append(np.degrees(np.arcsin(offset[2] / np.linalg.norm(offset))))
        azimuths[s].append(np.arctan2(offset[1], offset[0]))
    med = [np.median(e) for e in elevations]
    assert min(abs(a - b) for k, a in enumerate(med) for b in med[k + 1:]) > 8.0  # rings at distinct elevations
    for az in azimuths:  # each ring goes all the way round
        steps = np.diff(np.unwrap(az))
        assert np.all(steps > 0) and np.sum(steps) == pytest.approx(2 * np.pi * (cfg.frames - 1) / cfg.frames, rel=0.05)


def test_run_builtin_scene_option(tmp_path):
    from wscloc.stages.run import RunOptions, run_all

    scene_dir = tmp_path / "r.scene"
    scene_dir.mkdir()
    (scene_dir / "synth.json").write_text(json.dumps({"config": {"preset": "room"}}))
    with pytest.raises(WsclocError, match="holds the built-in scene 'room', not 'street'"):
        run_all(RunOptions(data="builtin", run=str(tmp_path / "r"), scene="street"))
    with pytest.raises(WsclocError, match="names a built-in scene"):
        run_all(RunOptions(data=str(tmp_path), run=str(tmp_path / "r2"), scene="object"))
    args = build_parser().parse_args(["run", "builtin", "x", "--scene", "street"])
    assert args.scene == "street"
    assert build_parser().parse_args(["run"]).scene is None  # the room, as before


def test_builtin_scene_is_generated_once_into_the_cache_and_a_damaged_cache_again(tmp_path, monkeypatch):
    from wscloc.synth import cache

    monkeypatch.setenv("WSCLOC_CACHE", str(tmp_path / "cache"))
    generated = []

    def counted(out, cfg, **kw):
        generated.append(cfg.seed)
        return synthesize(out, cfg, **kw)

    monkeypatch.setattr(cache, "synthesize", counted)
    cfg = preset_config("street-tiny", 0)
    notes: list[str] = []
    cache.builtin_scene(cfg, tmp_path / "a.scene", progress=False, log=notes.append)
    cache.builtin_scene(cfg, tmp_path / "b.scene", progress=False, log=notes.append)
    assert generated == [0] and not notes
    folder = cache.cache_dir(cfg)
    assert folder.parent == tmp_path / "cache" / "synth"
    files = sorted(p.relative_to(tmp_path / "a.scene").as_posix() for p in (tmp_path / "a.scene").rglob("*") if p.is_file())
    assert "synth.json" in files and cache.MANIFEST not in files and len(files) == 4 + 3 * 6 * 3
    for name in files:  # each run has the cached bytes
        assert (tmp_path / "b.scene" / name).read_bytes() == (folder / name).read_bytes()
    direct = tmp_path / "direct"
    synthesize(direct, cfg, progress=False)
    assert all((direct / name).read_bytes() == (folder / name).read_bytes() for name in files)

    # a changed frame (replaced, so the runs' links keep their bytes) is found and regenerated
    frame = folder / "seq-01" / "frame-000000.color.png"
    kept = frame.read_bytes()
    frame.unlink()
    frame.write_bytes(kept[:-1] + bytes([kept[-1] ^ 1]))
    assert "differs from the manifest's hash" in cache.problem(folder)
    cache.builtin_scene(cfg, tmp_path / "c.scene", progress=False, log=notes.append)
    assert generated == [0, 0] and len(notes) == 1 and "generating the scene again" in notes[0]
    assert cache.problem(folder) is None and (tmp_path / "c.scene" / "seq-01" / "frame-000000.color.png").read_bytes() == kept
    (folder / cache.MANIFEST).unlink()
    assert cache.problem(folder) == f"no readable {cache.MANIFEST}"

    # another seed is another scene
    assert cache.cache_dir(preset_config("street-tiny", 1)) != folder


def test_builtin_scene_cache_written_by_another_run_meanwhile_is_used(tmp_path, monkeypatch):
    from wscloc.synth import cache

    monkeypatch.setenv("WSCLOC_CACHE", str(tmp_path / "cache"))
    cfg = preset_config("street-tiny", 0)
    real = cache.synthesize

    def racing(out, config, **kw):
        monkeypatch.setattr(cache, "synthesize", real)
        cache.cached_scene(config, progress=False)  # the other run finishes first
        return real(out, config, **kw)

    monkeypatch.setattr(cache, "synthesize", racing)
    folder = cache.cache_dir(cfg)
    killed = folder.parent / f"..{folder.name}.4194305.abc.tmp.4194305.def.tmp"  # a dead generator's
    (killed / "seq-01").mkdir(parents=True)
    assert cache.cached_scene(cfg, progress=False) == folder
    assert cache.problem(folder) is None
    assert [p.name for p in folder.parent.iterdir()] == [folder.name]  # no temporaries left


def test_builtin_scene_without_a_writable_cache_is_generated_into_the_run(tmp_path, monkeypatch):
    from wscloc.synth import cache

    (tmp_path / "file").write_text("not a folder")
    monkeypatch.setenv("WSCLOC_CACHE", str(tmp_path / "file" / "cache"))
    notes: list[str] = []
    cfg = preset_config("street-tiny", 0)
    cache.builtin_scene(cfg, tmp_path / "a.scene", progress=False, log=notes.append)
    assert len(notes) == 1 and "cannot write" in notes[0] and "WSCLOC_CACHE" in notes[0]
    assert (tmp_path / "a.scene" / "synth.json").is_file() and not (tmp_path / "a.scene" / cache.MANIFEST).exists()
