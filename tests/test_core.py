"""Shared building blocks: atomic I/O, intrinsics, the scene model, the run directory, the CLI."""

import json
import sys

import numpy as np
import pytest

from wscloc.cli import main
from wscloc.errors import WsclocError
from wscloc.geometry.camera import Intrinsics, pixel_to_ray, project
from wscloc.io import atomic_directory, atomic_write_text, read_image, write_image
from wscloc.run_dir import RUN_FORMAT_VERSION, RunDir
from wscloc.scene import Frame, Scene, subsample


def test_atomic_directory_replaces_only_on_success(tmp_path):
    out = tmp_path / "out"
    with atomic_directory(out) as tmp:
        (tmp / "a.txt").write_text("first")
    assert (out / "a.txt").read_text() == "first"
    with pytest.raises(RuntimeError):
        with atomic_directory(out, overwrite=True) as tmp:
            (tmp / "a.txt").write_text("second")
            raise RuntimeError("interrupted")
    assert (out / "a.txt").read_text() == "first"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no temporary left behind
    with pytest.raises(WsclocError, match="already exists"):
        with atomic_directory(out):
            pass


def test_atomic_write_leaves_no_temporary(tmp_path):
    atomic_write_text(tmp_path / "f.txt", "x")
    assert [p.name for p in tmp_path.iterdir()] == ["f.txt"]


def test_read_image_errors_name_the_file(tmp_path):
    with pytest.raises(WsclocError, match="missing.png: image not found"):
        read_image(tmp_path / "missing.png")
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not a png")
    with pytest.raises(WsclocError, match="bad.png: cannot read image"):
        read_image(bad)
    img = (np.arange(4 * 5 * 3) % 256).astype(np.uint8).reshape(4, 5, 3)
    write_image(tmp_path / "ok.png", img)
    np.testing.assert_array_equal(read_image(tmp_path / "ok.png"), img)


def test_project_inverts_pixel_to_ray():
    K = Intrinsics(64, 48, 50.0, 52.0, 31.5, 23.5).K
    rng = np.random.default_rng(0)
    from scipy.spatial.transform import Rotation

    c2w = np.eye(4)
    c2w[:3, :3] = Rotation.random(random_state=1).as_matrix()
    c2w[:3, 3] = [0.3, -1.0, 2.0]
    uv = rng.uniform(0, 48, size=(20, 2))
    depth = rng.uniform(0.5, 5.0, size=20)
    o, d = pixel_to_ray(uv, K, c2w)
    uv2, z = project(o + depth[:, None] * d, K, c2w)
    np.testing.assert_allclose(uv2, uv, atol=1e-9)
    np.testing.assert_allclose(z, depth, atol=1e-9)


def test_intrinsics_scaled_keeps_pixel_centre_convention():
    intr = Intrinsics(640, 480, 585.0, 585.0, 319.5, 239.5)
    s = intr.scaled(160, 120)
    assert (s.fx, s.fy) == (146.25, 146.25)
    # The image centre stays the image centre.
    assert (s.cx, s.cy) == (79.5, 59.5)
    assert Intrinsics.from_dict(s.to_dict()) == s
    with pytest.raises(ValueError):
        Intrinsics(10, 10, -1.0, 1.0, 5.0, 5.0)


def _scene(n_train_seq=2, n=10):
    intr = Intrinsics(8, 6, 5.0, 5.0, 3.5, 2.5)
    frames = []
    for s in range(n_train_seq + 1):
        split = "test" if s == n_train_seq else "train"
        for i in range(n):
            frames.append(Frame(f"seq{s}/f{i:03d}.png", None, f"seq{s}", i, intr, split))
    return Scene(frames)


def test_subsample_keeps_every_kth_training_frame_and_all_test_frames():
    sc = subsample(_scene(), 5)
    kept = {(f.sequence, f.time_index) for f in sc.train}
    assert kept == {("seq0", 0), ("seq0", 5), ("seq1", 0), ("seq1", 5)}
    assert len(sc.test) == 10
    assert len(subsample(_scene(), 1).train) == 20
    with pytest.raises(WsclocError, match="larger than the longest"):
        subsample(_scene(), 11)
    with pytest.raises(WsclocError, match="positive integer"):
        subsample(_scene(), 0)


def test_scene_rejects_duplicate_names():
    intr = Intrinsics(8, 6, 5.0, 5.0, 3.5, 2.5)
    with pytest.raises(WsclocError, match="two frames named"):
        Scene([Frame("a", None, "s", 0, intr), Frame("a", None, "s", 1, intr)])


def test_run_dir_refuses_missing_foreign_and_other_version(tmp_path):
    with pytest.raises(WsclocError, match="run directory not found"):
        RunDir(tmp_path / "nope").check()
    with pytest.raises(WsclocError, match="not a wscloc run directory"):
        RunDir(tmp_path).check()
    RunDir.write_run_json(tmp_path, "data")
    assert RunDir(tmp_path).check()["format_version"] == RUN_FORMAT_VERSION
    (tmp_path / "run.json").write_text(json.dumps({"format_version": RUN_FORMAT_VERSION + 1}))
    with pytest.raises(WsclocError, match="run format version"):
        RunDir(tmp_path).check()


def test_cli_help_and_version(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert "wscloc" in capsys.readouterr().out


def test_outputs_get_umask_permissions_not_owner_only(tmp_path):
    import os
    import stat

    mask = os.umask(0o022)
    os.umask(mask)
    atomic_write_text(tmp_path / "f.txt", "x")
    with atomic_directory(tmp_path / "d") as tmp:
        pass
    assert stat.S_IMODE((tmp_path / "f.txt").stat().st_mode) == 0o666 & ~mask
    assert stat.S_IMODE((tmp_path / "d").stat().st_mode) == 0o777 & ~mask


def test_cli_imports_only_the_command_it_runs():
    """`wscloc --help` and the commands that need no torch do not import it; `wscloc nerf`
    does (its stage imports its trainer like any module)."""
    import subprocess
    import sys

    def imports_torch(argv: list[str]) -> bool:
        code = f"import sys, wscloc.cli; wscloc.cli.build_parser({argv!r}); print('torch' in sys.modules)"
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
        return out.strip() == "True"

    for argv in (["--help"], ["prepare", "--help"], ["label", "--help"], ["synth", "--help"], ["info", "x"]):
        assert not imports_torch(argv), argv
    assert imports_torch(["nerf", "--help"])


def test_pycolmap_import_keeps_sigterm_and_wscloc_turns_it_into_an_interrupt(tmp_path):
    """pycolmap's import installs glog's SIGTERM handler (a stack dump, then a hang);
    wscloc's import keeps Python's handler, and the CLI makes SIGTERM a KeyboardInterrupt."""
    import subprocess

    code = (
        "import os, signal\n"
        "from wscloc.cli import _sigterm_as_interrupt\n"
        "_sigterm_as_interrupt()\n"
        "from wscloc._pycolmap import import_pycolmap\n"
        "import_pycolmap()\n"
        "try:\n"
        "    os.kill(os.getpid(), signal.SIGTERM)\n"
        "    import time; time.sleep(5)\n"
        "except KeyboardInterrupt:\n"
        "    print('interrupted cleanly')\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "interrupted cleanly" in r.stdout, r.stderr
    assert "SIGTERM" not in r.stderr  # no glog stack dump
    # the check above can fail: a plain `import pycolmap` after the handler loses it
    plain = code.replace("from wscloc._pycolmap import import_pycolmap\nimport_pycolmap()\n", "import pycolmap\n")
    r = subprocess.run([sys.executable, "-c", plain], capture_output=True, text=True, timeout=60)
    assert "interrupted cleanly" not in r.stdout
