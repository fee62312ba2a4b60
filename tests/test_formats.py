"""Scene formats: readers, writers, detection, and the `info` / `convert` commands."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from wscloc.cli import main
from wscloc.errors import WsclocError
from wscloc.formats import detect_format, load_scene, read_colmap_flags, read_colmap_poses, write_colmap_text, write_scene
from wscloc.geometry.camera import Intrinsics
from wscloc.io import write_image
from wscloc.scene import Frame, Scene

SEVEN_SCENES = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "7scenes_stairs_mini"
needs_sample = pytest.mark.skipif(
    not SEVEN_SCENES.is_dir(), reason=f"real 7-Scenes sample not found at {SEVEN_SCENES} (CI puts shared/ beside the clone)"
)


def _image(path: Path, w: int = 8, h: int = 6, value: int = 0) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    write_image(path, np.full((h, w, 3), value, dtype=np.uint8))
    return path


def _random_c2w(rng) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    m[:3, 3] = rng.normal(size=3)
    return m


def _raw_7scenes_pose(path: Path) -> np.ndarray:
    return np.loadtxt(path)


def _so3_projected(m: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(m[:3, :3])
    out = m.copy()
    out[:3, :3] = U @ Vt
    return out


def _no_leftovers(parent: Path, allowed: set[str]) -> None:
    assert {p.name for p in parent.iterdir()} == allowed


# --------------------------------------------------------------------------- 7-Scenes, real sample


@needs_sample
def test_7scenes_sample_reads_as_the_files_say():
    scene = load_scene(SEVEN_SCENES)
    assert detect_format(SEVEN_SCENES) == "7scenes" and scene.source_format == "7scenes"
    assert len(scene.frames) == 12
    assert {s for s in scene.sequences("train")} == {"seq-02", "seq-03"}  # TrainSplit.txt: sequence2, sequence3
    assert {s for s in scene.sequences("test")} == {"seq-01", "seq-04"}
    f = scene.frame("seq-01/frame-000002.color.jpg")
    assert f.time_index == 2 and f.split == "test" and f.depth_path.name == "frame-000002.depth.png"
    assert f.intrinsics == Intrinsics(640, 480, 585.0, 585.0, 320.0, 240.0)
    raw = _raw_7scenes_pose(SEVEN_SCENES / "seq-01" / "frame-000002.pose.txt")
    R = f.gt_c2w[:3, :3]
    assert np.abs(R.T @ R - np.eye(3)).max() < 1e-12 and np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    assert np.abs(raw[:3, :3].T @ raw[:3, :3] - np.eye(3)).max() > 1e-6  # the file itself is not orthonormal
    np.testing.assert_allclose(f.gt_c2w, _so3_projected(raw), atol=1e-12)
    assert all(fr.input_c2w is None for fr in scene.frames)


@needs_sample
@pytest.mark.parametrize("to", ["colmap", "transforms", "7scenes"])
def test_convert_7scenes_sample_round_trips_poses(tmp_path, to):
    out = tmp_path / f"out_{to}"
    assert main(["convert", str(SEVEN_SCENES), str(out), "--to", to]) == 0
    src = load_scene(SEVEN_SCENES)
    back = load_scene(out)
    assert back.source_format == to
    assert sorted(f.name for f in back.frames) == sorted(f.name for f in src.frames)
    for f in src.frames:
        g = back.frame(f.name)
        raw = _raw_7scenes_pose(SEVEN_SCENES / f.name.replace(".color.jpg", ".pose.txt"))
        np.testing.assert_allclose(g.gt_c2w, _so3_projected(raw), rtol=0, atol=1e-9)  # kind "gt" is preserved
        assert g.input_c2w is None
        assert (g.split, g.sequence, g.time_index) == (f.split, f.sequence, f.time_index)
        for k in ("width", "height", "fx", "fy", "cx", "cy"):
            assert getattr(g.intrinsics, k) == pytest.approx(getattr(f.intrinsics, k), abs=1e-12)
        assert g.image_path.read_bytes() == f.image_path.read_bytes()


@needs_sample
def test_colmap_writer_output_is_what_pycolmap_reads(tmp_path):
    """Checks the written model with pycolmap itself, not with our reader."""
    import pycolmap

    out = tmp_path / "model"
    assert main(["convert", str(SEVEN_SCENES), str(out), "--to", "colmap"]) == 0
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert rec.num_images() == 12
    src = load_scene(SEVEN_SCENES)
    by_name = {im.name: im for im in rec.images.values()}
    for f in src.frames:
        im = by_name[f.name]
        np.testing.assert_allclose(im.projection_center(), f.gt_c2w[:3, 3], atol=1e-12)
        np.testing.assert_allclose(im.cam_from_world().rotation.matrix(), f.gt_c2w[:3, :3].T, atol=1e-12)
        cam = rec.cameras[im.camera_id]
        # COLMAP puts the centre of the top-left pixel at (0.5, 0.5); we put it at (0, 0).
        assert (cam.principal_point_x, cam.principal_point_y) == (320.5, 240.5)


@needs_sample
def test_transforms_writer_uses_opengl_axes(tmp_path):
    out = tmp_path / "tf"
    assert main(["convert", str(SEVEN_SCENES), str(out), "--to", "transforms"]) == 0
    doc = json.loads((out / "transforms.json").read_text())
    src = load_scene(SEVEN_SCENES)
    for entry in doc["frames"]:
        gl = np.array(entry["transform_matrix"])
        cv = src.frame(entry["file_path"]).gt_c2w
        # OpenGL camera: x right, y up, looks down -z; OpenCV: x right, y down, looks down +z.
        np.testing.assert_allclose(gl[:3, 0], cv[:3, 0], atol=1e-12)
        np.testing.assert_allclose(gl[:3, 1], -cv[:3, 1], atol=1e-12)
        np.testing.assert_allclose(gl[:3, 2], -cv[:3, 2], atol=1e-12)
        np.testing.assert_allclose(gl[:3, 3], cv[:3, 3], atol=1e-12)
    assert doc["cx"] == 320.5 and doc["wscloc_poses"] == "gt"
    assert len(doc["test_filenames"]) == 6 and len(doc["train_filenames"]) == 6


@needs_sample
def test_info_on_sample_reports_splits_and_extent(capsys):
    assert main(["info", str(SEVEN_SCENES)]) == 0
    text = capsys.readouterr().out
    src = load_scene(SEVEN_SCENES)
    c = np.array([f.gt_c2w[:3, 3] for f in src.frames])
    assert "train 6, test 6" in text and "seq-04: 3 frames" in text and "640x480 (12 frames)" in text
    assert f"x [{c[:, 0].min():.4g}, {c[:, 0].max():.4g}]" in text
    path = sum(
        np.linalg.norm(np.diff(np.array([f.gt_c2w[:3, 3] for f in seq]), axis=0), axis=1).sum()
        for seq in src.sequences().values()
    )
    assert f"path length (consecutive frames per sequence): {path:.4g}" in text


# --------------------------------------------------------------------------- 7-Scenes, synthetic files


def _write_7scenes(root: Path, poses: dict[str, list[np.ndarray]], train=("sequence1",), test=(), size=(8, 6)):
    for seq, mats in poses.items():
        for i, m in enumerate(mats):
            _image(root / seq / f"frame-{i:06d}.color.png", *size)
            np.savetxt(root / seq / f"frame-{i:06d}.pose.txt", m)
    (root / "TrainSplit.txt").write_text("".join(s + "\n" for s in train))
    (root / "TestSplit.txt").write_text("".join(s + "\n" for s in test))


def test_7scenes_intrinsics_default_scaled_and_override(tmp_path):
    rng = np.random.default_rng(0)
    root = tmp_path / "s"
    _write_7scenes(root, {"seq-01": [_random_c2w(rng) for _ in range(2)]}, size=(320, 240))
    f = load_scene(root).frames[0]
    # 585 at 640x480 halved; pixel-centre convention: (320 + 0.5) * 0.5 - 0.5.
    assert (f.intrinsics.fx, f.intrinsics.fy, f.intrinsics.cx, f.intrinsics.cy) == (292.5, 292.5, 159.75, 119.75)
    doc = {"width": 320, "height": 240, "fx": 300.0, "fy": 301.0, "cx": 150.0, "cy": 110.0,
           "frames": {"seq-01/frame-000001.color.png": {"width": 640, "height": 480, "fx": 500, "fy": 500, "cx": 319.5, "cy": 239.5}}}
    (root / "intrinsics.json").write_text(json.dumps(doc))
    s = load_scene(root)
    assert s.frames[0].intrinsics == Intrinsics(320, 240, 300.0, 301.0, 150.0, 110.0)
    assert s.frames[1].intrinsics == Intrinsics(320, 240, 250.0, 250.0, 159.5, 119.5)  # override, scaled to the image
    (root / "intrinsics.json").write_text(json.dumps({"width": 320, "fx": 1}))
    with pytest.raises(WsclocError, match=r"intrinsics.json: the root object lacks height, fy, cx, cy"):
        load_scene(root)


def test_7scenes_accepts_slightly_non_orthonormal_rotation_and_projects_it(tmp_path):
    rng = np.random.default_rng(1)
    m = _random_c2w(rng)
    noisy = m.copy()
    noisy[:3, :3] += 1e-3 * rng.normal(size=(3, 3))
    root = tmp_path / "s"
    _write_7scenes(root, {"seq-01": [noisy]})
    got = load_scene(root).frames[0].gt_c2w
    np.testing.assert_allclose(got, _so3_projected(noisy), atol=1e-12)
    assert np.abs(got[:3, :3] - m[:3, :3]).max() < 1e-2


@pytest.mark.parametrize(
    "content, message",
    [
        ("1 0 0 0\n0 1 0 0\n0 0 1\n0 0 0 1\n", r"frame-000000.pose.txt:3: expected 4 numbers per row"),
        ("1 0 0 0\n0 1 0 nan\n0 0 1 0\n0 0 0 1\n", r"frame-000000.pose.txt:2: non-finite value 'nan'"),
        ("1 0 0 0\n0 1 0 0\n0 0 1 -1.#IND\n0 0 0 1\n", r"frame-000000.pose.txt:3: '-1.#IND' is not a number"),
        ("1 0 0 0\n0 1 0 0\n0 0 1 0\n", r"frame-000000.pose.txt: expected 4 rows of 4 numbers"),
        ("1.1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", r"frame-000000.pose.txt: rotation matrix is not orthonormal"),
        ("-1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", r"frame-000000.pose.txt: rotation matrix has det -1"),
        ("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 1 1\n", r"frame-000000.pose.txt: last row of the pose"),
    ],
)
def test_7scenes_bad_pose_files_name_file_and_line(tmp_path, content, message):
    root = tmp_path / "s"
    _write_7scenes(root, {"seq-01": [np.eye(4)]})
    (root / "seq-01" / "frame-000000.pose.txt").write_text(content)
    with pytest.raises(WsclocError, match=message):
        load_scene(root)


def test_7scenes_split_file_errors(tmp_path):
    root = tmp_path / "s"
    _write_7scenes(root, {"seq-01": [np.eye(4)]}, train=("sequence1",), test=("sequence3",))
    with pytest.raises(WsclocError, match=r"TestSplit.txt:1: names 'sequence3', but .*seq-03/ does not exist"):
        load_scene(root)
    (root / "TestSplit.txt").write_text("sequence1\nseq two\n")
    with pytest.raises(WsclocError, match=r"TestSplit.txt:2: expected a line 'sequenceN'"):
        load_scene(root)
    (root / "TestSplit.txt").write_text("sequence1\n")
    with pytest.raises(WsclocError, match=r"seq-01 is listed in both"):
        load_scene(root)
    (root / "TestSplit.txt").write_text("")
    (root / "seq-01" / "frame-000000.pose.txt").unlink()
    with pytest.raises(WsclocError, match=r"frame-000000.pose.txt: pose file not found"):
        load_scene(root)


def test_7scenes_writer_splits_mixed_sequences_and_keeps_input_kind(tmp_path):
    rng = np.random.default_rng(2)
    intr = Intrinsics(8, 6, 7.0, 7.0, 3.5, 2.5)
    frames = []
    for i in range(4):
        p = _image(tmp_path / "src" / f"v{i}.png", value=10 * i)
        frames.append(Frame(f"walk/v{i}.png", p, "walk", i, intr, "test" if i == 3 else "train", input_c2w=_random_c2w(rng)))
    frames[1].intrinsics = Intrinsics(8, 6, 9.0, 9.0, 3.5, 2.5)  # one frame differs: a per-frame override
    scene = Scene(frames)
    out = tmp_path / "seven"
    write_scene(scene, out, "7scenes")
    assert (out / "TrainSplit.txt").read_text() == "sequence1\n" and (out / "TestSplit.txt").read_text() == "sequence2\n"
    back = load_scene(out)
    assert [f.name for f in back.frames] == [
        "seq-01/frame-000000.color.png", "seq-01/frame-000001.color.png", "seq-01/frame-000002.color.png",
        "seq-02/frame-000003.color.png",
    ]
    for f, g in zip(frames, back.frames):
        assert g.gt_c2w is None
        np.testing.assert_allclose(g.input_c2w, f.input_c2w, atol=1e-12)
        assert g.intrinsics == f.intrinsics and g.split == f.split
        assert g.image_path.read_bytes() == f.image_path.read_bytes()
    assert load_scene(out, poses_as="gt").frames[0].gt_c2w is not None


# --------------------------------------------------------------------------- Cambridge


def _write_cambridge(root: Path, rng, n_train=4, n_test=2, size=(12, 8)):
    truth = {}
    nvm = ["NVM_V3", ""]
    lines = {"train": [], "test": []}
    for split, seq, n in (("train", "seq1", n_train), ("test", "seq2", n_test)):
        for i in range(n):
            name = f"{seq}/frame{i + 1:05d}.png"
            _image(root / name, *size)
            R_c2w = Rotation.random(random_state=rng)
            centre = rng.normal(scale=10, size=3)
            q_xyzw = R_c2w.inv().as_quat()  # world-to-camera rotation
            q_wxyz = [q_xyzw[3], *q_xyzw[:3]]
            lines[split].append(f"{name} " + " ".join(repr(float(v)) for v in [*centre, *q_wxyz]))
            c2w = np.eye(4)
            c2w[:3, :3], c2w[:3, 3] = R_c2w.as_matrix(), centre
            focal = 10.0 + len(truth)
            truth[name] = (c2w, focal)
            if name != "seq2/frame00002.png":  # one image the SfM model lacks
                nvm.append(f"{name[:-4]}.jpg {focal} " + " ".join(map(str, q_wxyz)) + " " + " ".join(map(str, centre)) + " 0.01 0")
    nvm.insert(2, str(len(nvm) - 2))
    nvm += ["", "0", ""]  # no points
    (root / "reconstruction.nvm").write_text("\n".join(nvm) + "\n")
    header = "Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]\n\n"
    for split in ("train", "test"):
        (root / f"dataset_{split}.txt").write_text(header + "\n".join(lines[split]) + "\n")
    return truth


def test_cambridge_reads_back_synthetic_poses(tmp_path):
    rng = np.random.default_rng(3)
    root = tmp_path / "KingsCollege"
    truth = _write_cambridge(root, rng)
    assert detect_format(root) == "cambridge"
    scene = load_scene(root)
    assert len(scene.train) == 4 and len(scene.test) == 2
    assert list(scene.sequences()) == ["seq1", "seq2"]
    for f in scene.frames:
        c2w, focal = truth[f.name]
        np.testing.assert_allclose(f.gt_c2w, c2w, rtol=0, atol=1e-12)
        if f.name != "seq2/frame00002.png":
            assert f.intrinsics == Intrinsics(12, 8, focal, focal, 5.5, 3.5)
    assert [f.time_index for f in scene.sequences()["seq1"]] == [0, 1, 2, 3]
    missing = scene.frame("seq2/frame00002.png")
    nvm_focals = [truth[n][1] for n in truth if n != "seq2/frame00002.png"]
    assert missing.intrinsics.fx == np.median(nvm_focals) and scene.extra["focal_from_median"] == 1


def test_cambridge_bad_inputs(tmp_path):
    rng = np.random.default_rng(4)
    root = tmp_path / "c"
    _write_cambridge(root, rng)
    train = root / "dataset_train.txt"
    good = train.read_text()
    train.write_text(good + "seq1/frame00001.png 1 2 3 1 0 0\n")
    with pytest.raises(WsclocError, match=r"dataset_train.txt:8: expected 'IMAGE X Y Z QW QX QY QZ' \(8 fields\), got 7"):
        load_scene(root)
    train.write_text(good + "seq1/frame00009.png 1 2 3 2 0 0 0\n")
    with pytest.raises(WsclocError, match=r"dataset_train.txt:8: quaternion .* has norm 2"):
        load_scene(root)
    train.write_text(good + "seq1/frame00009.png 1 2 inf 1 0 0 0\n")
    with pytest.raises(WsclocError, match=r"dataset_train.txt:8: non-finite value 'inf'"):
        load_scene(root)
    train.write_text(good)
    nvm = root / "reconstruction.nvm"
    lines = nvm.read_text().splitlines()
    lines[4] = lines[4].replace(lines[4].split()[1], "-3", 1)
    nvm.write_text("\n".join(lines))
    with pytest.raises(WsclocError, match=r"reconstruction.nvm:5: focal length must be positive"):
        load_scene(root)
    nvm.unlink()
    with pytest.raises(WsclocError, match=r"reconstruction.nvm: not found"):
        load_scene(root)


# --------------------------------------------------------------------------- COLMAP


def _build_binary_model(proj: Path, rng):
    """A pycolmap reconstruction made through pycolmap's own API, written as binary."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    specs = [
        ("SIMPLE_PINHOLE", [20.0, 8.0, 6.0]),
        ("PINHOLE", [20.0, 21.0, 8.0, 6.0]),
        ("SIMPLE_RADIAL", [20.0, 8.0, 6.0, 0.01]),
        ("RADIAL", [20.0, 8.0, 6.0, 0.01, -0.002]),
        ("OPENCV", [20.0, 21.0, 8.0, 6.0, 0.01, -0.002, 0.001, 0.0005]),
    ]
    truth = {}
    for cam_id, (model, params) in enumerate(specs, 1):
        cam = pycolmap.Camera.create_from_model_name(cam_id, model, 20.0, 16, 12)
        cam.params = params
        rec.add_camera_with_trivial_rig(cam)
    # Image ids deliberately not in name order: images are matched by name.
    for k, image_id in enumerate([9, 3, 5, 1, 7]):
        name = f"walk/img{k:02d}.png"
        _image(proj / "images" / name, 16, 12)
        R_cw = Rotation.random(random_state=rng)
        t_cw = rng.normal(size=3)
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(R_cw.as_quat()), t_cw)
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=k + 1, image_id=image_id), pose)
        w2c = np.eye(4)
        w2c[:3, :3], w2c[:3, 3] = R_cw.as_matrix(), t_cw
        truth[name] = (np.linalg.inv(w2c), specs[k])
    (proj / "sparse" / "0").mkdir(parents=True)
    rec.write_binary(str(proj / "sparse" / "0"))
    return truth


def test_colmap_binary_model_reads_back(tmp_path):
    rng = np.random.default_rng(5)
    proj = tmp_path / "proj"
    truth = _build_binary_model(proj, rng)
    assert not list((proj / "sparse" / "0").glob("*.txt"))
    assert detect_format(proj) == "colmap"
    scene = load_scene(proj)
    assert [f.name for f in scene.frames] == sorted(truth)
    expected_dist = {
        "SIMPLE_PINHOLE": (), "PINHOLE": (), "SIMPLE_RADIAL": (0.01, 0.0, 0.0, 0.0),
        "RADIAL": (0.01, -0.002, 0.0, 0.0), "OPENCV": (0.01, -0.002, 0.001, 0.0005),
    }
    for f in scene.frames:
        c2w, (model, params) = truth[f.name]
        assert f.gt_c2w is None
        np.testing.assert_allclose(f.input_c2w, c2w, rtol=0, atol=1e-12)
        assert f.split == "train" and f.sequence == "walk"
        fy = params[1] if model in ("PINHOLE", "OPENCV") else params[0]
        assert (f.intrinsics.fx, f.intrinsics.fy) == (params[0], fy)
        assert (f.intrinsics.cx, f.intrinsics.cy) == (7.5, 5.5)  # COLMAP (8, 6) minus half a pixel
        assert f.intrinsics.dist == pytest.approx(expected_dist[model])
    assert [f.time_index for f in scene.frames] == [0, 1, 2, 3, 4]
    gt_scene = load_scene(proj / "sparse" / "0", poses_as="gt")  # model folder given directly
    np.testing.assert_allclose(gt_scene.frames[0].gt_c2w, truth[scene.frames[0].name][0], atol=1e-12)
    poses = read_colmap_poses(proj)
    assert set(poses) == set(truth)
    for name, (intr, c2w) in poses.items():
        np.testing.assert_allclose(c2w, truth[name][0], atol=1e-12)


def test_colmap_unsupported_camera_model(tmp_path):
    import pycolmap

    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera.create_from_model_name(1, "OPENCV_FISHEYE", 20.0, 16, 12)
    rec.add_camera_with_trivial_rig(cam)
    rec.add_image_with_trivial_frame(pycolmap.Image(name="a.png", camera_id=1, image_id=1), pycolmap.Rigid3d())
    model = tmp_path / "m"
    model.mkdir()
    rec.write_text(str(model))
    with pytest.raises(WsclocError, match=r"camera 1 has model OPENCV_FISHEYE .* supported: SIMPLE_PINHOLE"):
        read_colmap_poses(model)


def test_write_colmap_text_round_trip_with_points_and_flags(tmp_path):
    import pycolmap

    rng = np.random.default_rng(6)
    a = Intrinsics(16, 12, 20.0, 20.0, 7.5, 5.5)
    b = Intrinsics(16, 12, 20.0, 21.0, 7.0, 5.0, (0.1, 0.01, 0.001, 0.002))
    c = Intrinsics(16, 12, 22.0, 22.0, 7.5, 5.5, (0.1, 0.01, 0.001, 0.002, 0.0003))
    entries = [(f"s/{i}.png", [a, b, c, a][i], _random_c2w(rng)) for i in range(4)]
    pts = rng.normal(size=(5, 3))
    model = tmp_path / "labels"
    write_colmap_text(model, entries, pts, flags={"s/2.png": ["interpolated"]}, sidecar={"poses": "input"})
    rec = pycolmap.Reconstruction(str(model))
    assert rec.num_cameras() == 3 and rec.num_points3D() == 5
    np.testing.assert_allclose(sorted(p.xyz.tolist() for p in rec.points3D.values()), sorted(pts.tolist()), atol=1e-12)
    poses = read_colmap_poses(model)
    assert list(poses) == [e[0] for e in entries]
    for name, intr, c2w in entries:
        assert poses[name][0] == intr
        np.testing.assert_allclose(poses[name][1], c2w, rtol=0, atol=1e-12)
    assert read_colmap_flags(model) == {"s/2.png": ("interpolated",)}
    with pytest.raises(WsclocError, match="whitespace"):
        write_colmap_text(tmp_path / "x", [("a b.png", a, np.eye(4))])
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(WsclocError, match=r"pose of s/0.png: rotation matrix is not orthonormal"):
        write_colmap_text(tmp_path / "y", [("s/0.png", a, bad)])


def test_colmap_bad_model_and_missing_images(tmp_path):
    model = tmp_path / "p" / "sparse" / "0"
    write_colmap_text(model, [("x.png", Intrinsics(8, 6, 5, 5, 3.5, 2.5), np.eye(4))])
    with pytest.raises(WsclocError, match=r"no images folder for the COLMAP model"):
        load_scene(tmp_path / "p")
    (tmp_path / "p" / "images").mkdir()
    with pytest.raises(WsclocError, match=r"image 'x.png' of the model is not at .*images/x.png"):
        load_scene(tmp_path / "p")
    text = (model / "images.txt").read_text().replace("\n1 1.0 ", "\n1 one ", 1)
    assert "one" in text
    (model / "images.txt").write_text(text)
    with pytest.raises(WsclocError, match=r"sparse/0/images.txt:5: 'one' is not a number"):
        load_scene(tmp_path / "p", "colmap")


# --------------------------------------------------------------------------- transforms.json


def test_transforms_nerfstudio_and_instant_ngp_keys(tmp_path):
    rng = np.random.default_rng(7)
    root = tmp_path / "ns"
    frames, cv = [], {}
    for i in range(4):
        _image(root / "images" / f"frame_{i:05d}.png", 16, 12)
        m = _random_c2w(rng)
        cv[f"images/frame_{i:05d}.png"] = m
        entry = {"file_path": f"./images/frame_{i:05d}.png", "transform_matrix": (m @ np.diag([1, -1, -1, 1])).tolist()}
        if i == 3:
            entry.update(fl_x=30.0, fl_y=31.0, cx=8.0, cy=6.0, w=32, h=24)  # per-frame, for a 2x larger image
        frames.append(entry)
    doc = {"camera_angle_x": 2 * math.atan(8 / 20.0), "frames": frames,
           "train_filenames": ["images/frame_00000.png", "images/frame_00001.png"],
           "val_filenames": ["images/frame_00002.png"], "test_filenames": ["images/frame_00003.png"]}
    (root / "transforms.json").write_text(json.dumps(doc))
    scene = load_scene(root)
    assert scene.source_format == "transforms"
    for f in scene.frames:
        assert f.gt_c2w is None
        np.testing.assert_allclose(f.input_c2w, cv[f.name], atol=1e-12)
    assert [f.split for f in scene.frames] == ["train", "train", "test", "test"]  # val counts as test
    f0 = scene.frames[0].intrinsics
    assert f0.fx == pytest.approx(20.0) and f0.fy == pytest.approx(20.0) and (f0.cx, f0.cy) == (7.5, 5.5)
    assert scene.frames[3].intrinsics == Intrinsics(32, 24, 30.0, 31.0, 7.5, 5.5).scaled(16, 12)
    assert load_scene(root / "transforms.json", poses_as="gt").frames[0].input_c2w is None
    # Bad inputs name the file and the frame.
    doc["train_filenames"] = ["images/frame_00000.png"]
    (root / "transforms.json").write_text(json.dumps(doc))
    with pytest.raises(WsclocError, match=r"frames\[1\] \(\./images/frame_00001.png\): listed in none"):
        load_scene(root)
    doc["train_filenames"].append("images/nope.png")
    doc["frames"][1]["transform_matrix"][0][0] = 3.0
    (root / "transforms.json").write_text(json.dumps(doc))
    with pytest.raises(WsclocError, match=r"transforms.json: frames\[1\] .*not orthonormal"):
        load_scene(root)
    doc["frames"][1]["file_path"] = "images/missing.png"
    (root / "transforms.json").write_text(json.dumps(doc))
    with pytest.raises(WsclocError, match=r"frames\[1\] \(images/missing.png\): image 'images/missing.png' not found"):
        load_scene(root)


def test_transforms_blender_split_files(tmp_path):
    root = tmp_path / "lego"
    for split in ("train", "val", "test"):
        _image(root / split / "r_0.png", 10, 10)
        doc = {"camera_angle_x": math.pi / 2, "frames": [{"file_path": f"./{split}/r_0", "transform_matrix": np.eye(4).tolist()}]}
        (root / f"transforms_{split}.json").write_text(json.dumps(doc))
    scene = load_scene(root)
    assert [(f.name, f.split) for f in scene.frames] == [("train/r_0.png", "train"), ("val/r_0.png", "test"), ("test/r_0.png", "test")]
    f = scene.frames[0]
    assert f.intrinsics.fx == pytest.approx(5.0) and f.intrinsics.cx == pytest.approx(4.5)
    np.testing.assert_allclose(f.input_c2w, np.diag([1.0, -1.0, -1.0, 1.0]), atol=0)


# --------------------------------------------------------------------------- folder


def test_folder_of_images(tmp_path):
    root = tmp_path / "video"
    for seq in ("a", "b"):
        for i in (10, 2, 1):
            _image(root / seq / f"frame{i}.jpg", 40, 30)
    _image(root / ".thumbs" / "x.png")
    assert detect_format(root) == "folder"
    scene = load_scene(root)
    assert [f.name for f in scene.sequences()["a"]] == ["a/frame1.jpg", "a/frame2.jpg", "a/frame10.jpg"]
    assert all(f.split == "train" and f.gt_c2w is None and f.input_c2w is None for f in scene.frames)
    f = scene.frames[0].intrinsics
    assert f.fx == pytest.approx(20 / math.tan(math.radians(30))) and (f.cx, f.cy) == (19.5, 14.5)
    assert load_scene(root, fov_deg=90).frames[0].intrinsics.fx == pytest.approx(20.0)
    given = Intrinsics(80, 60, 50.0, 50.0, 39.5, 29.5)
    assert load_scene(root, "folder", intrinsics=given).frames[0].intrinsics == given.scaled(40, 30)



def test_folder_takes_every_image_suffix_and_skips_other_files(tmp_path):
    from PIL import Image

    root = tmp_path / "shots"
    root.mkdir()
    for name in ("a.png", "b.JPG", "c.tif", "d.bmp", "e.webp"):
        Image.fromarray(np.full((12, 16, 3), 90, np.uint8)).save(root / name, format=None if name != "b.JPG" else "JPEG")
    (root / "notes.txt").write_text("not an image")
    (root / "poses.json").write_text("{}")
    (root / "depth.npy").write_bytes(b"\x93NUMPY")
    scene = load_scene(root, "folder")
    assert [f.name for f in scene.frames] == ["a.png", "b.JPG", "c.tif", "d.bmp", "e.webp"]
    assert {(f.intrinsics.width, f.intrinsics.height) for f in scene.frames} == {(16, 12)}


def _jpeg_with_exif(path: Path, w: int, h: int, **tags) -> Path:
    from PIL import Image

    exif = Image.Exif()
    sub = exif.get_ifd(0x8769)
    for tag, value in tags.items():
        sub[{"focal_35mm": 0xA405, "focal_mm": 0x920A, "plane_x_res": 0xA20E, "plane_unit": 0xA210,
             "exif_width": 0xA002}[tag]] = value
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.full((h, w, 3), 120, np.uint8)).save(path, format="JPEG", exif=exif)
    return path


def test_exif_focal_length_gives_the_intrinsics(tmp_path):
    from PIL.TiffImagePlugin import IFDRational

    from wscloc.formats.folder import exif_focal_px

    # 35 mm equivalent: f_px = f35 * image diagonal / full-frame diagonal (43.27 mm)
    a = _jpeg_with_exif(tmp_path / "shots" / "a.jpg", 40, 30, focal_35mm=26)
    fx, how = exif_focal_px(a)
    assert fx == pytest.approx(26 * 50 / math.hypot(36, 24)) and "35 mm" in how
    # focal length in mm times the focal plane resolution (pixels per cm here) of the width
    # the camera wrote (80 px), this copy being half that size
    b = _jpeg_with_exif(tmp_path / "other" / "b.jpg", 40, 30, focal_mm=IFDRational(4, 1), plane_x_res=IFDRational(500, 1),
                        plane_unit=3, exif_width=80)
    assert exif_focal_px(b)[0] == pytest.approx(4 * 50 / 2)
    assert exif_focal_px(_image(tmp_path / "plain.jpg", 40, 30)) is None
    scene = load_scene(tmp_path / "shots")
    assert scene.frames[0].intrinsics.fx == pytest.approx(fx) and scene.extra["intrinsics_guessed"] is False
    assert "EXIF" in scene.extra["intrinsics"]
    # explicit values win over EXIF; without either the 60 degree guess is marked as a guess
    assert load_scene(tmp_path / "shots", focal_px=33.0).frames[0].intrinsics.fx == 33.0
    assert load_scene(tmp_path / "shots", fov_deg=90).frames[0].intrinsics.fx == pytest.approx(20.0)
    plain = load_scene(tmp_path, "folder", fov_deg=None)
    assert plain.extra["intrinsics_guessed"] is True and "of 3 images" in plain.extra["intrinsics"]


def _write_video(path: Path, n: int, fps: float, w: int = 40, h: int = 30) -> Path:
    import cv2

    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    assert writer.isOpened(), "OpenCV cannot write mp4v here"
    for i in range(n):
        frame = np.zeros((h, w, 3), np.uint8)
        frame[:, : 1 + i % w] = 200  # a bar that grows frame by frame
        writer.write(frame)
    writer.release()
    return path


def test_video_frames_with_their_timestamps(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("WSCLOC_CACHE", str(tmp_path / "cache"))
    clip = _write_video(tmp_path / "walk.mp4", 23, 10.0)
    assert detect_format(clip) == "video"
    scene = load_scene(clip, fps=5)  # every 2nd of 23 frames at 10 fps
    assert [f.name for f in scene.frames] == [f"frame-{k:06d}.png" for k in range(0, 23, 2)]
    assert [f.time_index for f in scene.frames] == list(range(0, 23, 2))
    assert scene.extra["timestamps_s"] == pytest.approx([k / 10 for k in range(0, 23, 2)])
    assert {f.sequence for f in scene.frames} == {"walk"} and all(f.split == "train" for f in scene.frames)
    assert scene.frames[0].intrinsics.width == 40 and scene.extra["intrinsics_guessed"] is True
    from wscloc.io import read_image

    bar = [int((read_image(f.image_path)[15, :, 0] > 100).sum()) for f in scene.frames[:3]]
    assert bar == [1, 3, 5]  # the decoded frames are those frames, in order
    assert len(load_scene(clip).frames) == 23  # about 100 frames by default: all of a short clip
    assert len(load_scene(clip, num_frames=8).frames) == 8  # every 3rd: 0, 3, ..., 21
    assert len(load_scene(clip, max_frames=4).frames) == 4
    assert load_scene(clip, focal_px=30.0).frames[0].intrinsics.fx == 30.0
    assert main(["info", str(clip), "--fps", "5"]) == 0
    out = capsys.readouterr().out
    assert "format video, 12 frames" in out and "23 frames at 10 fps" in out
    (tmp_path / "broken.mp4").write_bytes(b"not a video")
    with pytest.raises(WsclocError, match="broken.mp4"):
        load_scene(tmp_path / "broken.mp4")


def test_hloc_files_round_trip_and_name_their_bad_lines(tmp_path):
    from wscloc.formats.hloc import format_hloc_line, read_hloc

    c2w = np.tile(np.eye(4), (3, 1, 1))
    c2w[:, :3, :3] = Rotation.random(3, random_state=5).as_matrix()
    c2w[:, :3, 3] = [[1.0, 2.0, 3.0], [-0.5, 0.0, 4.0], [0.0, 0.0, 0.0]]
    lines = [format_hloc_line(f"q/im#{k}.png", p) for k, p in enumerate(c2w)]
    path = tmp_path / "poses.txt"
    path.write_text("# a comment\n\n" + lines[0] + "  # trailing note\n" + "\n".join(lines[1:]) + "\n")
    names, back = read_hloc(path)
    assert names == ["q/im#0.png", "q/im#1.png", "q/im#2.png"]  # '#' inside a name is kept
    np.testing.assert_allclose(back, c2w, atol=1e-12)
    w2c = np.linalg.inv(c2w[0])
    parts = lines[0].split()
    np.testing.assert_allclose([float(v) for v in parts[5:]], w2c[:3, 3], atol=1e-12)  # world-to-camera
    assert float(parts[1]) >= 0
    doubled = tmp_path / "doubled.txt"
    q = [2 * float(v) for v in parts[1:5]]
    doubled.write_text(" ".join(["x", *map(str, q), *parts[5:]]) + "\n")
    with pytest.raises(WsclocError, match=r"doubled.txt:1: quaternion must be finite and of unit norm, got norm 2"):
        read_hloc(doubled)
    np.testing.assert_allclose(read_hloc(doubled, normalise=True)[1][0], c2w[0], atol=1e-12)
    (tmp_path / "zero.txt").write_text("x 0 0 0 0 1 2 3\n")
    with pytest.raises(WsclocError, match=r"zero.txt:1: quaternion must be finite and of non-zero norm"):
        read_hloc(tmp_path / "zero.txt", normalise=True)
    with pytest.raises(WsclocError, match=r"nowhere.txt: file not found"):
        read_hloc(tmp_path / "nowhere.txt")

# --------------------------------------------------------------------------- detection and the CLI


def test_unknown_format_lists_what_was_looked_for(tmp_path):
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(WsclocError, match=r"cannot tell the dataset format; looked for transforms.json.*cambridge.*7scenes.*colmap.*folder"):
        load_scene(tmp_path)
    with pytest.raises(WsclocError, match=r"unknown format 'kitti'; expected one of transforms, cambridge, 7scenes, colmap, folder"):
        load_scene(tmp_path, "kitti")
    with pytest.raises(WsclocError, match=r"nowhere: not found"):
        load_scene(tmp_path / "nowhere")


def test_cli_bad_input_returns_2_and_leaves_no_output(tmp_path, capsys):
    root = tmp_path / "s"
    _write_7scenes(root, {"seq-01": [np.eye(4)]})
    (root / "seq-01" / "frame-000000.pose.txt").write_text("1 0 0\n")
    assert main(["info", str(root)]) == 2
    err = capsys.readouterr().err
    assert "wscloc info: error:" in err and "frame-000000.pose.txt:1: expected 4 numbers" in err

    out = tmp_path / "out"
    assert main(["convert", str(root), str(out), "--to", "colmap"]) == 2
    assert "frame-000000.pose.txt:1" in capsys.readouterr().err
    _no_leftovers(tmp_path, {"s"})

    # A folder without poses cannot become a COLMAP model; nothing is left behind.
    _image(tmp_path / "imgs" / "a.png")
    assert main(["convert", str(tmp_path / "imgs"), str(out), "--to", "transforms"]) == 2
    assert "needs a pose for every frame" in capsys.readouterr().err
    _no_leftovers(tmp_path, {"s", "imgs"})

    # A copy that fails half-way (an image vanished after loading) leaves nothing either.
    np.savetxt(root / "seq-01" / "frame-000000.pose.txt", np.eye(4))
    scene = load_scene(root)
    (root / "seq-01" / "frame-000000.color.png").unlink()
    with pytest.raises(WsclocError, match="frame-000000.color.png: file not found"):
        write_scene(scene, out, "colmap")
    _no_leftovers(tmp_path, {"s", "imgs"})

    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert main(["convert", str(tmp_path / "imgs"), str(out), "--to", "colmap"]) == 2
    assert "already exists and is not empty" in capsys.readouterr().err
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
