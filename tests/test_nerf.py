"""Stage 3 (WFT-NeRF): encodings, field interface, renderer closed forms, sim(3) pose
gradients against finite differences, training on a tiny analytic scene, checkpoints and
resume, bad input, the run-directory stage and the rendering API."""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import shutil
import numpy as np
import pytest
import torch

from wscloc.errors import WsclocError
from wscloc.geometry.camera import Intrinsics, pixel_grid, pixel_to_ray
from wscloc.geometry.lie import so3_exp
from wscloc.nerf.encodings import (HistogramEmbedding, PositionalEncoding, TimeEncoding, c2f_alpha,
                                   coarse_to_fine_weights, time_coordinates)
from wscloc.nerf.field import CoarseOutput, FieldOutput, FieldSpec, MLPField, MLPFieldConfig, RadianceField, build_field
from wscloc.nerf.poses import PoseCorrections
from wscloc.nerf.checkpoint import read_checkpoint
from wscloc.nerf.config import NerfConfig, make_config
from wscloc.nerf.data import TrainingData
from wscloc.nerf.evaluation import training_view_psnr, trainer_renderer
from wscloc.nerf.losses import nerfw_loss
from wscloc.nerf.render import Rays, camera_rays, render_rays, sample_pdf
from wscloc.nerf.sampling import (SceneNormalization, TrainingRays, bilinear, compute_normalization, frame_depths,
                                  match_table, robust_scene_points, triangulate_matches)
from wscloc.metrics import aligned_pose_errors
from wscloc.nerf.trainer import Trainer, TrainingDiverged


# -- an analytic scene: the inside of a textured box ---------------------------------------------

HALF = np.array([1.0, 0.8, 0.6])


def _texture(face: int, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    rng = np.random.default_rng(face)
    out = np.zeros(u.shape + (3,))
    for c in range(3):
        val = 0.5
        for _ in range(3):
            a, b = rng.uniform(-10, 10, 2)
            val = val + 0.15 * np.sin(a * u + b * v + rng.uniform(0, 2 * np.pi))
        out[..., c] = val
    return np.clip(out, 0, 1)


BLOCK_CENTRE, BLOCK_HALF = np.array([0.75, 0.05, -0.25]), np.array([0.12, 0.18, 0.35])  # a pillar near the far wall


def trace_box(o: np.ndarray, d: np.ndarray):
    """Colour and ray parameter of the first hit of rays o + t d (from inside the room) on the
    room's walls or on the pillar in it (near surfaces give the parallax translation needs)."""
    t_exit = np.full(len(d), np.inf)
    face = np.zeros(len(d), int)
    with np.errstate(divide="ignore", invalid="ignore"):
        for ax in range(3):
            for side, bound in ((1, HALF[ax]), (0, -HALF[ax])):
                t = (bound - o[:, ax]) / d[:, ax]
                ok = (t > 0) & (t < t_exit)
                t_exit[ok], face[ok] = t[ok], 2 * ax + side
        # the pillar, seen from outside: slab intersection, entry face
        lo, hi = (BLOCK_CENTRE - BLOCK_HALF - o) / d, (BLOCK_CENTRE + BLOCK_HALF - o) / d
        t_near = np.minimum(lo, hi)
        t_in, ax_in = t_near.max(1), t_near.argmax(1)
        t_out = np.maximum(lo, hi).min(1)
        hit = (t_in < t_out) & (t_in > 0) & (t_in < t_exit)
        t_exit[hit] = t_in[hit]
        face[hit] = 6 + 2 * ax_in[hit] + (d[hit, ax_in[hit]] < 0)
    p = o + t_exit[:, None] * d
    rgb = np.zeros((len(d), 3))
    for f in range(12):
        m = face == f
        others = [i for i in range(3) if i != (f % 6) // 2]
        rgb[m] = _texture(f, p[m, others[0]], p[m, others[1]])
    return rgb, t_exit


def render_box(K: Intrinsics, c2w: np.ndarray, ss: int = 2) -> np.ndarray:
    acc = 0.0
    for du in range(ss):
        for dv in range(ss):
            uv = pixel_grid(K.width, K.height) + (np.array([du, dv]) + 0.5) / ss - 0.5
            o, d = pixel_to_ray(uv.reshape(-1, 2), K.K, c2w)
            acc = acc + trace_box(np.broadcast_to(o, d.shape), d)[0]
    return (acc / ss ** 2).reshape(K.height, K.width, 3)


def look_c2w(centre, yaw, pitch=0.0) -> np.ndarray:
    fwd = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)])
    right = np.cross([0, 0, -1.0], fwd)
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    c2w = np.eye(4)
    c2w[:3, :3] = np.stack([right, down, fwd], 1)
    c2w[:3, 3] = centre
    return c2w


def box_scene(n: int = 6, w: int = 40, h: int = 30):
    """n frames at w x h around the box centre, their poses and a point sample of the walls."""
    K = Intrinsics(w, h, 0.9 * w, 0.9 * w, (w - 1) / 2, (h - 1) / 2)
    poses, images = [], []
    for i in range(n):
        a = 2 * np.pi * i / n
        c = np.array([0.3 * np.cos(a), 0.25 * np.sin(a), 0.05 * np.sin(2 * a)])
        P = look_c2w(c, yaw=0.5 * np.sin(a) + 0.2, pitch=0.1 * np.cos(a))
        poses.append(P)
        images.append((render_box(K, P) * 255).round().astype(np.uint8))
    rng = np.random.default_rng(0)
    d = rng.normal(size=(400, 3))
    _, t = trace_box(np.zeros((400, 3)), d)
    return K, np.stack(poses), images, d * t[:, None]


def perturb(poses: np.ndarray, t_sigma: float, r_deg: float, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = poses.copy()
    for i in range(len(poses)):
        out[i, :3, :3] = so3_exp(rng.normal(size=3) * math.radians(r_deg) / math.sqrt(3)) @ poses[i, :3, :3]
        out[i, :3, 3] += rng.normal(size=3) * t_sigma / math.sqrt(3)
    return out


def box_matches(K: Intrinsics, P: np.ndarray, step: int = 3):
    """Exact correspondences between adjacent frames (i, i + 1), as prepare's SIFT matches
    would be: pixels of frame i on a grid, traced to the scene and projected into frame
    i + 1 where visible there.  Returns TrainingData's match_pairs (i, j, pixels in i,
    pixels in j)."""
    from wscloc.geometry.camera import project

    pairs = []
    uv = pixel_grid(K.width, K.height)[1::step, 1::step].reshape(-1, 2) + 0.3
    for i in range(len(P) - 1):
        j = i + 1
        o, d = pixel_to_ray(uv, K.K, P[i])
        _, t = trace_box(np.broadcast_to(o, d.shape), d)
        X = o + t[:, None] * d
        uvj, zj = project(X, K.K, P[j])
        inside = (zj > 0) & (uvj[:, 0] > 0) & (uvj[:, 0] < K.width - 1) & (uvj[:, 1] > 0) & (uvj[:, 1] < K.height - 1)
        oj, dj = pixel_to_ray(uvj, K.K, P[j])
        _, tj = trace_box(np.broadcast_to(oj, dj.shape), dj)
        ok = inside & (np.abs(tj - zj) < 1e-6 * np.maximum(1, zj))  # not occluded in frame j
        pairs.append((i, j, uv[ok], uvj[ok]))
    return pairs


def box_data(n=6, noise=(0.0, 0.0), seed=1, matches: bool = False) -> TrainingData:
    K, P, images, points = box_scene(n)
    P0 = perturb(P, *noise, seed=seed) if noise[0] or noise[1] else P
    pairs = box_matches(K, P) if matches else None
    kp, partners = match_table(n, pairs) if matches else (None, None)
    return TrainingData(names=[f"f{i}" for i in range(n)], images=images, intrinsics=[K] * n, init_c2w=P0,
                        histograms=np.tile([5, 10, 15, 20, 20, 15, 10, 5, 0, 0], (n, 1)), sequences=["s"] * n,
                        time_indices=list(range(n)), points=points, gt_c2w=P, keypoints=kp, partners=partners,
                        match_pairs=pairs)


@pytest.fixture(scope="module")
def scene6():
    return box_scene(6)


# -- encodings ---------------------------------------------------------------------------------


def test_coarse_to_fine_weights_closed_form():
    w = coarse_to_fine_weights(2.5, 5)
    expected = [(1 - math.cos(math.pi * min(max(2.5 - j, 0), 1))) / 2 for j in range(5)]
    assert torch.allclose(w, torch.tensor(expected, dtype=torch.float32), atol=1e-6)
    assert torch.equal(coarse_to_fine_weights(None, 4), torch.ones(4))
    assert c2f_alpha(0.05, 10, 0.1, 0.5) == 0.0 and c2f_alpha(0.3, 10, 0.1, 0.5) == pytest.approx(5.0)
    assert c2f_alpha(0.9, 10, 0.1, 0.5) == 10.0 and c2f_alpha(None, 10, 0.1, 0.5) is None


def test_positional_encoding_values_and_annealing():
    pe = PositionalEncoding(3, 4)
    x = torch.tensor([[0.1, -0.2, 0.3]])
    full = pe(x)
    assert full.shape == (1, 3 * 9) and pe.out_dim == 27
    assert torch.allclose(full[0, :3], x[0])  # raw input always passed
    # band j = 2: sin(4 pi x), cos(4 pi x)
    band = full[0, 3:].reshape(4, 6)[2]
    assert torch.allclose(band[:3], torch.sin(4 * math.pi * x[0]), atol=1e-6)
    assert torch.allclose(band[3:], torch.cos(4 * math.pi * x[0]), atol=1e-6)
    annealed = pe(x, alpha=0.0)
    assert torch.allclose(annealed[0, :3], x[0]) and torch.all(annealed[0, 3:] == 0)


def test_histogram_embedding_dfnet_arithmetic():
    emb = HistogramEmbedding(10, 5, 1000)
    assert emb.dim == 50 and HistogramEmbedding(10, 2, 1000).dim == 20
    h = torch.tensor([[0, 10, 20, 30, 40, 0, 0, 0, 0, 100]])
    code = emb(h)
    assert code.shape == (1, 50)
    # the code is the shared table's rows at the percentages, concatenated bin by bin
    assert torch.equal(code[0, 5:10], emb.table.weight[10]) and torch.equal(code[0, 45:50], emb.table.weight[100])
    emb.mark_seen(torch.tensor([[10, 20, 30]]))
    snapped = emb.snap(torch.tensor([[12, 27, 99]]))
    assert snapped.tolist() == [[10, 30, 30]]
    with pytest.raises(ValueError):
        emb(torch.zeros(1, 9, dtype=torch.long))


def test_time_encoding_and_coordinates():
    tau = time_coordinates(["seq-10", "seq-2", "seq-2"], [0, 5, 0])
    assert tau == [1.0, 0.5, 0.0]  # natural sequence order, then time index
    te = TimeEncoding("sinusoidal", 3)
    t = torch.tensor([0.25])
    expected = [math.sin(math.pi * 0.25 * 2 ** k) for k in range(3)] + [math.cos(math.pi * 0.25 * 2 ** k) for k in range(3)]
    assert torch.allclose(te(t)[0], torch.tensor(expected), atol=1e-6)
    assert TimeEncoding("none").dim == 0 and TimeEncoding("none")(t).shape == (1, 0)
    learned = TimeEncoding("learned", 2, num_frames=3)
    mid = learned(torch.tensor([0.25]))  # half-way between frames 0 and 1
    assert torch.allclose(mid[0], 0.5 * (learned.codes[0] + learned.codes[1]))


# -- field interface -----------------------------------------------------------------------------


def test_mlp_field_interface_shapes_and_ranges():
    spec = FieldSpec(appearance_dim=50, transient_dim=20, time_dim=8)
    f = build_field("mlp", spec, dict(depth=3, width=32, skip=1, xyz_freqs=4, dir_freqs=2))
    assert isinstance(f, RadianceField) and f.backend_name == "mlp"
    n = 50
    x = torch.randn(n, 3) * 2  # includes points outside the cube
    d = torch.nn.functional.normalize(torch.randn(n, 3), dim=-1)
    a, tr, tc = torch.randn(n, 50), torch.randn(n, 20), torch.randn(n, 8)
    out = f(x, d, a, tr, tc, progress=0.3)
    assert isinstance(out, FieldOutput) and out.sigma.shape == (n,) and out.rgb.shape == (n, 3)
    assert out.transient_sigma.shape == (n,) and out.transient_rgb.shape == (n, 3) and out.transient_beta.shape == (n,)
    for v in (out.sigma, out.transient_sigma, out.transient_beta):
        assert torch.all(v >= 0) and torch.all(torch.isfinite(v))
    assert torch.all((out.rgb >= 0) & (out.rgb <= 1))
    assert f(x, d, a, tr, tc, with_transient=False).transient_sigma is None
    co = f.coarse(x, d, a, tc, progress=0.3)
    assert isinstance(co, CoarseOutput) and co.rgb.shape == (n, 3)
    assert torch.allclose(co.sigma, f.density(x, progress=0.3))
    # coarse-to-fine off: progress is ignored
    f_off = MLPField(FieldSpec(50, 20, 8, coarse_to_fine=False), MLPFieldConfig(depth=2, width=16, skip=0))
    assert torch.allclose(f_off.density(x, 0.0), f_off.density(x, None))
    with pytest.raises(WsclocError, match="unknown field backend"):
        build_field("nope", spec)


class SlabField(RadianceField):
    """Analytic field: density ``sigma`` for x > x0 (a wall), constant colour."""

    backend_name = "slab"

    def __init__(self, x0=0.5, sigma=1e4, colour=(0.2, 0.4, 0.6)):
        super().__init__()
        self.spec = FieldSpec(0, 0, 0, transient=False)
        self.x0, self.s = x0, sigma
        self.register_buffer("c", torch.tensor(colour, dtype=torch.float64))
        self.dummy = torch.nn.Parameter(torch.zeros((), dtype=torch.float64))

    def density(self, x, progress=None):
        return torch.where(x[:, 0] > self.x0, torch.full_like(x[:, 0], self.s), torch.zeros_like(x[:, 0])) + 0 * self.dummy

    def coarse(self, x, dirs, appearance, time_code, progress=None):
        return CoarseOutput(self.density(x), self.c.expand(len(x), 3))

    def forward(self, x, dirs, appearance, transient, time_code, progress=None, with_transient=True):
        return FieldOutput(self.density(x), self.c.expand(len(x), 3))


def _rays_of(c2w, xy, near, far):
    r = xy.shape[0]
    o, d = camera_rays(c2w.expand(r, 4, 4), xy)
    s = torch.linalg.det(c2w[:3, :3]).abs() ** (1 / 3)
    z = torch.zeros(r, 0, dtype=torch.float64)
    return Rays(o, d, s.expand(r), torch.full((r,), near, dtype=torch.float64),
                torch.full((r,), far, dtype=torch.float64), z, z, z)


@pytest.mark.parametrize("scale", [1.0, 0.5, 2.0])
def test_render_wall_depth_and_colour_with_sim3_scale(scale):
    """A wall at x = 0.5 seen by a camera at the origin looking along +x: depth 0.5 in world
    units for any sim(3) scale; the camera-unit depth range scales with s."""
    field = SlabField()
    c2w = torch.eye(4, dtype=torch.float64)
    c2w[:3, :3] = scale * torch.tensor(look_c2w([0, 0, 0], 0.0)[:3, :3])
    xy = torch.tensor([[0.0, 0.0], [0.1, -0.05]], dtype=torch.float64)
    out = render_rays(field, _rays_of(c2w, xy, 0.01, 2.0), 256, 64)
    assert torch.allclose(out.opacity, torch.ones(2, dtype=torch.float64), atol=1e-6)
    assert torch.allclose(out.rgb, field.c.expand(2, 3), atol=1e-6)
    assert torch.allclose(out.depth, torch.full((2,), 0.5, dtype=torch.float64), atol=2e-2)
    # the wall is beyond the camera's range when the camera is scaled down enough
    far_out = render_rays(field, _rays_of(c2w, xy, 0.01, 0.45 / scale), 64, 0, coarse_only=True)
    assert torch.all(far_out.opacity < 1e-6)


def test_uniform_medium_opacity_closed_form():
    class Fog(SlabField):
        def density(self, x, progress=None):
            return torch.full_like(x[:, 0], 0.7) + 0 * self.dummy

    field = Fog()
    c2w = torch.eye(4, dtype=torch.float64)
    xy = torch.tensor([[0.0, 0.0], [0.3, 0.2]], dtype=torch.float64)
    out = render_rays(field, _rays_of(c2w, xy, 0.2, 1.2), 32, 0)
    length = 1.0 * torch.sqrt(1 + (xy ** 2).sum(-1))  # world length of the segment z in [0.2, 1.2]
    assert torch.allclose(out.opacity, 1 - torch.exp(-0.7 * length), atol=1e-6)


def test_sample_pdf_follows_weights():
    bins = torch.linspace(0, 1, 5, dtype=torch.float64)[None]
    w = torch.tensor([[0.0, 0.0, 1.0, 0.0]], dtype=torch.float64)
    z = sample_pdf(bins, w, 100, perturb=False, generator=None)
    assert torch.all((z > 0.5 - 1e-3) & (z < 0.75 + 1e-3)).item() or (z > 0.49).float().mean() > 0.97


def test_nerfw_loss_terms():
    from wscloc.nerf.render import RenderOutput

    rgb = torch.tensor([[0.5, 0.5, 0.5]])
    out = RenderOutput(rgb=rgb, depth=torch.zeros(1), opacity=torch.ones(1), beta=torch.tensor([0.2]),
                       transient_sigma=torch.tensor([[1.0, 3.0]]))
    target = torch.tensor([[0.6, 0.5, 0.3]])
    t = nerfw_loss(out, target)
    assert t["colour"].item() == pytest.approx(((0.01 + 0.04) / 3) / (2 * 0.04))
    assert t["log_beta"].item() == pytest.approx(3 + math.log(0.2))
    assert t["transient_density"].item() == pytest.approx(0.01 * 2.0)


# -- pose corrections: gradients against finite differences --------------------------------------


def central_differences(f, prm: torch.Tensor, h: float) -> torch.Tensor:
    """d f() / d prm by central differences, one element at a time."""
    num = torch.zeros_like(prm)
    with torch.no_grad():
        for idx in np.ndindex(*prm.shape):
            old = prm[idx].item()
            prm[idx] = old + h
            fp = f().item()
            prm[idx] = old - h
            fm = f().item()
            prm[idx] = old
            num[idx] = (fp - fm) / (2 * h)
    return num


@pytest.mark.parametrize("side", ["left", "right"])
def test_pose_gradients_match_finite_differences(side, scene6):
    K, P, images, points = scene6
    data = TrainingData(names=[f"f{i}" for i in range(3)], images=images[:3], intrinsics=[K] * 3, init_c2w=P[:3],
                        histograms=np.full((3, 10), 10), sequences=["s"] * 3, time_indices=[0, 1, 2], points=points)
    tr = Trainer(data, make_config("tiny", correction_side=side, gauge="none"))
    tr.model.double()
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for prm in (tr.poses.rho, tr.poses.phi, tr.poses.sigma):
            prm.copy_(torch.randn(prm.shape, generator=g, dtype=torch.float64) * 0.02)
    b = tr.rays.sample(g, torch.arange(3), 8, 0.0)
    w = torch.randn(len(b.frame), 3, generator=g, dtype=torch.float64)

    def f():
        out = render_rays(tr.model.field, tr.make_rays(b.frame, b.xy), 8, 0, progress=0.3, with_transient=True)
        return (out.rgb * w).sum() + 0.1 * out.depth.sum() + out.beta.sum()

    f().backward()
    for name in ("rho", "phi", "sigma"):
        prm = getattr(tr.poses, name)
        num = central_differences(f, prm, 1e-6)
        assert torch.allclose(prm.grad, num, atol=1e-6, rtol=1e-5), (name, prm.grad, num)
        assert num.abs().max() > 1e-4  # the check is not vacuous


def test_pose_corrections_compose_and_gauge():
    P0 = np.stack([look_c2w([0.1 * i, 0, 0], 0.1 * i) for i in range(3)])
    pc = PoseCorrections(P0, gauge="first", side="left")
    with torch.no_grad():
        pc.phi[:] = 0.1
        pc.sigma[:] = math.log(2.0)
    from wscloc.geometry.lie import sim3_exp

    xi = pc.xi().detach()
    assert torch.all(xi[0] == 0)  # gauge: the first frame is frozen
    E = sim3_exp(xi[1])
    assert torch.allclose(pc.c2w()[1], E @ torch.as_tensor(P0[1]), atol=1e-12)
    assert pc.scale()[1].item() == pytest.approx(2.0)
    rig = pc.rigid_c2w()
    assert np.allclose(rig[1, :3, :3] @ rig[1, :3, :3].T, np.eye(3), atol=1e-10)
    right = PoseCorrections(P0, gauge="none", side="right")
    with torch.no_grad():
        right.rho[:] = torch.tensor([0.0, 0.0, 0.1], dtype=torch.float64)
    # a camera-frame correction moves the centre along the camera's own z axis
    moved = right.c2w()[2, :3, 3].detach().numpy() - P0[2, :3, 3]
    assert np.allclose(moved, 0.1 * P0[2, :3, 2], atol=1e-12)
    se3 = PoseCorrections(P0, use_scale=False)
    assert not se3.sigma.requires_grad and torch.all(se3.scale() == 1)
    with torch.no_grad():
        right.phi[1] = math.radians(40)
    assert right.check_bounds(0.5, 30.0, 0.7, ["a", "b", "c"]) == {1: "frame 1 (b): rotation correction 69.3 deg (past 30)"}
    with torch.no_grad():
        right.phi[2, 0] = float("nan")
    with pytest.raises(WsclocError, match="frame 2 .c. is not finite"):
        right.check_bounds(0.5, 30.0, 0.7, ["a", "b", "c"])


# -- normalisation and ray batches ---------------------------------------------------------------


def test_normalization_and_triangulation(scene6):
    K, P, images, points = scene6
    norm = compute_normalization(P, [K.K] * len(P), [(K.width, K.height)] * len(P), points)
    # the points in front of some camera lie inside the cube (the wall behind every camera does not count)
    ahead = robust_scene_points(points, P)
    assert 0.5 * len(points) < len(ahead) < len(points)
    pn = norm.points_to_normalised(ahead)
    cn = norm.c2w_to_normalised(P)[:, :3, 3]
    assert np.all(np.abs(np.percentile(pn, [2, 98], axis=0)) <= 1.0) and np.all(np.abs(cn) <= 1.0)
    assert 0 < norm.near < norm.far
    assert np.allclose(norm.c2w_from_normalised(norm.c2w_to_normalised(P)), P)
    # triangulate exact correspondences: projections of the wall points into frames 0 and 1
    from wscloc.geometry.camera import project

    uv0, z0 = project(points, K.K, P[0])
    uv1, z1 = project(points, K.K, P[1])
    ok = (z0 > 0) & (z1 > 0)
    m = np.stack([np.nonzero(ok)[0]] * 2, -1)
    X = triangulate_matches([P[0], P[1]], [K.K] * 2, [uv0, uv1], np.array([[0, 1]]), [m], min_angle_deg=0.5)
    assert len(X) > 10
    err = np.min(np.linalg.norm(X[:, None] - points[ok][None], axis=-1), axis=1)
    assert np.max(err) < 1e-6
    with pytest.raises(WsclocError, match="coincide"):
        compute_normalization(np.stack([np.eye(4)] * 3), [K.K] * 3, [(40, 30)] * 3, None)


def test_normalization_ignores_far_outliers_and_points_behind_the_cameras(scene6):
    K, P, images, points = scene6
    Ks, sizes = [K.K] * len(P), [(K.width, K.height)] * len(P)
    clean = compute_normalization(P, Ks, sizes, points)
    centroid = P[:, :3, 3].mean(0)
    view = P[0, :3, 2]  # frame 0's optical axis: points along it, in view, a thousand units out
    far = centroid + 1000.0 * view + np.random.default_rng(0).normal(scale=1.0, size=(max(3, len(points) // 20), 3))
    mean_view = P[:, :3, 2].mean(0) / np.linalg.norm(P[:, :3, 2].mean(0))  # behind every camera:
    behind = centroid - 5.0 * mean_view + np.random.default_rng(1).normal(scale=0.1, size=(len(points) // 10, 3))
    for extra in (far[:1], far, behind):
        norm = compute_normalization(P, Ks, sizes, np.concatenate([points, extra]))
        assert np.linalg.norm(norm.centre - clean.centre) < 0.05 * clean.scale
        assert norm.scale == pytest.approx(clean.scale, rel=0.05)
        assert norm.far == pytest.approx(clean.far, rel=0.1)
    # the selection drops exactly the outliers: without it they would stretch the box a hundredfold
    kept = robust_scene_points(np.concatenate([points, far, behind]), P)
    assert np.array_equal(kept, robust_scene_points(points, P))


def test_frame_depths_are_the_median_depth_of_the_points_each_camera_sees():
    """Two cameras facing a wall of points 4 units ahead, one 6 units ahead of it; a third
    facing away sees nothing and takes the median of the others."""
    from wscloc.geometry.camera import Intrinsics

    K = Intrinsics(40, 30, 30.0, 30.0, 19.5, 14.5)
    P = np.stack([np.eye(4)] * 3)
    P[1, :3, 3] = [0.5, 0.0, -2.0]
    P[2, :3, :3] = np.diag([1.0, -1.0, -1.0])  # facing -z: the wall is behind it
    g = np.linspace(-1.5, 1.5, 15)
    wall = np.stack(np.meshgrid(g, g, [4.0]), -1).reshape(-1, 3)
    norm = SceneNormalization(np.zeros(3), 2.0, 0.1, 5.0)
    d = frame_depths(P, [K.K] * 3, [(40, 30)] * 3, wall, norm)
    assert d[0] == pytest.approx(4.0 / 2.0) and d[1] == pytest.approx(6.0 / 2.0)
    assert d[2] == pytest.approx(np.median(d[:2]))
    assert np.allclose(frame_depths(P, [K.K] * 3, [(40, 30)] * 3, None, norm), 0.5 * (0.1 + 5.0))


def test_ray_batches_keypoints_and_colours(scene6):
    K, P, images, _ = scene6
    kps = [np.array([[3.25, 4.5], [10.0, 7.0]])] + [np.zeros((0, 2))] * 2
    tr = TrainingRays(images[:3], [K.K] * 3, None, kps)
    g = torch.Generator().manual_seed(0)
    b = tr.sample(g, torch.tensor([0, 1]), 10, 0.5)
    assert b.frame.tolist() == [0] * 10 + [1] * 10 and int(b.is_keypoint.sum()) == 5  # frame 1 has no keypoints
    img = tr.images[0]
    kp_rows = torch.nonzero(b.is_keypoint).flatten()
    for r in kp_rows:
        xy = b.xy[r].numpy()
        uv = np.array([xy[0] * K.fx + K.cx, xy[1] * K.fy + K.cy])
        assert np.min(np.linalg.norm(kps[0] - uv, axis=1)) < 1e-9
        assert torch.allclose(b.rgb[r], bilinear(img, torch.tensor(uv)[None])[0])
    # uniform rays: at pixel centres, their colour that pixel's
    for r in torch.nonzero(~b.is_keypoint).flatten():
        f = int(b.frame[r])
        uv = b.xy[r].numpy() * [K.fx, K.fy] + [K.cx, K.cy]
        assert np.allclose(uv, np.round(uv), atol=1e-9)
        u, v = np.round(uv).astype(int)
        assert torch.equal(b.rgb[r], tr.images[f][v, u])
    # a distorted camera: the ray's coordinates are its pixel's undistorted ones
    from wscloc.geometry.camera import pixels_to_normalised
    dist = [(), (), (0.1, -0.05, 0.0, 0.0)]
    td = TrainingRays(images[:3], [K.K] * 3, dist, kps)
    bd = td.sample(g, torch.tensor([2, 0]), 40, 0.5)
    assert bd.frame.tolist() == [2] * 40 + [0] * 40 and int(bd.is_keypoint.sum()) == 20  # frame 2: none
    grid = np.stack(np.meshgrid(np.arange(40.0), np.arange(30.0)), -1).reshape(-1, 2)
    undist = pixels_to_normalised(grid, K.K, dist[2])
    for r in range(40):
        j = int(np.argmin(np.linalg.norm(undist - bd.xy[r].numpy(), axis=1)))
        assert np.linalg.norm(undist[j] - bd.xy[r].numpy()) < 1e-12
        assert torch.equal(bd.rgb[r], td.images[2][int(grid[j, 1]), int(grid[j, 0])])
    assert not np.allclose(undist, (grid - [K.cx, K.cy]) / [K.fx, K.fy])  # the distortion matters
    # bilinear at an integer pixel is that pixel
    assert torch.allclose(bilinear(img, torch.tensor([[10.0, 7.0]])), img[7, 10][None])
    assert torch.allclose(bilinear(img, torch.tensor([[3.5, 4.0]])), 0.5 * (img[4, 3] + img[4, 4])[None])


# -- training ------------------------------------------------------------------------------------

def _relative_rotation_errors(c2w: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Rotation error (deg) of the motion between frames i and i + 1, against ground truth."""
    from wscloc.geometry import rotation_distance

    return np.array([rotation_distance(c2w[i, :3, :3].T @ c2w[i + 1, :3, :3], gt[i, :3, :3].T @ gt[i + 1, :3, :3],
                                       degrees=True) for i in range(len(c2w) - 1)])


def test_epipolar_loss_zero_at_true_poses_with_finite_difference_gradients():
    """Exact matches: the Sampson loss vanishes at the true poses (any scale of the scene),
    is well above that at 3 deg of rotation noise (about 2 px here), and its pose gradients are the finite
    differences'."""
    data = box_data(5, matches=True)
    # the labels as given (rotation averaging would start from the pairs' rotations instead)
    tr = Trainer(data, make_config("tiny", epipolar_weight=1.0, gauge="none", rotation_averaging=False, bundle_adjustment=False),
                 tensorboard=False)
    with torch.no_grad():
        assert float(tr.epipolar_loss(tr.poses.c2w())) < 1e-10
        tr.poses.sigma.fill_(0.3)  # one scale for every frame: epipolar geometry unchanged
        assert float(tr.epipolar_loss(tr.poses.c2w())) < 1e-10
        tr.poses.sigma.zero_()
    noisy = Trainer(dataclasses.replace(data, init_c2w=perturb(data.gt_c2w, 0.0, 3.0)),
                    make_config("tiny", epipolar_weight=1.0, gauge="none", rotation_averaging=False, bundle_adjustment=False), tensorboard=False)
    with torch.no_grad():
        assert float(noisy.epipolar_loss(noisy.poses.c2w())) > 0.05
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for prm in (noisy.poses.rho, noisy.poses.phi):
            prm.copy_(torch.randn(prm.shape, generator=g, dtype=torch.float64) * 0.01)

    def f():
        return noisy.epipolar_loss(noisy.poses.c2w())

    f().backward()
    for name in ("rho", "phi"):
        prm = getattr(noisy.poses, name)
        num = central_differences(f, prm, 1e-7)
        assert torch.allclose(prm.grad, num, atol=1e-5, rtol=1e-4), (name, prm.grad, num)
        assert num.abs().max() > 1e-2


def test_epipolar_loss_alone_recovers_relative_rotations():
    """From 6 deg of rotation noise, the epipolar loss of exact matches alone (no field) brings
    the frame-to-frame rotation errors down to a small fraction."""
    data = box_data(6, noise=(0.03, 6.0), matches=True)
    tr = Trainer(data, make_config("tiny", epipolar_weight=1.0, rotation_averaging=False, bundle_adjustment=False), tensorboard=False)
    opt = torch.optim.Adam([tr.poses.rho, tr.poses.phi], lr=1e-2)
    for _ in range(1000):
        opt.zero_grad()
        tr.epipolar_loss(tr.poses.c2w()).backward()
        opt.step()
    before = _relative_rotation_errors(data.init_c2w, data.gt_c2w)
    after = _relative_rotation_errors(tr.refined_c2w(), data.gt_c2w)
    assert np.median(after) < 0.15 * np.median(before), (before, after)


def _fit_cfg(**kw) -> NerfConfig:
    base = dict(steps=150, log_every=50, transient=False, time_encoding="none")
    base.update(kw)
    return make_config("tiny", **base)


def rotation_errors_best_rotation(est: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Per-frame rotation error (deg) after the best global rotation (chordal mean).  The
    Sim(3) of ``aligned_pose_errors`` is fitted on camera centres only; on this small ring of cameras
    its own rotation error (centre noise / ring radius) swamps the per-frame rotation errors."""
    from wscloc.geometry import project_to_so3, rotation_distance

    R = project_to_so3(sum(g[:3, :3] @ e[:3, :3].T for e, g in zip(est, gt)))
    return np.array([rotation_distance(R @ e[:3, :3], g[:3, :3], degrees=True) for e, g in zip(est, gt)])


def test_training_refines_noisy_poses_and_raises_psnr():
    """Noisy initial poses (8 cm / 6 deg, about 3-4 pixels at 40 x 30, in a 2 x 1.6 x 1.2 box)
    and exact adjacent-frame matches (as prepare's SIFT gives): within 300 steps the label
    errors go down and the training PSNR goes up (the joint optimisation's own work: from the
    labels' rotations, not from their average over the pairs)."""
    data = box_data(8, noise=(0.08, 6.0), matches=True)
    tr = Trainer(data, _fit_cfg(steps=300, log_every=100, rotation_averaging=False, bundle_adjustment=False))
    e0 = aligned_pose_errors(data.init_c2w, data.gt_c2w)["summary"]
    r0 = np.median(rotation_errors_best_rotation(data.init_c2w, data.gt_c2w))
    # whole training images at the refined poses: a logged step's PSNR is one batch's, and
    # its gain over 300 steps varied 1.2-5.1 dB between seeds
    p0 = training_view_psnr(trainer_renderer(tr), data, 8)["psnr_mean"]
    hist = tr.train()
    p1 = training_view_psnr(trainer_renderer(tr), data, 8)["psnr_mean"]
    e1 = aligned_pose_errors(tr.refined_c2w(), data.gt_c2w)["summary"]
    r1 = np.median(rotation_errors_best_rotation(tr.refined_c2w(), data.gt_c2w))
    # seeds 0-4: 9.2-10.2 dB before, 17.5-20.8 after
    assert p0 < 11.0 and p1 > 16.5 and p1 > p0 + 6.0, (p0, p1)
    assert hist[-1]["psnr"] > hist[0]["psnr"]
    assert e1["trans_median"] < 0.7 * e0["trans_median"], (e0["trans_median"], e1["trans_median"])
    assert r1 < 0.75 * r0, (r0, r1)


def test_the_anchor_holds_the_sfm_registered_frames_and_frees_the_others():
    """Exact labels flagged "registered" (bundle-adjusted) and noisy ones "given": the anchor
    holds the registered frames where they are (they fix the gauge) and the given ones still
    come closer to the truth."""
    from wscloc.geometry import rotation_distance

    data = box_data(8, noise=(0.06, 4.0), matches=True)
    exact = np.arange(8) % 2 == 0
    data.init_c2w[exact] = data.gt_c2w[exact]
    data.flags = {n: "registered" if e else "given" for n, e in zip(data.names, exact)}
    # (bundle adjustment off: it would place the given labels too, and the anchor hold them)
    tr = Trainer(data, _fit_cfg(steps=200, log_every=100, anchor_weight=100.0, bundle_adjustment=False))
    assert tr.anchored.tolist() == exact.tolist() and tr.poses.gauge == "none"
    tr.train()

    def errors(P):
        return (np.array([np.linalg.norm(P[i, :3, 3] - data.gt_c2w[i, :3, 3]) for i in range(8)]),
                np.array([rotation_distance(P[i, :3, :3], data.gt_c2w[i, :3, :3], degrees=True) for i in range(8)]))

    (t0, r0), (t1, r1) = errors(data.init_c2w), errors(tr.refined_c2w())
    assert t1[exact].max() < 0.005 and r1[exact].max() < 0.1, (t1[exact], r1[exact])  # noise: 6 cm / 4 deg
    assert np.median(t1[~exact]) < 0.8 * np.median(t0[~exact]), (t0[~exact], t1[~exact])
    assert np.median(r1[~exact]) < 0.75 * np.median(r0[~exact]), (r0[~exact], r1[~exact])
    # without the anchor the mean gauge is kept
    assert Trainer(data, _fit_cfg(steps=1, anchor_weight=0.0, bundle_adjustment=False)).poses.gauge == "mean"
    # given_weight holds the given labels' centres too (not their rotations): they stay put
    held = Trainer(data, _fit_cfg(steps=200, log_every=100, anchor_weight=100.0, given_weight=1e5,
                                  rotation_averaging=False, bundle_adjustment=False))
    held.train()
    (t2, r2) = errors(held.refined_c2w())
    shift = np.linalg.norm(held.refined_c2w()[:, :3, 3] - data.init_c2w[:, :3, 3], axis=1)
    assert shift[~exact].max() < 0.2 * np.median(t0[~exact]), shift
    assert np.abs(r2 - r0)[~exact].max() > 0.3, (r0[~exact], r2[~exact])  # their rotations still move


def test_given_rotations_start_from_the_verified_pairs_and_registered_frames_are_held():
    """Given labels 8 deg off: the corrections start from the rotations that the pairs' verified
    matches say, with the camera centres as labelled; registered frames keep
    their labels exactly.  rotation_averaging=False starts from the labels."""
    from wscloc.geometry import rotation_distance

    data = box_data(8, noise=(0.05, 8.0), matches=True)
    exact = np.arange(8) % 3 == 0
    data.init_c2w[exact] = data.gt_c2w[exact]
    data.flags = {n: "registered" if e else "given" for n, e in zip(data.names, exact)}

    def start(**kw):
        kw.setdefault("bundle_adjustment", False)
        return Trainer(data, _fit_cfg(steps=1, **kw)).refined_c2w()  # corrections still zero

    def turn(P):
        return np.array([rotation_distance(P[i, :3, :3], data.gt_c2w[i, :3, :3], degrees=True) for i in range(8)])

    P = start()
    assert np.allclose(P[exact], data.init_c2w[exact], atol=1e-9)
    assert np.allclose(P[:, :3, 3], data.init_c2w[:, :3, 3], atol=1e-9)
    # 40 x 30 pixels: a pixel is 1.7 deg, so a pair's rotation is good to a few degrees
    before, after = turn(data.init_c2w)[~exact], turn(P)[~exact]
    assert np.median(after) < 0.4 * np.median(before) and after.max() < 0.5 * before.max(), (before, after)
    assert np.allclose(start(rotation_averaging=False, bundle_adjustment=False), data.init_c2w, atol=1e-9)


def test_given_labels_are_bundle_adjusted_and_the_frames_it_places_are_anchored():
    """Given labels 5 cm / 8 deg off, with exact matches between neighbours: bundle adjustment
    (`wscloc.sfm.adjust`) starts the corrections closer to the truth and the anchor holds the
    frames it placed (the mean gauge off, as with SfM's frames); off, nothing is anchored."""
    from wscloc.metrics import aligned_pose_errors

    data = box_data(8, noise=(0.05, 8.0), matches=True)
    logs: list[str] = []
    tr = Trainer(data, _fit_cfg(steps=1), log=logs.append)
    assert tr.bundle_adjusted.sum() >= 6, logs
    assert tr.anchored.numpy().tolist() == tr.bundle_adjusted.tolist() and tr.poses.gauge == "none"
    assert any("bundle adjustment placed" in m for m in logs), logs
    before = aligned_pose_errors(data.init_c2w, data.gt_c2w)
    after = aligned_pose_errors(tr.refined_c2w(), data.gt_c2w)  # corrections still zero: the start
    assert np.median(after["trans_err"]) < 0.75 * np.median(before["trans_err"]), (before, after)
    assert np.median(after["rot_err_deg"]) < 0.5 * np.median(before["rot_err_deg"]), (before, after)
    off = Trainer(data, _fit_cfg(steps=1, bundle_adjustment=False))
    assert not off.bundle_adjusted.any() and not off.anchored.any() and off.poses.gauge == "mean"
    # a frame with too few matches to be placed keeps its given label, not the rotation
    # averaging's turn of it (which rests on the same few matches)
    last = len(data.names) - 1
    data.match_pairs = [(i, j, a[:20], b[:20]) if last in (i, j) else (i, j, a, b) for i, j, a, b in data.match_pairs]
    few = Trainer(data, _fit_cfg(steps=1))
    averaged = Trainer(data, _fit_cfg(steps=1, bundle_adjustment=False)).refined_c2w()
    assert not few.bundle_adjusted[last] and few.bundle_adjusted.sum() >= 5
    assert np.allclose(few.refined_c2w()[last], data.init_c2w[last], atol=1e-9)
    assert not np.allclose(averaged[last], data.init_c2w[last], atol=1e-6)  # the averaging did turn it


def test_resume_matches_uninterrupted(tmp_path):
    data = box_data(4, noise=(0.02, 2.0))
    cfg = _fit_cfg(steps=20, checkpoint_every=10, transient=True, time_encoding="sinusoidal")
    full = Trainer(data, cfg, out_dir=tmp_path / "a", tensorboard=False)
    full.train()
    part = Trainer(data, cfg, out_dir=tmp_path / "b", tensorboard=False)
    part.train(stop_at=10)
    again = Trainer(data, cfg, out_dir=tmp_path / "b", tensorboard=False)
    assert again.resume() and again.step == 10
    again.train()
    for (k, a), (_, b) in zip(full.model.state_dict().items(), again.model.state_dict().items()):
        assert torch.allclose(a.float(), b.float(), atol=1e-5), k
    assert np.allclose(full.refined_c2w(), again.refined_c2w(), atol=1e-8)
    # a different configuration or a corrupt file is refused with a clear message
    other = Trainer(data, _fit_cfg(steps=20, lr_phi=5e-3, transient=True, time_encoding="sinusoidal"),
                    out_dir=tmp_path / "b", tensorboard=False)
    with pytest.raises(WsclocError, match="different configuration.*lr_phi"):
        other.resume()
    last = again.latest_checkpoint()
    last.write_bytes(last.read_bytes()[:200])
    with pytest.raises(WsclocError, match="corrupt or unreadable"):
        Trainer(data, cfg, out_dir=tmp_path / "b", tensorboard=False).resume()
    (tmp_path / "junk.safetensors").write_bytes(b"not a checkpoint at all")
    with pytest.raises(WsclocError, match="corrupt or unreadable"):
        read_checkpoint(tmp_path / "junk.safetensors")
    fewer = box_data(3, noise=(0.02, 2.0))
    with pytest.raises(WsclocError, match="different frames"):
        Trainer(fewer, cfg, out_dir=tmp_path / "a", tensorboard=False).resume()


def test_divergence_stops_and_keeps_last_checkpoint(tmp_path):
    data = box_data(3)
    tr = Trainer(data, _fit_cfg(steps=10, checkpoint_every=2), out_dir=tmp_path, tensorboard=False)
    tr.train(stop_at=4)
    good = tr.latest_checkpoint()
    with torch.no_grad():
        next(tr.model.field.parameters()).fill_(float("nan"))
    with pytest.raises(TrainingDiverged, match="diverged at step 5.*last good checkpoint"):
        tr.train()
    assert tr.latest_checkpoint() == good and read_checkpoint(good)[0]["step"] == "4"


def test_large_pose_corrections_are_logged_and_training_goes_on():
    data = box_data(3, noise=(0.02, 2.0))
    logged = []
    tr = Trainer(data, _fit_cfg(steps=5, max_rotation_deg=1e-4), log=logged.append)
    tr.train()
    assert tr.step == 5 and set(tr.large_corrections) == {0, 1, 2}
    warnings = [m for m in logged if "large pose correction" in m]
    assert len(warnings) == 3 and all("training goes on" in m for m in warnings)


def test_sky_background_fills_what_the_volume_leaves_empty():
    from wscloc.nerf.background import SkyBackground, composite_background
    from wscloc.nerf.render import RenderOutput

    sky = SkyBackground(appearance_dim=4)
    dirs = torch.nn.functional.normalize(torch.randn(5, 3), dim=-1)
    colour = sky(dirs, torch.zeros(5, 4))
    assert colour.shape == (5, 3) and bool(((colour > 0) & (colour < 1)).all())
    rgb = torch.full((5, 3), 0.25)
    opacity = torch.tensor([0.0, 0.25, 0.5, 1.0, 1.0])
    out = composite_background(RenderOutput(rgb=rgb, depth=torch.zeros(5), opacity=opacity, rgb_static=rgb), colour)
    assert torch.allclose(out.rgb, rgb + (1 - opacity)[:, None] * colour) and out.rgb_static is out.rgb
    assert torch.allclose(out.rgb[3:], rgb[3:])  # an opaque ray shows only the field
    # trained with the field, saved and loaded with it
    data = box_data(3, noise=(0.0, 0.0))
    tr = Trainer(data, _fit_cfg(steps=4, background="sky"))
    before = [p.detach().clone() for p in tr.model.field.background.parameters()]
    tr.train()
    assert any(not torch.equal(a, b) for a, b in zip(before, tr.model.field.background.parameters()))
    assert any(k.startswith("field.background.") for k in tr.model.state_dict())
    with pytest.raises(WsclocError, match="background must be"):
        make_config("tiny", background="clouds")


def test_bad_training_data():
    K, P, images, points = box_scene(2)
    with pytest.raises(WsclocError, match="at least 2"):
        TrainingData(["a"], images[:1], [K], P[:1], np.zeros((1, 10)), ["s"], [0])
    bad = P.copy()
    bad[1, 0, 3] = np.nan
    with pytest.raises(WsclocError, match="non-finite"):
        TrainingData(["a", "b"], images, [K, K], bad, np.zeros((2, 10)), ["s", "s"], [0, 1])
    with pytest.raises(WsclocError, match="intrinsics"):
        TrainingData(["a", "b"], images, [K, K.scaled(20, 15)], P, np.zeros((2, 10)), ["s", "s"], [0, 1])
    with pytest.raises(WsclocError, match="unknown nerf preset"):
        make_config("huge")
    with pytest.raises(WsclocError, match="NeRF configuration: unknown key.*learning_rate"):
        make_config("tiny", learning_rate=1.0)


# -- the stage on a run directory, the commands and the rendering API ---------------------------


@pytest.fixture(scope="module")
def labelled_run(tiny_preset_run, tmp_path_factory):
    run = tmp_path_factory.mktemp("nerf_run") / "run"
    shutil.copytree(tiny_preset_run, run)  # the tests here label it and train on it
    return run


def test_nerf_without_labels_is_an_error(labelled_run, capsys):
    from wscloc.cli import main

    assert main(["nerf", str(labelled_run), "--preset", "tiny", "--steps", "2", "--quiet"]) == 2
    assert "no initial labels" in capsys.readouterr().err


def test_nerf_stage_and_render(labelled_run, tmp_path, capsys):
    from wscloc.cli import main
    from wscloc.nerf.api import NerfRenderer, load_pose_renderer

    run = labelled_run
    assert main(["label", str(run), "--init", "noisy"]) == 0
    args = ["nerf", str(run), "--preset", "tiny", "--steps", "12", "--quiet", "--set", "checkpoint_every=6",
            "--max-test-views", "2"]
    assert main(args) == 0
    refined = run / "labels" / "refined"
    for f in ("cameras.txt", "images.txt", "points3D.txt", "quality.json", "labels.json", "wscloc.json"):
        assert (refined / f).is_file(), f
    metrics = json.loads((run / "nerf" / "metrics.json").read_text())
    assert metrics["steps"] == 12 and math.isfinite(metrics["train_views"]["psnr_mean"])
    assert "test_views" in metrics and len(metrics["test_views"]["psnr"]) == 2
    assert {"initial", "refined"} <= set(metrics["label_quality"])
    from wscloc.formats.colmap import read_colmap_poses

    poses = read_colmap_poses(refined)
    frames = [f for f in __import__("wscloc.run_dir", fromlist=["RunDir"]).RunDir(run).frames("train")]
    assert set(poses) == {f.name for f in frames}
    # rerun: already trained, resumes at the end; a changed option is refused
    assert main(args) == 0
    assert main(args[:-2] + ["--set", "lr_rho=0.5", "--max-test-views", "2"]) == 2
    assert "different configuration" in capsys.readouterr().err

    r = NerfRenderer.load(run, device="cpu")
    name = r.names[1]
    intr = frames[1].intrinsics
    out = r.render(np.stack([r.refined_c2w(name)] * 2), intr, [r.codes_for_frame(name), r.codes_between(r.names[0], name, 0.5)])
    assert out.rgb.shape == (2, intr.height, intr.width, 3) and out.depth.shape == (2, intr.height, intr.width)
    assert np.all((out.rgb >= 0) & (out.rgb <= 1))
    c2w = torch.tensor(r.refined_c2w(name)[None], requires_grad=True)
    uv = torch.tensor([[[10.0, 12.0], [30.0, 20.0]]], dtype=torch.float64)
    d = r.depth_at(c2w, uv, intr, r.codes_for_frame(name), min_opacity=0.0)
    assert d.shape == (1, 2)
    d.sum().backward()
    assert torch.all(torch.isfinite(c2w.grad)) and c2w.grad.abs().sum() > 0
    img = np.zeros((10, 10, 3), np.uint8)
    codes = r.codes_from_image(img, like_frame=name)
    assert codes.histogram[0] == 100
    pr = load_pose_renderer(run)
    assert pr.render_rgb(torch.tensor(r.refined_c2w(name)[None]), intr, [name]).shape == (1, intr.height, intr.width, 3)

    out_dir = tmp_path / "renders"
    assert main(["render", str(run), "--frame", name, "--out", str(out_dir)]) == 0
    stem = name.replace("/", "_")
    for suffix in (".png", ".depth.png", ".depth_vis.png"):
        assert (out_dir / (stem + suffix)).is_file()
    from wscloc.geometry import matrix_to_quat_wxyz

    P = r.refined_c2w(name)
    Rcw = P[:3, :3].T
    q, t = matrix_to_quat_wxyz(Rcw), -Rcw @ P[:3, 3]
    (tmp_path / "poses.txt").write_text("novel " + " ".join(map(str, [*q, *t])) + "\n")
    assert main(["render", str(run), "--pose", str(tmp_path / "poses.txt"), "--out", str(out_dir), "--width", "32"]) == 0
    from wscloc.io import read_image

    assert read_image(out_dir / "novel.png").shape == (24, 32, 3)
    (tmp_path / "bad.txt").write_text("novel 1 0 0\n")
    assert main(["render", str(run), "--pose", str(tmp_path / "bad.txt")]) == 2
    # the frame's own pose given with --pose renders the --frame image (the frame is its own
    # nearest, so its codes are used); another frame's pose renders another image
    from wscloc.io import read_depth_png

    P0 = r.refined_c2w(r.names[0])
    R0 = P0[:3, :3].T
    with (tmp_path / "poses.txt").open("a") as f:
        f.write("other " + " ".join(map(str, [*matrix_to_quat_wxyz(R0), *(-R0 @ P0[:3, 3])])) + "\n")
    both = tmp_path / "both"
    assert main(["render", str(run), "--frame", name, "--pose", str(tmp_path / "poses.txt"), "--out", str(both),
                 "--width", "32"]) == 0
    rgb = {s: read_image(both / f"{s}.png").astype(int) for s in (stem, "novel", "other")}
    depth = {s: read_depth_png(both / f"{s}.depth.png") for s in (stem, "novel", "other")}
    assert rgb[stem].shape == (24, 32, 3) and np.abs(rgb["novel"] - rgb[stem]).max() <= 1
    np.testing.assert_allclose(depth["novel"], depth[stem], atol=1e-3)  # the PNG's 1/1000 steps
    # a few training steps give a nearly flat field: the other view differs, but not by much
    assert np.abs(rgb["other"] - rgb[stem]).mean() > 0.5 and np.nanmean(np.abs(depth["other"] - depth[stem])) > 1e-3


def test_aligned_errors_fit_leaves_out_flagged_frames():
    """One far-off frame must not tilt the alignment of all the others when it is left out of
    the fit (the trainer leaves out interpolated labels): the others come out exact."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(3)
    gt = np.tile(np.eye(4), (12, 1, 1))
    gt[:, :3, :3] = Rotation.random(12, random_state=4).as_matrix()
    gt[:, :3, 3] = rng.normal(size=(12, 3))
    # labels: ground truth in another frame (scale 2.5, rotated, shifted); frame 0 far off
    s, R, t = 2.5, Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix(), np.array([1.0, -2.0, 0.5])
    est = gt.copy()
    est[:, :3, :3] = R @ gt[:, :3, :3]
    est[:, :3, 3] = s * gt[:, :3, 3] @ R.T + t
    est[0, :3, 3] += 10.0
    fit = np.ones(12, bool)
    fit[0] = False
    e = aligned_pose_errors(est, gt, fit_mask=fit)
    assert max(e["trans_err"][1:]) < 1e-9 and max(e["rot_err_deg"][1:]) < 1e-6
    assert e["trans_err"][0] == pytest.approx(10.0 * np.sqrt(3) / s, rel=1e-6)
    assert math.isclose(e["sim3"][0], 1 / s, rel_tol=1e-9)
    skewed = aligned_pose_errors(est, gt)  # fitted on all: the outlier moves every frame
    assert np.median(skewed["trans_err"][1:]) > 0.1


def test_evaluation_width_downsamples_image_and_camera_together():
    from wscloc.geometry.camera import Intrinsics
    from wscloc.nerf.evaluation import _at_width

    img = np.zeros((240, 320, 3), np.uint8)
    img[:, 160:] = 200  # right half bright: area averaging keeps the split at the same place
    K = Intrinsics(width=320, height=240, fx=300.0, fy=300.0, cx=159.5, cy=119.5)
    small, k2 = _at_width(img, K, 160)
    assert small.shape == (120, 160, 3) and (k2.width, k2.height) == (160, 120)
    assert k2.fx == pytest.approx(150.0) and k2.cx == pytest.approx(79.5)  # pixel-centre convention
    assert small[:, :80].max() == 0 and small[:, 80:].min() == 200
    same, k3 = _at_width(img, K, 0)
    assert same is img and k3 is K
    assert _at_width(img, K, 640)[0] is img  # never upsampled


def test_all_finite_fused_check():
    from wscloc.nerf.trainer import _all_finite

    ok = [torch.ones(3, 4), torch.full((1000,), 3e38)]  # the fp32 sum would overflow; float64 does not
    assert _all_finite(ok) and _all_finite([])
    for bad in (float("nan"), float("inf"), -float("inf")):
        t = torch.zeros(5)
        t[3] = bad
        assert not _all_finite(ok + [t])


def test_config_loads_a_config_json_with_the_retired_eval_every():
    cfg = make_config("tiny")
    d = cfg.to_dict()
    assert "eval_every" not in d
    old = dict(d, eval_every=10_000)  # a config.json written while the setting existed
    assert NerfConfig.from_dict(old) == cfg
    assert NerfConfig.from_dict(old).trajectory_dict() == cfg.trajectory_dict()


def test_pick_device(monkeypatch):
    from wscloc.device import pick_device

    for name in (None, "", "auto"):
        assert pick_device(name).type == ("cuda" if torch.cuda.is_available() else "cpu")
    assert pick_device("cpu") == torch.device("cpu")
    with pytest.raises(WsclocError, match="'gpu0'"):
        pick_device("gpu0")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert pick_device().type == "cpu"
    with pytest.raises(WsclocError, match="'cuda:1'.*CUDA is not available"):
        pick_device("cuda:1")


def test_adam_is_fused_with_torch_adams_updates_and_resumes_its_state():
    """The trainers' optimizer: fused where it can be, the same updates as torch's Adam, and it
    continues from a plain Adam's state dict (a checkpoint written before it existed)."""
    from wscloc.device import adam

    torch.manual_seed(0)
    w0 = torch.randn(50, 7)
    target = torch.randn(50, 7)

    def steps(opt, w, n):
        for _ in range(n):
            opt.zero_grad()
            ((w - target) ** 2 * torch.arange(1.0, 8.0)).sum().backward()
            opt.step()

    a = w0.clone().requires_grad_(True)
    fused = adam([a], lr=1e-2, weight_decay=1e-3)
    assert fused.param_groups[0]["fused"]
    b = w0.clone().requires_grad_(True)
    plain = torch.optim.Adam([b], lr=1e-2, weight_decay=1e-3)
    steps(fused, a, 5)
    steps(plain, b, 5)
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    c = b.detach().clone().requires_grad_(True)
    resumed = adam([c], lr=1e-2, weight_decay=1e-3)
    resumed.load_state_dict(copy.deepcopy(plain.state_dict()))  # (as from a file: no shared moments)
    steps(plain, b, 5)
    steps(resumed, c, 5)
    torch.testing.assert_close(b, c, rtol=1e-5, atol=1e-6)
    assert float((b - w0).abs().max()) > 0.05  # it moved
    # parameter groups as dicts too
    assert adam([{"params": [torch.zeros(3, requires_grad=True)], "lr": 1.0}]).param_groups[0]["fused"]


@pytest.mark.parametrize("resolution", [64, 300])
def test_occupancy_cell_index_is_each_axis_cell_and_inside_only_in_the_cube(resolution):
    from wscloc.nerf.occupancy import OccupancyConfig, OccupancyGrid

    grid = OccupancyGrid(OccupancyConfig(resolution=resolution))
    g = torch.Generator().manual_seed(0)
    edges = torch.tensor([-1.0, 1.0, 0.0, 1.0 - 1e-7, -1.0 + 1e-7, 1.0 + 1e-6, -1.5])
    x = torch.cat([torch.rand(20000, 3, generator=g) * 2.4 - 1.2,
                   edges[torch.randint(0, len(edges), (2000, 3), generator=g)]])
    idx, inside = grid.cell_index(x)
    ijk = [min(max(math.floor((float(v) + 1.0) * (0.5 * resolution)), 0), resolution - 1) for v in x.reshape(-1)]
    ijk = torch.tensor(ijk).reshape(-1, 3)
    assert torch.equal(idx, (ijk[:, 2] * resolution + ijk[:, 1]) * resolution + ijk[:, 0])
    assert torch.equal(inside, (x.abs() <= 1.0).all(-1))
    assert idx.max() == resolution ** 3 - 1 and idx.min() == 0  # the corners are cells of the grid
