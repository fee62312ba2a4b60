"""Fixtures shared by the test modules.

- One torch thread for the whole session: the tests' tensors are tiny, and on a shared 2-core
  machine a second intra-op thread only adds overhead.
- The user cache (``$WSCLOC_CACHE``: built-in scenes, decoded videos) in a session temporary
  folder, so tests neither read nor fill the real one.
- An empty torch hub cache and no downloads: ``--pretrained imagenet`` behaves as offline
  (trains from scratch and says so) whatever the machine has cached or can reach.
- ``tiny_scene``: the built-in synthetic "tiny" room (seed 0), built once.
- ``tiny_room``: exact tools on that room for the pose and eval tests: renders, z-depth
  differentiable in the camera pose, exact matches, and ``tiny_room.make_run(ROOT)``, a run
  directory as prepare and label leave it, built from those (exact labels, exact matches).
- ``tiny_preset_run``: the tiny synthetic dataset as its preset makes it (64 x 48), prepared
  with every 2nd training frame.
- ``tiny_run``: the tiny synthetic dataset at 240 x 180 (the preset's 64 x 48 is too small for
  SIFT), one training sequence of 12 clean frames, every frame prepared: what COLMAP registers.

The prepared runs are built once per session and must be read only: a test that writes into
one copies it first (``shutil.copytree``).
"""

from __future__ import annotations

import urllib.error
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from wscloc.cli import main
from wscloc.features import Keypoints, save_features, save_matches
from wscloc.formats.colmap import write_colmap_text
from wscloc.geometry import axis_angle_to_matrix
from wscloc.geometry.camera import Intrinsics, pixel_grid, pixel_to_ray, project, rotation_looking
from wscloc.io import atomic_write_json, write_image
from wscloc.run_dir import RunDir, RunFrame
from wscloc.stages.prepare import PrepareConfig
from wscloc.stages.prepare import main as prepare_main
from wscloc.synth import preset_config, synthesize
from wscloc.synth.renderer import render, trace
from wscloc.synth.scene import SynthScene, make_scene


@pytest.fixture(scope="session", autouse=True)
def one_torch_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session", autouse=True)
def session_cache(tmp_path_factory):
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("WSCLOC_CACHE", str(tmp_path_factory.mktemp("wscloc-cache")))
        yield


@pytest.fixture(scope="session", autouse=True)
def offline_torch_hub(tmp_path_factory):
    def refuse(url, *args, **kwargs):
        raise urllib.error.URLError(f"the tests download nothing ({url})")

    patch = pytest.MonkeyPatch()
    patch.setenv("TORCH_HOME", str(tmp_path_factory.mktemp("torch_home")))
    patch.setattr(torch.hub, "download_url_to_file", refuse)
    yield
    patch.undo()


@pytest.fixture(scope="session")
def tiny_scene() -> SynthScene:
    return make_scene("tiny", 0)


# -- exact renders, depth and matches in the tiny room ----------------------------------------


def _slabs_torch(o, d, box):
    R = torch.as_tensor(box.rotation, dtype=o.dtype)
    c = torch.as_tensor(box.centre, dtype=o.dtype)
    h = torch.as_tensor(box.half, dtype=o.dtype)
    ol = (o - c) @ R
    dl = d @ R
    dl = torch.where(dl.abs() < 1e-12, torch.full_like(dl, 1e-12), dl)
    t1, t2 = (-h - ol) / dl, (h - ol) / dl
    return torch.minimum(t1, t2), torch.maximum(t1, t2)


def _trace_depth_torch(scene: SynthScene, origins: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
    """Nearest hit distance along rays (N, 3) (z-depth for unit-z directions), NaN on a miss."""
    lo, hi = _slabs_torch(origins, dirs, scene.room)
    t = hi.min(-1).values
    t = torch.where(t > 1e-6, t, torch.full_like(t, float("inf")))
    for box in scene.objects:
        lo, hi = _slabs_torch(origins, dirs, box)
        near, far = lo.max(-1).values, hi.min(-1).values
        hit = (near <= far) & (near > 1e-6)
        t = torch.where(hit & (near < t), near, t)
    return torch.where(torch.isfinite(t), t, torch.full_like(t, float("nan")))


class SynthRenderer:
    """The exact synthetic scene as a WFT-Pose `Renderer`: colour from the ground-truth ray
    caster, z-depth from a torch slab tracer (differentiable in c2w).  Records its calls."""

    def __init__(self, scene: SynthScene):
        self.scene = scene
        self.rgb_calls: list[tuple[np.ndarray, Intrinsics, list[str]]] = []
        self.depth_calls = 0
        self.identity = "synthetic-tiny"

    def render_rgb(self, c2w, intrinsics, frames):
        c2w = c2w.detach().cpu().numpy().astype(np.float64)
        self.rgb_calls.append((c2w, intrinsics, list(frames)))
        return torch.stack([torch.from_numpy(render(self.scene, intrinsics, p)[0]) for p in c2w])

    def render_depth_at(self, c2w, uv, intrinsics, frames):
        self.depth_calls += 1
        K = torch.stack([torch.as_tensor(k.K) for k in intrinsics]).to(c2w)
        x = (uv[..., 0].to(c2w) - K[:, None, 0, 2]) / K[:, None, 0, 0]
        y = (uv[..., 1].to(c2w) - K[:, None, 1, 2]) / K[:, None, 1, 1]
        d_cam = torch.stack([x, y, torch.ones_like(x)], -1)
        dirs = d_cam @ c2w[:, :3, :3].transpose(1, 2)
        origins = c2w[:, None, :3, 3].expand_as(dirs)
        return _trace_depth_torch(self.scene, origins.reshape(-1, 3), dirs.reshape(-1, 3)).reshape(uv.shape[:2])


class ExactField:
    """The calls the code makes of a trained field's renderer (`wscloc.nerf.api.NerfRenderer`),
    answered by the synthetic room exactly (label frame = world).  Calling it returns itself,
    so it can stand in for the renderer class as well.  Depth is read at whole pixels, which
    is what the callers ask for."""

    def __init__(self, scene: SynthScene, names=(), poses=None):
        self.scene, self.names = scene, list(names)
        self.poses = None if poses is None else np.asarray(poses)
        self.depth_calls = 0

    def __call__(self, *args, **kwargs):
        return self

    def refined_c2w(self, name=None):
        return self.poses if name is None else self.poses[self.names.index(name)]

    def codes_for_frame(self, name):
        return None

    def codes_from_image(self, image, like_frame=None):
        return None

    def codes_from_histogram(self, histogram, tau=None):
        return None

    def render(self, c2w, intrinsics, codes):
        rgb, depth = render(self.scene, intrinsics, c2w)
        return SimpleNamespace(rgb=rgb[None], depth=depth[None])

    def depth_at(self, c2w, uv, intrinsics, codes, coarse_only=True):
        self.depth_calls += 1
        c2w = c2w if c2w.ndim == 3 else c2w[None]
        uv = (uv if uv.ndim == 3 else uv[None])[0].numpy().astype(int)
        depth = render(self.scene, intrinsics, c2w[0].numpy())[1]
        return torch.from_numpy(depth[uv[:, 1], uv[:, 0]])[None]


def offset_pose(c2w: np.ndarray, shift, axis_angle_deg) -> np.ndarray:
    """c2w moved by ``shift`` (world) and turned by an axis-angle (degrees, camera frame)."""
    out = c2w.copy()
    out[:3, :3] = c2w[:3, :3] @ np.asarray(axis_angle_to_matrix(np.radians(axis_angle_deg)))
    out[:3, 3] = c2w[:3, 3] + shift
    return out


class TinyRoom:
    """The tiny synthetic room seen by a 40 x 30 camera, with exact ground truth: poses on an
    arc, renders, depth, matches and a run directory built from them."""

    intrinsics = Intrinsics(40, 30, 30.0, 30.0, 19.5, 14.5)

    def __init__(self, scene: SynthScene):
        self.scene = scene

    def trajectory(self, n: int, start: float = 0.0, span: float = 1.2 * np.pi) -> np.ndarray:
        """n poses (n, 4, 4) on an arc around the room centre, looking outwards (walls, posters):
        yaw 0.35 rad ahead of the position's angle, a little pitch, the image's up towards +z."""
        half = self.scene.room.half
        a = start + span * np.arange(n) / max(1, n - 1)
        yaw, pitch = a + 0.35, 0.05 * np.cos(2 * a)
        forward = np.stack([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)], -1)
        c2w = np.tile(np.eye(4), (n, 1, 1))
        c2w[:, :3, :3] = rotation_looking(forward, [0.0, 0.0, 1.0])
        c2w[:, :3, 3] = np.stack([0.5 * half[0] * np.cos(a), 0.5 * half[1] * np.sin(a), 1.3 + 0.1 * np.sin(3 * a)], -1)
        return c2w

    def renderer(self) -> SynthRenderer:
        return SynthRenderer(self.scene)

    def exact_matches(self, c2w_i: np.ndarray, c2w_j: np.ndarray, step: int = 3):
        """Exact correspondences (uv_i (M, 2), uv_j (M, 2)) from a pixel grid of frame i: pixels
        back-projected with their true depth and projected into frame j, kept when visible there."""
        K, scene = self.intrinsics, self.scene
        uv = pixel_grid(K.width, K.height)[::step, ::step].reshape(-1, 2)
        o, d = pixel_to_ray(uv, K.K, c2w_i)
        depth, _ = trace(scene, np.broadcast_to(o, d.shape), d)
        ok = np.isfinite(depth)
        pts = o + depth[:, None] * d
        uv_j, z_j = project(pts, K.K, c2w_j)
        ok &= (z_j > 0.05) & (uv_j[:, 0] > 0) & (uv_j[:, 0] < K.width - 1) & (uv_j[:, 1] > 0) & (uv_j[:, 1] < K.height - 1)
        # visible from j: the first hit from camera j towards the point is the point itself
        oj = np.broadcast_to(c2w_j[:3, 3], pts.shape)
        dj = pts - oj
        dj = dj / np.maximum(z_j, 1e-9)[:, None]
        tj, _ = trace(scene, oj, dj)
        ok &= np.abs(tj - z_j) < 1e-6 * np.maximum(1, z_j)
        return uv[ok], uv_j[ok]

    def make_run(self, root: Path, n: int = 12, labels: tuple[str, ...] = ("initial", "refined"),
                 label_noise: float = 0.0, seed: int = 0) -> tuple[RunDir, np.ndarray]:
        """A prepared run directory of n training frames (plus 3 test frames), with exact
        matches between consecutive frames and labels (ground truth, plus ``label_noise`` metres
        of noise on the initial labels).  Returns (RunDir, gt c2w of the training frames (n, 4, 4))."""
        root = Path(root)
        run = RunDir(root)
        RunDir.write_run_json(root, "synthetic tiny (test fixture)")
        poses = self.trajectory(n, span=min(1.2, 0.1 * (n - 1)) * np.pi)  # ~18 degrees between frames
        test_poses = self.trajectory(3, start=0.1, span=0.8 * np.pi)
        frames = [self._write_frame(run, "seq-01", k, "train", p) for k, p in enumerate(poses)]
        frames += [self._write_frame(run, "seq-02", k, "test", p) for k, p in enumerate(test_poses)]
        atomic_write_json(run.frames_json, {"frames": [f.to_dict() for f in frames]})
        atomic_write_json(run.prepare_config_json, {"every": 5})
        self._write_matches(run, [f.name for f in frames[:n]], poses)
        rng = np.random.default_rng(seed)
        for kind in labels:
            noisy = poses.copy()
            if kind == "initial" and label_noise:
                noisy[:, :3, 3] += rng.normal(0, label_noise, size=(n, 3))
            write_colmap_text(run.labels_dir(kind), [(f.name, self.intrinsics, p) for f, p in zip(frames[:n], noisy)])
        return run, poses

    def _write_frame(self, run: RunDir, sequence: str, k: int, split: str, c2w: np.ndarray) -> RunFrame:
        image = f"{sequence}_frame-{k:06d}.png"
        rgb, _ = render(self.scene, self.intrinsics, c2w)
        write_image(run.images_dir / image, (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8))
        return RunFrame(f"{sequence}/frame-{k:06d}.png", image, sequence, k, split, self.intrinsics, [10] * 10,
                        gt_c2w=c2w)

    def _write_matches(self, run: RunDir, names: list[str], poses: np.ndarray) -> None:
        n = len(names)
        kps: list[list[np.ndarray]] = [[] for _ in range(n)]
        counts = [0] * n
        pairs, matches = [], []
        for i in range(n - 1):
            uv_i, uv_j = self.exact_matches(poses[i], poses[i + 1])
            kps[i].append(uv_i)
            kps[i + 1].append(uv_j)
            matches.append(np.stack([np.arange(len(uv_i)) + counts[i], np.arange(len(uv_j)) + counts[i + 1]], 1))
            counts[i] += len(uv_i)
            counts[i + 1] += len(uv_j)
            pairs.append((i, i + 1))
        keypoints = []
        for k in range(n):
            xy = np.concatenate(kps[k]).astype(np.float32) if kps[k] else np.zeros((0, 2), np.float32)
            keypoints.append(Keypoints(xy, np.zeros((len(xy), 128), np.float32), np.ones(len(xy), np.float32),
                                       np.zeros(len(xy), np.float32)))
        save_features(run.features_npz, names, keypoints)
        save_matches(run.matches_npz, np.array(pairs), matches, np.array([len(m) for m in matches]))


@pytest.fixture(scope="session")
def tiny_room(tiny_scene) -> TinyRoom:
    return TinyRoom(tiny_scene)


# -- prepared runs of the tiny synthetic dataset (read only) ----------------------------------


@pytest.fixture(scope="session")
def tiny_preset_run(tmp_path_factory) -> Path:
    """RUN/ prepared with every 2nd training frame from the tiny preset's dataset, which lies
    beside it in data/."""
    root = tmp_path_factory.mktemp("tiny_preset")
    synthesize(root / "data", preset_config("tiny"), progress=False)
    prepare_main(PrepareConfig(data=str(root / "data"), every=2), root / "run", progress=False, verbose=False)
    return root / "run"


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory) -> Path:
    """RUN/ prepared (every frame) from the tiny scene at 240 x 180: one training and one test
    sequence of 12 clean frames."""
    root = tmp_path_factory.mktemp("tiny")
    data, run = root / "data", root / "run"
    assert main(["synth", str(data), "--preset", "tiny", "--width", "240", "--sequences", "2", "--frames", "12",
                 "--test-sequences", "2", "--quiet"]) == 0
    assert main(["prepare", str(data), str(run)]) == 0
    return run
