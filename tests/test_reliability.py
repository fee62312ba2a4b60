"""Reliability: every bad input refused with its file, line and what was expected, exit status
2 and nothing written; hostile files refused before harm; one writer per run; divergence
stopped before it is saved.

Each dataset case goes through ``wscloc prepare DATA RUN`` (the command a user runs first) and
checks the message, the exit status, and that neither RUN nor any temporary or lock file was
left beside the dataset.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors import safe_open

import wscloc.pose.train as train_mod
from wscloc import lock
from wscloc.cli import main
from wscloc.errors import WsclocError
from wscloc.features import load_features
from wscloc.io import MAX_IMAGE_PIXELS, atomic_directory, atomic_write_json, image_size, read_image, write_image
from wscloc.nerf.checkpoint import checkpoint_path
from wscloc.nerf.config import make_config
from wscloc.pose import models
from wscloc.pose.config import PoseTrainConfig
from wscloc.stages.pose import main as pose_main

SMALL = dict(backbone="mobilenet_v3_small", hidden_dim=64, dropout=0.0)
REPO = Path(__file__).resolve().parents[1]


def _image(path: Path, w: int = 8, h: int = 6) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    write_image(path, np.full((h, w, 3), 90, dtype=np.uint8))
    return path


def _refused(capsys, argv: list[str], message: str, folder: Path, allowed: set[str]) -> str:
    """Run ``wscloc argv``: exit status 2, one error line matching ``message`` (a regex), no
    traceback, and ``folder`` holds only ``allowed`` afterwards."""
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith(f"wscloc {argv[0]}: error: "), err
    assert re.search(message, lines[0]), lines[0]
    assert {p.name for p in folder.iterdir()} == allowed
    return lines[0]


def _prepare_refused(capsys, tmp_path: Path, data: Path, message: str) -> str:
    before = {p.name for p in tmp_path.iterdir()}
    return _refused(capsys, ["prepare", str(data), str(tmp_path / "run")], message, tmp_path, before)


# -- 1. a frame listed in a split whose image is missing ------------------------------------------


def _seven_scenes(root: Path, frames: int = 3) -> Path:
    (root / "seq-01").mkdir(parents=True)
    (root / "TrainSplit.txt").write_text("sequence1\n")
    for k in range(frames):
        _image(root / "seq-01" / f"frame-{k:06d}.color.png", 64, 48)
        np.savetxt(root / "seq-01" / f"frame-{k:06d}.pose.txt", np.eye(4))
    return root


def _transforms(root: Path, file_paths: list[str]) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    frames = [{"file_path": p, "transform_matrix": np.eye(4).tolist()} for p in file_paths]
    (root / "transforms.json").write_text(json.dumps({"fl_x": 10.0, "w": 8, "h": 6, "frames": frames}))
    return root


def _cambridge(root: Path, names: list[str]) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    lines = [f"{n} 0 0 0 1 0 0 0" for n in names]
    (root / "dataset_train.txt").write_text("Cambridge\nImage X Y Z W P Q R\n\n" + "\n".join(lines) + "\n")
    (root / "reconstruction.nvm").write_text("NVM_V3\n\n1\nseq1/frame00001.jpg 10 1 0 0 0 0 0 0 0 0\n")
    return root


def test_missing_split_image_is_refused_naming_the_file_in_every_format(tmp_path, capsys):
    s7 = _seven_scenes(tmp_path / "s7")
    (s7 / "seq-01" / "frame-000001.color.png").unlink()
    _prepare_refused(capsys, tmp_path, s7, r"seq-01/frame-000001\.color\.png: image not found, but "
                                            r"frame-000001\.pose\.txt lists the frame \(1 frame of seq-01")

    tr = _transforms(tmp_path / "tr", ["images/a.png", "images/b.png"])
    _image(tr / "images" / "a.png")
    _prepare_refused(capsys, tmp_path, tr, r"transforms\.json: frames\[1\] \(images/b\.png\): image 'images/b\.png' "
                                            r"not found \(looked for .*tr/images/b\.png\)")

    cam = _cambridge(tmp_path / "cam", ["seq1/frame00001.png", "seq1/frame00002.png"])
    _image(cam / "seq1" / "frame00001.png")
    _prepare_refused(capsys, tmp_path, cam, r"dataset_train\.txt:5: image .*seq1/frame00002\.png not found")

    proj = _colmap_project(tmp_path / "colmap")
    (proj / "images" / "b.png").unlink()
    _prepare_refused(capsys, tmp_path, proj, r"sparse/0: image 'b\.png' of the model is not at .*images/b\.png")


# -- 2. and 3. malformed COLMAP text models, unsupported camera models ----------------------------

CAMERAS = "# CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n1 PINHOLE 8 6 5 5 4 3\n"
IMAGES = ("# IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n"
          "1 1 0 0 0 0 0 0 1 a.png\n1.0 2.0 1 3.0 4.0 -1\n"
          "2 1 0 0 0 0.1 0 0 1 b.png\n\n")
POINTS = "# POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[]\n1 0 0 1 128 128 128 0.5 1 0\n"


def _colmap_project(root: Path, cameras: str = CAMERAS, images: str = IMAGES, points: str | None = POINTS) -> Path:
    model = root / "sparse" / "0"
    model.mkdir(parents=True)
    (model / "cameras.txt").write_text(cameras)
    (model / "images.txt").write_text(images)
    if points is not None:
        (model / "points3D.txt").write_text(points)
    for name in ("a.png", "b.png"):
        _image(root / "images" / name)
    return root


def test_the_well_formed_colmap_project_of_these_tests_loads(tmp_path, capsys):
    assert main(["info", str(_colmap_project(tmp_path / "p"))]) == 0


def _sub(text: str, old: str, new: str) -> str:
    assert old in text, (old, text)
    return text.replace(old, new, 1)


MALFORMED_COLMAP = [
    # (file, old, new, expected message)
    ("images", "\n1 1 0", "\n1 one 0", r"images\.txt:2: 'one' is not a number"),
    ("images", "0 0 0 1 a.png", "0 0 x 1 a.png", r"images\.txt:2: 'x' is not a number"),
    ("images", "0 1 a.png", "0 77 a.png", r"images\.txt:2: image 'a\.png' uses CAMERA_ID 77, which .*cameras\.txt does not define"),
    ("images", "0 1 a.png", "0 a.png", r"images\.txt:2: expected 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME' \(10 fields.*got 9"),
    ("images", "1 a.png", "1 a b.png", r"images\.txt:2: expected .*NAME' \(10 fields, a NAME without spaces\), got 11"),
    ("images", "\n1 1 0", "\n1.5 1 0", r"images\.txt:2: IMAGE_ID and CAMERA_ID must be an integer, got '1\.5'"),
    ("images", "\n1 1 0 0 0", "\n1 0 0 0 0", r"images\.txt:2: image 1 has the zero quaternion"),
    ("images", "\n2 1 0", "\n1 1 0", r"images\.txt:4: image id 1 or name 'b\.png' appears twice"),
    ("images", "1.0 2.0 1 3.0 4.0 -1", "1.0 2.0 1 3.0", r"images\.txt:3: expected the 2-D points as triples 'X Y POINT3D_ID', got 4"),
    ("images", "1.0 2.0 1 3.0 4.0 -1", "1.0 nan 1", r"images\.txt:3: non-finite value 'nan'"),
    ("images", "1.0 2.0 1 3.0 4.0 -1", "1.0 2.0 one", r"images\.txt:3: POINT3D_ID must be an integer, got 'one'"),
    ("cameras", "PINHOLE 8 6", "PINHOLE 8 x", r"cameras\.txt:2: WIDTH and HEIGHT must be an integer, got 'x'"),
    ("cameras", "8 6 5 5 4 3", "8 6 5 5 4", r"cameras\.txt:2: camera model PINHOLE takes 4 parameters, got 3"),
    ("cameras", "5 5 4 3", "5 five 4 3", r"cameras\.txt:2: 'five' is not a number"),
    ("cameras", "5 5 4 3", "5 inf 4 3", r"cameras\.txt:2: non-finite value 'inf'"),
    ("cameras", "1 PINHOLE 8 6 5 5 4 3", "1 PINHOLE 8", r"cameras\.txt:2: expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS\.\.\.', got 3"),
    ("cameras", "1 PINHOLE 8 6 5 5 4 3\n", "1 PINHOLE 8 6 5 5 4 3\n1 PINHOLE 8 6 5 5 4 3\n", r"cameras\.txt:3: camera 1 is defined twice"),
    ("cameras", "PINHOLE 8 6", "PINHOLE 0 6", r"cameras\.txt:2: camera 1 is 0x6 pixels"),
    ("cameras", "\n1 PINHOLE", "\nc1 PINHOLE", r"cameras\.txt:2: CAMERA_ID must be an integer, got 'c1'"),
    ("points3D", "\n1 0 0 1", "\n1 zero 0 1", r"points3D\.txt:2: 'zero' is not a number"),
    ("points3D", "128 128 128 0.5 1 0", "128 128 0.5", r"points3D\.txt:2: expected 'POINT3D_ID X Y Z R G B ERROR'.*got 7"),
    ("points3D", "0.5 1 0", "0.5 1 0 2", r"points3D\.txt:2: expected .*\(IMAGE_ID POINT2D_IDX\) pairs, got 11"),
    ("points3D", "0.5 1 0", "0.5 5 0", r"points3D\.txt:2: the track names image 5, which .*images\.txt does not define"),
    ("points3D", "0.5 1 0", "0.5 2 0", r"points3D\.txt:2: the track names 2-D point 0 of image 2, which has 0 2-D points"),
    ("points3D", "128 128 128", "128 300 128", r"points3D\.txt:2: colour 128 300 128 is outside 0-255"),
]


@pytest.mark.parametrize("file,old,new,message", MALFORMED_COLMAP, ids=[m[3][:40] for m in MALFORMED_COLMAP])
def test_malformed_colmap_text_is_refused_with_file_line_and_expectation(tmp_path, capsys, file, old, new, message):
    texts = {"cameras": CAMERAS, "images": IMAGES, "points3D": POINTS}
    texts[file] = _sub(texts[file], old, new)
    proj = _colmap_project(tmp_path / "p", texts["cameras"], texts["images"], texts["points3D"])
    _prepare_refused(capsys, tmp_path, proj, r"p/sparse/0/" + message)


def test_colmap_text_model_without_points3d_is_named(tmp_path, capsys):
    proj = _colmap_project(tmp_path / "p", points=None)
    _prepare_refused(capsys, tmp_path, proj, r"sparse/0/points3D\.txt: missing; a COLMAP text model needs cameras\.txt, "
                                             r"images\.txt and points3D\.txt")


@pytest.mark.parametrize("line,kind", [
    ("1 OPENCV_FISHEYE 8 6 5 5 4 3 0 0 0 0", "a COLMAP camera model wscloc does not read"),
    ("1 FOOBAR 8 6 5 5 4 3", "not a COLMAP camera model"),
    ("1 pinhole 8 6 5 5 4 3", "not a COLMAP camera model"),
])
def test_unsupported_camera_model_is_named_with_the_supported_list(tmp_path, capsys, line, kind):
    proj = _colmap_project(tmp_path / "p", cameras=line + "\n")
    model = line.split()[1]
    _prepare_refused(capsys, tmp_path, proj, rf"cameras\.txt:1: camera 1 has model {model} \({kind}\); supported: "
                                             r"SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV, FULL_OPENCV "
                                             r"with k4 = k5 = k6 = 0")


def test_full_opencv_with_fisheye_terms_is_named_with_the_supported_list(tmp_path, capsys):
    proj = _colmap_project(tmp_path / "p", cameras="1 FULL_OPENCV 8 6 5 5 4 3 0.1 0 0 0 0 0.2 0 0\n")
    _prepare_refused(capsys, tmp_path, proj, r"camera 1 has model FULL_OPENCV with params .*; supported: SIMPLE_PINHOLE")


# -- 4. OS errors on input and output: one line with the path --------------------------------------


def test_output_under_a_file_is_one_line_naming_the_path(tmp_path, capsys):
    data = _seven_scenes(tmp_path / "s7", frames=2)
    (tmp_path / "afile").write_text("x")
    _refused(capsys, ["prepare", str(data), str(tmp_path / "afile" / "run")], r"afile", tmp_path, {"s7", "afile"})


def test_unwritable_output_folder_is_one_line_naming_the_path(tmp_path, capsys, monkeypatch):
    """The atomic write's temporary file is where a read-only folder fails first.  Root ignores
    permission bits, so the refusal is raised where the system would raise it."""
    data = _seven_scenes(tmp_path / "s7", frames=2)
    out = tmp_path / "out"
    out.mkdir()
    if os.geteuid() != 0:
        out.chmod(0o555)
    else:
        def refuse(*args, dir=None, **kwargs):
            raise PermissionError(13, "Permission denied", os.path.join(str(dir), ".tmpXYZ"))

        monkeypatch.setattr("tempfile.mkdtemp", refuse)
        monkeypatch.setattr("tempfile.mkstemp", refuse)
    try:
        line = _refused(capsys, ["convert", str(data), str(out / "c"), "--to", "colmap"],
                        r"out/c: cannot (write in|create).*Permission denied", out, set())
        assert ".tmp" not in line  # the user's path, not the temporary name
    finally:
        out.chmod(0o755)


def test_input_that_is_a_folder_instead_of_a_file_is_one_line(tmp_path, capsys):
    data = tmp_path / "tr"
    (data / "transforms.json").mkdir(parents=True)
    for argv in (["prepare", str(data), str(tmp_path / "run"), "--format", "transforms"],
                 ["info", str(data), "--format", "transforms"]):
        _refused(capsys, argv, r"tr/transforms\.json: Is a directory$", tmp_path, {"tr"})


def test_an_os_error_inside_any_command_is_one_line_with_its_path(tmp_path, capsys, monkeypatch):
    data = _seven_scenes(tmp_path / "s7", frames=2)

    def disk_full(*args, **kwargs):
        raise OSError(28, "No space left on device", str(tmp_path / "run" / "prepare" / "frames.json"))

    monkeypatch.setattr("wscloc.stages.prepare.atomic_write_json", disk_full)
    _refused(capsys, ["prepare", str(data), str(tmp_path / "run"), "--quiet"],
             r"run/prepare/frames\.json: No space left on device", tmp_path, {"s7"})


# -- 5. wscloc pose checks its preconditions before creating RUN/pose ------------------------------


def _pose_refused(capsys, run, extra: list[str], message: str) -> None:
    before = sorted(str(p.relative_to(run.path)) for p in run.path.rglob("*"))
    capsys.readouterr()
    assert main(["pose", str(run.path), "--quiet", "--backbone", "mobilenet_v3_small", "--width", "24",
                 "--steps", "2", *extra]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and message in err, err
    assert not run.stage_dir("pose").exists()
    assert sorted(str(p.relative_to(run.path)) for p in run.path.rglob("*")) == before


def _write_nerf_config(run) -> None:
    run.nerf_dir.mkdir(parents=True)
    atomic_write_json(run.nerf_config_json, make_config("tiny").to_dict())


def test_pose_refuses_before_creating_anything(tiny_room, tmp_path, capsys):
    run, _ = tiny_room.make_run(tmp_path / "run", n=4, labels=("initial",))
    _pose_refused(capsys, run, ["--labels", "refined"], "no refined labels")  # labels absent
    _pose_refused(capsys, run, ["--labels", "initial"], "no trained radiance field")  # no RUN/nerf
    _write_nerf_config(run)
    _pose_refused(capsys, run, ["--labels", "initial"], "no checkpoint")  # RUN/nerf without checkpoint
    ckpt = checkpoint_path(run.nerf_dir, 10)
    ckpt.parent.mkdir(parents=True)
    ckpt.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00not a safetensors file")
    _pose_refused(capsys, run, ["--labels", "initial"], "corrupt or unreadable checkpoint")
    # the baseline needs neither: it trains, and only then is RUN/pose created
    assert main(["pose", str(run.path), "--quiet", "--backbone", "mobilenet_v3_small", "--width", "24", "--steps", "1",
                 "--labels", "initial", "--no-rvs", "--no-if", "--val-fraction", "0"]) == 0
    assert (run.stage_dir("pose") / "model.json").is_file()


# -- hostile files ---------------------------------------------------------------------------------


def _png_header(path: Path, width: int, height: int) -> Path:
    """A PNG whose header claims width x height pixels, with almost no pixel data."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\x00" * 16))
                     + chunk(b"IEND", b""))
    return path


@pytest.mark.parametrize("width,height,message", [
    (100000, 100000, "header claims more than"),
    (10000, MAX_IMAGE_PIXELS // 10000 + 1, "more than the"),
])
def test_image_decoding_is_bounded_by_the_header(tmp_path, capsys, width, height, message):
    big = _png_header(tmp_path / "imgs" / "big.png", width, height)
    _image(tmp_path / "imgs" / "small.png")
    for read in (read_image, image_size):
        with pytest.raises(WsclocError, match=rf"big\.png: image .*{message}"):
            read(big)
    _prepare_refused(capsys, tmp_path, tmp_path / "imgs", rf"big\.png: image.*{message}")


def test_truncated_image_is_named(tmp_path):
    path = _image(tmp_path / "a.png", 64, 48)
    path.write_bytes(path.read_bytes()[:60])
    with pytest.raises(WsclocError, match=r"a\.png: cannot read image"):
        read_image(path)


@pytest.mark.parametrize("file_path", ["../../etc/passwd", "/etc/passwd", "images/../../outside.png", "..\\..\\x.png"])
def test_transforms_paths_cannot_leave_the_dataset(tmp_path, capsys, file_path):
    _image(tmp_path / "outside.png")
    data = _transforms(tmp_path / "ds" / "tr", [file_path])
    msg = _prepare_refused(capsys, tmp_path, data, r"frames\[0\] .*: path .* leaves the dataset folder .*tr")
    assert "without '..'" in msg


def test_cambridge_and_colmap_paths_cannot_leave_the_dataset(tmp_path, capsys):
    _image(tmp_path / "x.png")
    cam = _cambridge(tmp_path / "cam", ["../x.png"])
    _prepare_refused(capsys, tmp_path, cam, r"dataset_train\.txt:4: path '\.\./x\.png' leaves the dataset folder")
    proj = _colmap_project(tmp_path / "p", images=_sub(IMAGES, "1 b.png", "1 ../../x.png"))
    _prepare_refused(capsys, tmp_path, proj, r"image '\.\./\.\./x\.png': path '\.\./\.\./x\.png' leaves the dataset")


class _RunsCode:
    """Unpickling this writes a marker file: what a hostile checkpoint would do."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.write_text, (self.marker, "code ran"))


def _pickle_bomb(path: Path, marker: Path) -> Path:
    torch.save({"optimizer": _RunsCode(marker), "weight": torch.zeros(2)}, path)
    return path


def test_pickle_bearing_weights_and_checkpoints_are_refused_without_running_them(tiny_room, tmp_path):
    marker = tmp_path / "marker.txt"
    with pytest.raises(WsclocError, match=r"evil\.pth: cannot read weights \(UnpicklingError"):
        models.load_state_dict_file(_pickle_bomb(tmp_path / "evil.pth", marker))
    assert not marker.exists()

    # an interrupted pose training whose optimiser state was replaced by a pickle that runs code
    run, _ = tiny_room.make_run(tmp_path / "run", n=4, labels=("initial",))
    cfg = PoseTrainConfig(labels="initial", rvs=False, interframe=False, input_width=24, steps=4, checkpoint_every=2,
                          val_fraction=0.0, **SMALL)
    real_save = train_mod.save_model

    def save_then_stop(*args, **kwargs):  # checkpoint.json is the checkpoint's last write
        real_save(*args, **kwargs)
        if kwargs.get("stem") == "checkpoint":
            raise KeyboardInterrupt

    train_mod.save_model = save_then_stop
    try:
        with pytest.raises(KeyboardInterrupt):
            pose_main(cfg, run, progress=False, log=lambda m: None)
    finally:
        train_mod.save_model = real_save
    state = run.stage_dir("pose") / "checkpoint_state.pt"
    _pickle_bomb(state, marker)
    with pytest.raises(WsclocError, match=r"checkpoint_state\.pt: cannot resume from it \(UnpicklingError.*--overwrite"):
        pose_main(cfg, run, progress=False, log=lambda m: None)
    assert not marker.exists()


def test_npz_with_object_arrays_is_refused(tiny_room, tmp_path, capsys):
    run, _ = tiny_room.make_run(tmp_path / "run", n=3, labels=("initial",))
    marker = tmp_path / "marker.txt"
    np.savez(run.features_npz, names=np.array([_RunsCode(marker)], dtype=object))
    with pytest.raises(WsclocError, match=r"features\.npz: cannot read \(Object arrays cannot be loaded"):
        load_features(run)
    assert not marker.exists()


def test_json_configs_are_data(tmp_path, capsys):
    """A config is parsed as JSON, never evaluated: Python in it is a JSON error naming the line."""
    data = _seven_scenes(tmp_path / "s7", frames=2)
    (data / "intrinsics.json").write_text('{\n"width": __import__("os").system("touch pwned")}\n')
    _prepare_refused(capsys, tmp_path, data, r"intrinsics\.json:2: invalid JSON")
    assert not (tmp_path / "pwned").exists() and not Path("pwned").exists()


def test_a_folder_another_process_created_meanwhile_is_not_replaced(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(WsclocError, match=r"out: was created by another process while this one was writing it"):
        with atomic_directory(out) as tmp:
            (tmp / "mine.txt").write_text("mine")
            out.mkdir()
            (out / "theirs.txt").write_text("theirs")
    assert [p.name for p in out.iterdir()] == ["theirs.txt"] and [p.name for p in tmp_path.iterdir()] == ["out"]


# -- one writer per run ----------------------------------------------------------------------------


def _holder(path: Path, pid: int, host: str | None = None, command: str = "nerf") -> None:
    path.write_text(json.dumps({"pid": pid, "host": host or socket.gethostname(), "command": command,
                                "started": 1.0e9}))


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_a_second_writer_is_refused_and_readers_are_not(tiny_room, tmp_path, capsys):
    run, _ = tiny_room.make_run(tmp_path / "run", n=4, labels=("initial",))
    held = lock.lock_path(run.path)
    _holder(held, os.getppid())  # a live process: pytest's parent
    before = sorted(p.name for p in tmp_path.iterdir())
    for argv in (["label", str(run.path)], ["pose", str(run.path), "--no-rvs", "--no-if"], ["nerf", str(run.path)],
                 ["run", "builtin", str(run.path)], ["prepare", str(tmp_path), str(run.path), "--overwrite"]):
        capsys.readouterr()
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert (f"another wscloc command is writing this run: `wscloc nerf` (pid {os.getppid()} on "
                f"{socket.gethostname()}" in err), err
        assert f"If it is not running, delete {held}" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == before and not run.stage_dir("pose").exists()
    assert held.is_file()  # the holder's lock stays
    # readers go on beside the writer (here they fail for their own reasons, not for the lock)
    for argv in (["eval", str(run.path)], ["localize", str(run.path), str(run.images_dir), "--out",
                                           str(tmp_path / "q.txt")], ["render", str(run.path)]):
        capsys.readouterr()
        main(argv)
        assert "another wscloc command" not in capsys.readouterr().err


def test_a_dead_writers_lock_is_taken_over_with_a_note(tiny_room, tmp_path, capsys):
    run, _ = tiny_room.make_run(tmp_path / "run", n=4, labels=("initial",))
    held = lock.lock_path(run.path)
    dead = _dead_pid()
    _holder(held, dead, command="label")
    capsys.readouterr()
    assert main(["pose", str(run.path), "--quiet", "--backbone", "mobilenet_v3_small", "--width", "24", "--steps", "1",
                 "--labels", "initial", "--no-rvs", "--no-if", "--val-fraction", "0"]) == 0
    err = capsys.readouterr().err
    assert f"note: took over the lock of {run.path} left by `wscloc label` (pid {dead} on" in err
    assert "which is no longer running" in err
    assert not held.exists()  # released at the end


def test_locks_of_other_hosts_and_unreadable_locks_are_refused(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    held = lock.lock_path(run)
    _holder(held, _dead_pid(), host="elsewhere")
    with pytest.raises(WsclocError, match=r"on elsewhere, since .*If it is not running, delete"):
        lock.acquire(run, "label")
    held.write_text("{not json")
    with pytest.raises(WsclocError, match=r"unreadable lock file of .*delete the file"):
        lock.acquire(run, "label")
    held.unlink()
    with lock.run_lock(run, "label") as path:
        assert json.loads(path.read_text())["pid"] == os.getpid()
    assert not held.exists() and [p.name for p in tmp_path.iterdir()] == ["run"]


_RACER = """
import sys, time
from pathlib import Path
from wscloc import lock
from wscloc.errors import WsclocError
run, out, go, done = map(Path, sys.argv[1:5])
while not go.exists():
    time.sleep(0.001)
try:
    lock.acquire(run, "label")
    out.write_text("won")
except WsclocError:
    out.write_text("refused")
while not done.exists():
    time.sleep(0.01)
"""


def test_of_writers_started_together_exactly_one_gets_the_lock(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    go, done = tmp_path / "go", tmp_path / "done"
    outs = [tmp_path / f"racer{k}.txt" for k in range(4)]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    procs = [subprocess.Popen([sys.executable, "-c", _RACER, str(run), str(o), str(go), str(done)], env=env)
             for o in outs]
    try:
        go.write_text("")
        for p, o in zip(procs, outs):
            while not o.exists() and p.poll() is None:
                pass
        assert sorted(o.read_text() for o in outs) == ["refused", "refused", "refused", "won"]
    finally:
        done.write_text("")
        for p in procs:
            p.wait(timeout=60)


# -- divergence ------------------------------------------------------------------------------------


@pytest.mark.parametrize("where_nan", ["loss", "gradient"])
def test_a_nan_stops_pose_training_naming_the_last_good_checkpoint(tiny_room, tmp_path, monkeypatch, where_nan):
    run, _ = tiny_room.make_run(tmp_path / "run", n=4, labels=("initial",))
    cfg = PoseTrainConfig(labels="initial", rvs=False, interframe=False, input_width=24, steps=8, checkpoint_every=2,
                          val_fraction=0.0, **SMALL)
    real_loss = models.PoseRegressor.loss
    calls = []

    def poisoned(self, raw, target, positioned=None):
        calls.append(1)
        loss = real_loss(self, raw, target, positioned)
        if len(calls) != 4:  # the 4th step (step 3) comes after the checkpoint of step 2
            return loss
        if where_nan == "loss":
            return loss * float("nan")
        # a finite loss whose gradient is not: d sqrt(|x|) / dx at x = 0
        return loss + torch.sqrt((raw[:1, :1] - raw[:1, :1].detach()).abs().sum())

    monkeypatch.setattr(models.PoseRegressor, "loss", poisoned)
    out = run.stage_dir("pose")
    with pytest.raises(WsclocError) as err:
        pose_main(cfg, run, progress=False, log=lambda m: None)
    what = "the loss became nan" if where_nan == "loss" else "the gradient norm became"
    assert f"pose training diverged: {what}" in str(err.value) and "at step 3" in str(err.value)
    assert f"the last good checkpoint is {out / 'checkpoint.safetensors'} (step 2)" in str(err.value)
    assert not (out / "model.json").exists()
    weights, _ = models.load_model(out, stem="checkpoint")
    assert all(torch.isfinite(v).all() for v in weights.state_dict().values())


def test_the_next_writer_removes_what_a_killed_one_left_and_spares_a_live_ones(tmp_path):
    run = tmp_path / "run"
    (run / "labels").mkdir(parents=True)
    dead, live = _dead_pid(), os.getppid()
    leftovers = [tmp_path / f".run.{dead}.abcd_123.tmp", run / "labels" / f".initial.{dead}.x1y2z3ab.tmp",
                 run / "labels" / f".initial.old-{dead}", run / f".run.json.{dead}.qwertyui.tmp"]
    kept = [run / "labels" / f".initial.{live}.abcdefgh.tmp", run / "labels" / "initial", run / ".hidden.tmp"]
    for p in leftovers[:3] + kept[:2]:
        p.mkdir()
        (p / "inside.txt").write_text("x")
    leftovers[3].write_text("{")
    kept[2].write_text("mine")
    notes = []
    with lock.run_lock(run, "label", note=notes.append):
        assert not any(p.exists() for p in leftovers) and all(p.exists() for p in kept)
    assert len(notes) == 1 and notes[0].startswith(f"removed 4 partial file(s) an interrupted command left in {run}")


# -- crash and resume: SIGKILL at seeded moments, rerun, compare with an uninterrupted run ---------

# Stage outputs are bit-exact run to run (COLMAP and torch on one thread) except what they
# measure of the machine (durations, peak memory, TensorBoard's time-stamped event logs) and
# the record that a run was resumed.
_RECORD_KEYS = {"seconds", "train_seconds", "peak_memory_mb", "resumed"}
_EVENT_LOG_FOLDERS = {"tb", "tensorboard"}


def _without_records(obj):
    if isinstance(obj, dict):
        return {k: _without_records(v) for k, v in obj.items() if k not in _RECORD_KEYS}
    if isinstance(obj, list):
        return [_without_records(v) for v in obj]
    return obj


def _safetensors(path: Path) -> tuple[dict, dict]:
    """(metadata, tensors as bytes): the header's key order is not part of the content."""
    with safe_open(str(path), framework="pt") as f:
        return dict(f.metadata() or {}), {k: f.get_tensor(k).numpy().tobytes() for k in f.keys()}


def _contents(run: Path) -> dict[str, object]:
    out = {}
    for p in sorted(run.rglob("*")):
        rel = p.relative_to(run)
        if not p.is_file() or _EVENT_LOG_FOLDERS & set(rel.parts):
            continue
        if p.suffix == ".json":
            out[str(rel)] = _without_records(json.loads(p.read_text()))
        elif p.suffix == ".safetensors":
            out[str(rel)] = _safetensors(p)
        else:
            out[str(rel)] = p.read_bytes()
    return out


def _wscloc(argv: list[str]) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.Popen([sys.executable, "-m", "wscloc.cli", *argv], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)


def _partial_files(folder: Path) -> list[Path]:
    return [p for p in folder.rglob("*") if p.name.endswith((".tmp", ".wscloc-lock")) or ".old-" in p.name]


def _writing_window(p: subprocess.Popen, started) -> float | None:
    """Wait for ``p`` to end, polling; how long ``started()`` held (None: never)."""
    first = last = None
    while p.poll() is None:
        if started():
            last = time.monotonic()
            first = first or last
        time.sleep(0.005)
    return None if first is None else last - first


def _kill_and_resume(tmp_path: Path, make_run, argv, started, finished, seed: int, kills: int = 2) -> None:
    """Run ``argv`` on a run ``make_run(folder)`` builds, uninterrupted; then ``kills`` times:
    on a fresh run, wait until ``started(run)`` (the stage is writing: a temporary or a
    checkpoint exists), SIGKILL it at a seeded moment of the window in which the uninterrupted
    run was writing, rerun it unless ``finished(run)``, and compare."""
    ref = make_run(tmp_path / "ref")
    p = _wscloc(argv(ref))
    window = _writing_window(p, lambda: started(ref))
    assert p.returncode == 0, p.communicate()[1]
    assert window is not None, "the uninterrupted run never showed that it was writing"
    expected = _contents(ref)
    rng = np.random.default_rng(seed)
    for k in range(kills):
        run = make_run(tmp_path / f"killed{k}")
        p = _wscloc(argv(run))
        while p.poll() is None and not started(run):
            time.sleep(0.005)
        try:
            # early in the window: the killed run may go faster than the uninterrupted one
            p.wait(timeout=rng.uniform(0.05, 0.6) * window)
        except subprocess.TimeoutExpired:
            p.kill()  # SIGKILL: no handler runs, nothing is cleaned up
        p.communicate(timeout=60)
        if not finished(run):
            p = _wscloc(argv(run))
            _, err = p.communicate(timeout=300)
            assert p.returncode == 0, err
        assert _partial_files(run.parent) == []
        assert _contents(run) == expected


def _temporary_in(folder: Path, name: str) -> bool:
    return folder.is_dir() and any(p.name.startswith(f".{name}.") and p.name.endswith(".tmp") for p in folder.iterdir())


@pytest.mark.fault_injection
def test_prepare_killed_at_random_moments_resumes_to_the_same_run(tiny_run, tmp_path):
    data = tiny_run.parent / "data"

    def make_run(folder: Path) -> Path:
        folder.mkdir()
        return folder / "run"

    def finished(run: Path) -> bool:
        return (run / "prepare" / "frames.json").is_file()

    _kill_and_resume(tmp_path, make_run, lambda run: ["prepare", str(data), str(run), "--pairs", "adjacent", "--quiet"],
                     lambda run: _temporary_in(run.parent, "run"), finished, seed=1)


@pytest.mark.fault_injection
def test_label_killed_at_a_random_moment_resumes_to_the_same_labels(tiny_run, tmp_path):
    """COLMAP on one thread is deterministic, so the labels are compared bit for bit."""
    def make_run(folder: Path) -> Path:
        folder.mkdir()
        shutil.copytree(tiny_run, folder / "run")
        return folder / "run"

    def finished(run: Path) -> bool:
        return (run / "labels" / "initial" / "labels.json").is_file()

    _kill_and_resume(tmp_path, make_run, lambda run: ["label", str(run), "--threads", "1", "--quiet"],
                     lambda run: _temporary_in(run / "labels", "initial"), finished, seed=2, kills=1)


def _room_run(tiny_room, labels: tuple[str, ...]):
    def make_run(folder: Path) -> Path:
        folder.mkdir()
        return tiny_room.make_run(folder / "run", n=6, labels=labels)[0].path

    return make_run


@pytest.mark.fault_injection
def test_nerf_killed_at_a_random_moment_resumes_to_the_same_field_and_labels(tiny_room, tmp_path):
    _kill_and_resume(tmp_path, _room_run(tiny_room, ("initial",)),
                     lambda run: ["nerf", str(run), "--preset", "tiny", "--steps", "30", "--threads", "1", "--quiet",
                                  "--set", "checkpoint_every=5"],
                     lambda run: any((run / "nerf" / "checkpoints").glob("step_*.safetensors")),
                     lambda run: (run / "labels" / "refined" / "labels.json").is_file(), seed=3, kills=1)


@pytest.mark.fault_injection
def test_pose_killed_at_a_random_moment_resumes_to_the_same_model(tiny_room, tmp_path):
    _kill_and_resume(tmp_path, _room_run(tiny_room, ("initial",)),
                     lambda run: ["pose", str(run), "--quiet", "--backbone", "mobilenet_v3_small", "--width", "24",
                                  "--steps", "40", "--labels", "initial", "--no-rvs", "--no-if", "--threads", "1",
                                  "--set", "checkpoint_every=5", "--set", "hidden_dim=64"],
                     lambda run: (run / "pose" / "checkpoint.json").is_file(),
                     lambda run: (run / "pose" / "model.json").is_file(), seed=5, kills=1)
