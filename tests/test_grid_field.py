"""The fast grid field backend and occupancy-grid rendering (issue 7)."""

from __future__ import annotations

import math

import pytest
import torch

from wscloc.errors import WsclocError
from wscloc.nerf.encodings import coarse_to_fine_weights
from wscloc.nerf.field import CoarseOutput, FieldOutput, FieldSpec, RadianceField, build_field
from wscloc.nerf.grid_field import GridField, GridFieldConfig, dense_lookup, plane_lookup
from wscloc.nerf.occupancy import (OccupancyConfig, OccupancyGrid, march, ray_cube_interval, render_rays_auto,
                                   render_rays_occupancy)
from wscloc.nerf.render import Rays

TINY = dict(dense_resolutions=(4, 8), dense_features=2, plane_resolutions=(8, 16), plane_features=2, hidden=16,
            geo_features=7, colour_depth=1, transient_depth=1, dir_freqs=2, occupancy_resolution=8)


def tiny_field(spec: FieldSpec | None = None, **over) -> GridField:
    torch.manual_seed(0)
    return GridField(spec or FieldSpec(appearance_dim=4, transient_dim=3, time_dim=2), GridFieldConfig(**{**TINY, **over}))


def inputs(n: int, spec: FieldSpec, lo: float = -1.2, hi: float = 1.2, dtype=torch.float32, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    x = (torch.rand(n, 3, generator=g, dtype=dtype) * (hi - lo) + lo)
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=dtype), dim=-1)
    app = torch.randn(n, spec.appearance_dim, generator=g, dtype=dtype)
    trn = torch.randn(n, spec.transient_dim, generator=g, dtype=dtype)
    tim = torch.randn(n, spec.time_dim, generator=g, dtype=dtype)
    return x, d, app, trn, tim


# -- the field -----------------------------------------------------------------------------------


def test_outputs_shapes_finite_and_zero_outside():
    f = tiny_field()
    x, d, app, trn, tim = inputs(500, f.spec)
    out = f(x, d, app, trn, tim, progress=0.3)
    assert isinstance(out, FieldOutput)
    for name, shape in (("sigma", (500,)), ("rgb", (500, 3)), ("transient_sigma", (500,)),
                        ("transient_rgb", (500, 3)), ("transient_beta", (500,))):
        v = getattr(out, name)
        assert v.shape == shape and v.dtype == torch.float32 and torch.isfinite(v).all(), name
    assert (out.sigma >= 0).all() and (out.transient_sigma >= 0).all() and (out.transient_beta >= 0).all()
    assert ((out.rgb >= 0) & (out.rgb <= 1)).all()
    outside = (x.abs() > 1).any(-1)
    assert outside.any() and (out.sigma[outside] == 0).all() and (out.sigma[~outside] > 0).all()
    # density() and coarse() are the same static density; no coarse colour (shared base network)
    assert torch.allclose(f.density(x, 0.3), out.sigma)
    co = f.coarse(x, d, app, tim, 0.3)
    assert isinstance(co, CoarseOutput) and co.rgb is None and torch.allclose(co.sigma, out.sigma)
    static = f(x, d, app, trn, tim, progress=None, with_transient=False)
    assert static.transient_sigma is None and static.transient_rgb is None and static.transient_beta is None


def test_registry_config_roundtrip_and_bad_options():
    spec = FieldSpec(appearance_dim=4, transient_dim=0, time_dim=0, transient=False)
    f = build_field("grid", spec, TINY)
    assert isinstance(f, GridField) and f.transient_mlp is None
    cfg = f.config()
    assert cfg["backend"] == "grid"
    g = build_field(cfg["backend"], FieldSpec.from_dict(cfg["spec"]), cfg["grid"])
    assert g.config() == cfg
    g.load_state_dict(f.state_dict())  # same layout, occupancy buffers included
    assert "occupancy.mask" in f.state_dict()
    x, d, app, trn, tim = inputs(50, spec)
    assert f(x, d, app, trn, tim).transient_sigma is None
    with pytest.raises(WsclocError, match="depth"):
        build_field("grid", spec, {"depth": 4, "width": 64})
    with pytest.raises(WsclocError):
        build_field("grid", spec, {"interpolation": "cubic"})


def test_atlas_lookup_equals_native_trilinear_values_and_gradients():
    g = torch.Generator().manual_seed(3)
    grid = torch.randn(3, 6, 6, 6, dtype=torch.float64, generator=g, requires_grad=True)
    x = (torch.rand(200, 3, dtype=torch.float64, generator=g) * 2 - 1).requires_grad_()
    a = dense_lookup(grid, x, atlas=True)
    b = dense_lookup(grid, x, atlas=False)
    assert torch.allclose(a, b, atol=1e-12)
    w = torch.randn_like(a)
    ga = torch.autograd.grad((a * w).sum(), (grid, x))
    gb = torch.autograd.grad((b * w).sum(), (grid, x))
    for u, v in zip(ga, gb):
        assert torch.allclose(u, v, atol=1e-10)
    # exact at grid nodes: node (i, j, k) -> grid[:, k, j, i]
    node = torch.tensor([[-1.0, -1.0 + 2 * 2 / 5, 1.0]], dtype=torch.float64)
    assert torch.allclose(dense_lookup(grid, node, True)[:, 0], grid[:, 5, 2, 0])
    planes = torch.randn(3, 2, 6, 6, dtype=torch.float64, generator=g)
    p = plane_lookup(planes, node)  # xy at (x=0, y=2), xz at (x=0, z=5), yz at (y=2, z=5)
    assert torch.allclose(p[:, :, 0], torch.stack([planes[0, :, 2, 0], planes[1, :, 5, 0], planes[2, :, 5, 2]]))


def test_gradients_reach_x_finite_differences():
    f = tiny_field().double()
    x, d, app, trn, tim = inputs(6, f.spec, lo=-0.9, hi=0.9, dtype=torch.float64, seed=5)
    x.requires_grad_(True)
    d.requires_grad_(True)

    def fn(xx, dd):
        o = f(xx, dd, app, trn, tim, progress=0.35)
        return o.sigma, o.rgb, o.transient_sigma, o.transient_beta

    assert torch.autograd.gradcheck(fn, (x, d), eps=1e-6, atol=1e-5, rtol=1e-4)
    g = torch.autograd.grad(f.density(x, 1.0).sum(), x)[0]
    assert torch.isfinite(g).all() and g.abs().sum() > 0


def test_coarse_to_fine_level_weights_at_progress_0_mid_1():
    f = tiny_field(base_levels=1)  # 4 levels: 1 always on, 3 annealed over c2f_range (0.1, 0.5)
    lw = f._level_weights
    assert torch.equal(lw(0.0), torch.tensor([1.0, 0.0, 0.0, 0.0]))
    assert torch.equal(lw(0.1), torch.tensor([1.0, 0.0, 0.0, 0.0]))
    mid = 0.1 + 0.4 * 0.5  # alpha = 3 / 2
    assert torch.allclose(lw(mid), torch.cat([torch.ones(1), coarse_to_fine_weights(1.5, 3)]))
    assert torch.allclose(lw(mid), torch.tensor([1.0, 1.0, 0.5, 0.0]))
    assert torch.equal(lw(1.0), torch.ones(4)) and torch.equal(lw(None), torch.ones(4))
    off = tiny_field(FieldSpec(appearance_dim=0, transient_dim=0, time_dim=0, transient=False, coarse_to_fine=False))
    assert torch.equal(off._level_weights(0.0), torch.ones(4))

    # behaviour: at progress 0 the finest level neither changes the output nor gets gradient
    x, d, app, trn, tim = inputs(300, f.spec, lo=-0.95, hi=0.95)
    finest = f.encoding.planes[-1]
    sig0 = f.density(x, 0.0)
    with torch.no_grad():
        finest.add_(torch.randn_like(finest))
    assert torch.equal(f.density(x, 0.0), sig0)
    assert not torch.equal(f.density(x, 1.0), sig0)
    for p, expect_zero in ((0.0, True), (mid, True), (0.45, False), (1.0, False)):
        f.zero_grad()
        f(x, d, app, trn, tim, progress=p).rgb.sum().backward()
        gz = finest.grad is None or float(finest.grad.abs().sum()) == 0.0
        assert gz == expect_zero, p
        assert float(f.encoding.dense[0].grad.abs().sum()) > 0  # the base level always learns


def test_fits_a_known_3d_signal_quickly():
    torch.manual_seed(0)
    spec = FieldSpec(appearance_dim=0, transient_dim=0, time_dim=0, transient=False)
    f = GridField(spec, GridFieldConfig(dense_resolutions=(8, 16), dense_features=4, plane_resolutions=(32,),
                                        plane_features=4, hidden=32, occupancy_resolution=0))
    opt = torch.optim.Adam(f.parameters(), lr=1e-3)  # the trainer's lr_field; the field scales it

    def target(x):  # smooth colour field and a density bump
        rgb = 0.5 + 0.4 * torch.stack([torch.sin(3 * x[:, 0]), torch.cos(2 * x[:, 1] + x[:, 2]), x[:, 2] * x[:, 0]], -1)
        sigma = 5.0 * torch.exp(-4.0 * (x ** 2).sum(-1))
        return rgb, sigma

    g = torch.Generator().manual_seed(0)
    xt = torch.rand(2048, 3, generator=g) * 2 - 1
    dt = torch.nn.functional.normalize(torch.ones(2048, 3), dim=-1)
    e = torch.zeros(2048, 0)
    rgb_t, sig_t = target(xt)
    for _ in range(150):
        x = torch.rand(2048, 3, generator=g) * 2 - 1
        rgb, sig = target(x)
        out = f(x, dt, e, e, e, progress=None)
        loss = ((out.rgb - rgb) ** 2).mean() + ((torch.log1p(out.sigma) - torch.log1p(sig)) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        out = f(xt, dt, e, e, e)
        mse = float(((out.rgb - rgb_t) ** 2).mean())
        rel = float(((out.sigma - sig_t).abs() / (sig_t + 0.1)).median())
    assert -10 * math.log10(mse) > 30.0, mse  # held-out points
    assert rel < 0.1, rel


def test_bf16_mlps_stay_close_to_fp32():
    f32 = tiny_field()
    fb = tiny_field(mlp_dtype="bfloat16")
    fb.load_state_dict(f32.state_dict())
    x, d, app, trn, tim = inputs(200, f32.spec, lo=-0.9, hi=0.9)
    a, b = f32(x, d, app, trn, tim), fb(x, d, app, trn, tim)
    assert b.rgb.dtype == torch.float32 and b.sigma.dtype == torch.float32
    assert (a.rgb - b.rgb).abs().max() < 0.02
    assert ((a.sigma - b.sigma).abs() / a.sigma).max() < 0.05


# -- occupancy grid and rendering ------------------------------------------------------------------


class BlobField(RadianceField):
    """Analytic toy field: density ``a`` inside a ball (smooth edge), colour a smooth function of
    x; no transient head."""

    backend_name = "blob"

    def __init__(self, centre=(0.2, -0.1, 0.0), radius=0.4, a=30.0, sharp=40.0):
        super().__init__()
        self.spec = FieldSpec(appearance_dim=0, transient_dim=0, time_dim=0, transient=False)
        self.w = torch.nn.Parameter(torch.tensor([[1.0, -2.0, 0.5], [0.3, 1.0, -1.0], [-0.7, 0.2, 1.5]]))
        self.register_buffer("c", torch.tensor(centre))
        self.radius, self.a, self.sharp = radius, a, sharp
        self.calls = 0

    def density(self, x, progress=None):
        self.calls += x.shape[0]
        r = (x - self.c.to(x.dtype)).norm(dim=-1)
        return self.a * torch.sigmoid(self.sharp * (self.radius - r))

    def coarse(self, x, dirs, appearance, time_code, progress=None):
        return CoarseOutput(self.density(x, progress))

    def forward(self, x, dirs, appearance, transient, time_code, progress=None, with_transient=True):
        return FieldOutput(sigma=self.density(x, progress), rgb=torch.sigmoid(x @ self.w.to(x.dtype)))


def make_rays(n: int, seed: int = 0, dtype=torch.float32, far: float = 3.0) -> Rays:
    g = torch.Generator().manual_seed(seed)
    o = torch.tensor([-0.2, 0.1, -0.9], dtype=dtype) + 0.05 * torch.randn(n, 3, generator=g, dtype=dtype)
    target = torch.tensor([0.2, -0.1, 0.0], dtype=dtype) + 0.35 * torch.randn(n, 3, generator=g, dtype=dtype)
    d = target - o
    d = d / d.norm(dim=-1, keepdim=True) * 1.3  # not unit: a sim(3) camera's s R d_cam
    e = torch.zeros(n, 0, dtype=dtype)
    return Rays(o, d, torch.ones(n, dtype=dtype), torch.full((n,), 0.01, dtype=dtype),
                torch.full((n,), far, dtype=dtype), e, e, e)


def test_ray_cube_interval():
    o = torch.tensor([[-3.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 5.0, 0.0]])
    d = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 2.0], [1.0, 0.0, 0.0]])
    t0, t1 = ray_cube_interval(o, d)
    assert torch.allclose(t0[:2], torch.tensor([2.0, -0.5])) and torch.allclose(t1[:2], torch.tensor([4.0, 0.5]))
    assert t0[2] > t1[2]  # misses


def test_occupancy_marks_empty_space_empty():
    field = BlobField()
    occ = OccupancyGrid(OccupancyConfig(resolution=16, dilate=0))
    assert not occ.active and occ.occupied_fraction() == 1.0
    occ.update(field.density)
    assert occ.active
    centres = occ.cell_centres().reshape(16, 16, 16, 3)
    dist = (centres - field.c).norm(dim=-1)
    cell_diag = math.sqrt(3) * 2 / 16
    far_out = dist > field.radius + cell_diag
    deep_in = dist < field.radius - cell_diag
    assert not occ.mask[far_out].any()
    assert occ.mask[deep_in].all()
    assert 0.02 < occ.occupied_fraction() < 0.2  # ball volume / cube volume = 0.034
    # decay: after the density vanishes the cells empty out within a few updates
    field.a = 0.0
    for _ in range(3):
        occ.update(field.density)
    assert occ.occupied_fraction() < 0.2
    # point lookup agrees with the mask; outside the cube is never occupied
    p = torch.tensor([[0.2, -0.1, 0.0], [0.9, 0.9, 0.9], [1.5, 0.0, 0.0]])
    fresh = OccupancyGrid(OccupancyConfig(resolution=16, dilate=0))
    fresh.update(BlobField().density)
    assert fresh.occupied(p).tolist() == [True, False, False]
    # dilation grows the occupied set by one cell in every direction
    grown = OccupancyGrid(OccupancyConfig(resolution=16, dilate=1))
    grown.update(BlobField().density)
    assert (grown.mask >= fresh.mask).all() and grown.occupied_fraction() > fresh.occupied_fraction()
    near_shell = (dist > field.radius) & (dist < field.radius + 2 / 16)
    assert grown.mask[near_shell].all()


def test_skipping_gives_the_same_render_as_no_skipping():
    field = BlobField(sharp=200.0)  # a solid ball: no long low-density tail below the threshold
    rays = make_rays(64)
    occ = OccupancyGrid(OccupancyConfig(resolution=32))
    occ.update(field.density)
    kw = dict(candidates=256, max_samples=256, termination=0.0)
    field.calls = 0
    full = render_rays_occupancy(field, rays, occupancy=None, **kw)
    n_full = field.calls
    field.calls = 0
    skip = render_rays_occupancy(field, rays, occupancy=occ, **kw)
    n_skip = field.calls
    assert n_skip < 0.5 * n_full  # most of each ray is empty
    assert torch.allclose(skip.rgb, full.rgb, atol=2e-4)
    assert torch.allclose(skip.opacity, full.opacity, atol=2e-4)
    assert torch.allclose(skip.depth, full.depth, atol=2e-3)
    assert full.opacity.max() > 0.9 and full.opacity.min() < 0.5  # some rays hit, some graze
    # early ray termination: fewer evaluations, same image to about the threshold
    field.calls = 0
    term = render_rays_occupancy(field, rays, occupancy=occ, candidates=256, max_samples=256, termination=1e-3, chunk=8)
    assert field.calls < n_skip
    assert torch.allclose(term.rgb, full.rgb, atol=3e-3)
    assert torch.allclose(term.opacity, full.opacity, atol=3e-3)


def test_occupancy_renderer_matches_closed_form_slab_opacity_and_budget():
    class Slab(BlobField):
        def density(self, x, progress=None):
            return torch.where((x[:, 2] > 0.0) & (x[:, 2] < 0.5), torch.full_like(x[:, 0], 2.0), torch.zeros_like(x[:, 0]))

    field = Slab()
    n = 16
    o = torch.zeros(n, 3)
    o[:, 2] = -0.8
    d = torch.nn.functional.normalize(torch.cat([0.3 * torch.randn(n, 2), torch.ones(n, 1)], -1), dim=-1) * 0.7
    e = torch.zeros(n, 0)
    rays = Rays(o, d, torch.ones(n), torch.zeros(n), torch.full((n,), 10.0), e, e, e)
    cos = (d[:, 2] / d.norm(dim=-1))
    expect = 1 - torch.exp(-2.0 * 0.5 / cos)  # path length in the slab is 0.5 / cos
    occ = OccupancyGrid(OccupancyConfig(resolution=32))
    occ.update(field.density)
    out = render_rays_occupancy(field, rays, occupancy=occ, candidates=2048, max_samples=4096, termination=0.0)
    assert torch.allclose(out.opacity, expect, atol=3e-3)
    # with a budget of 16 samples per ray (strided, larger steps) the integral still holds
    stats = {}
    capped = render_rays_occupancy(field, rays, occupancy=None, candidates=2048, max_samples=16, fine_samples=0,
                                   termination=0.0, stats=stats)
    assert stats["samples"] <= 16 * n
    assert torch.allclose(capped.opacity, expect, atol=0.06)
    refined = render_rays_occupancy(field, rays, occupancy=None, candidates=2048, max_samples=16, fine_samples=32,
                                    termination=0.0, stats=stats)
    assert stats["samples"] <= 48 * n
    assert torch.allclose(refined.opacity, expect, atol=0.02)


def test_pose_gradients_through_the_occupancy_renderer():
    field = BlobField().double()
    rays = make_rays(5, seed=2, dtype=torch.float64, far=0.9)  # rays end inside the cube: z fixed

    def fn(o, d):
        rr = Rays(o, d, rays.scale, rays.near, rays.far, rays.appearance, rays.transient, rays.time_code)
        out = render_rays_occupancy(field, rr, occupancy=None, candidates=64, max_samples=64, termination=0.0)
        return out.rgb, out.depth

    o = rays.origins.clone().requires_grad_()
    d = rays.dirs.clone().requires_grad_()
    assert torch.autograd.gradcheck(fn, (o, d), eps=1e-6, atol=1e-5, rtol=1e-4)


def test_render_auto_updates_on_schedule_and_is_deterministic():
    spec = FieldSpec(appearance_dim=0, transient_dim=0, time_dim=0, transient=False)
    f = tiny_field(spec, occupancy_options=dict(warmup=2, update_every=3, candidates=32, max_samples=16))
    rays = make_rays(32)
    g = torch.Generator().manual_seed(0)
    for i in range(6):
        out = render_rays_auto(f, rays, 8, 8, progress=0.2, perturb=True, generator=g)
        out.rgb.sum().backward()
    assert int(f.occupancy.renders) == 6 and int(f.occupancy.updates) == 2  # renders 2 and 5
    assert out.rgb_coarse is None and out.rgb.shape == (32, 3) and out.depth.shape == (32,)
    with torch.no_grad():  # inference renders do not advance the schedule
        render_rays_auto(f, rays, 8, 8)
    assert int(f.occupancy.renders) == 6
    g2 = tiny_field(spec, occupancy_options=dict(warmup=2, update_every=3, candidates=32, max_samples=16))
    g2.load_state_dict(f.state_dict())
    f.occupancy.update_from_field(f, 0.5)
    g2.occupancy.update_from_field(g2, 0.5)
    assert torch.equal(f.occupancy.mask, g2.occupancy.mask)
    assert torch.equal(f.occupancy.estimate, g2.occupancy.estimate)
    # without an occupancy grid the call falls through to the hierarchical renderer
    h = tiny_field(spec, occupancy_resolution=0)
    out = render_rays_auto(h, rays, 8, 8, progress=0.5)
    assert out.rgb.shape == (32, 3) and torch.isfinite(out.rgb).all()


def test_march_keeps_only_occupied_candidates_in_order():
    occ = OccupancyGrid(OccupancyConfig(resolution=8))
    occ.update(BlobField().density)
    rays = make_rays(20)
    m = march(occ, rays.origins, rays.dirs, rays.near, rays.far, 128, 1000, False, None)
    x = rays.origins[m.ray] + m.z[:, None] * rays.dirs[m.ray]
    assert occ.occupied(x).all()
    same_ray = m.ray[1:] == m.ray[:-1]
    assert (m.z[1:][same_ray] > m.z[:-1][same_ray]).all()
    assert (m.col[1:][same_ray] == m.col[:-1][same_ray] + 1).all()


def test_per_ray_codes_give_the_same_outputs_as_per_sample_codes():
    f = tiny_field()
    g = torch.Generator().manual_seed(7)
    r, n = 5, 40
    ray = torch.randint(0, r, (n,), generator=g)
    x = torch.rand(n, 3, generator=g) * 1.8 - 0.9
    d = torch.nn.functional.normalize(torch.randn(r, 3, generator=g), dim=-1)
    app, trn, tim = (torch.randn(r, k, generator=g) for k in (4, 3, 2))
    a = f(x, d[ray], app[ray], trn[ray], tim[ray], progress=0.4)
    b = f(x, d, app, trn, tim, progress=0.4, ray_index=ray)
    for k in ("sigma", "rgb", "transient_sigma", "transient_rgb", "transient_beta"):
        assert torch.allclose(getattr(a, k), getattr(b, k), atol=1e-6), k


def test_over_budget_rays_are_refined_hierarchically():
    field = BlobField(sharp=200.0)
    rays = make_rays(48, seed=3)
    exact = render_rays_occupancy(field, rays, occupancy=None, candidates=1024, max_samples=1024, termination=0.0)
    st_strided, st_fine = {}, {}
    strided = render_rays_occupancy(field, rays, occupancy=None, candidates=1024, max_samples=16, fine_samples=0,
                                    termination=0.0, stats=st_strided)
    fine = render_rays_occupancy(field, rays, occupancy=None, candidates=1024, max_samples=16, fine_samples=32,
                                 termination=0.0, stats=st_fine)
    assert st_strided["samples"] <= 16 * 48 and st_fine["samples"] <= 48 * 48 and st_fine["proposals"] > 0
    err_strided = (strided.rgb - exact.rgb).abs().max()
    err_fine = (fine.rgb - exact.rgb).abs().max()
    assert err_fine < 0.1 * err_strided
    assert err_fine < 5e-3 and (fine.opacity - exact.opacity).abs().max() < 5e-3
    hit = exact.opacity > 0.5
    assert hit.sum() > 10 and (fine.depth - exact.depth)[hit].abs().max() < 5e-3


def test_regularization_sparsity_and_tv_are_deterministic_and_differentiable():
    f = tiny_field(tv_weight=0.5)
    a = f.regularization()
    assert a.ndim == 0 and torch.isfinite(a) and a > 0
    a.backward()
    assert f.encoding.dense[0].grad is not None and f.encoding.planes[-1].grad.abs().sum() > 0
    g = tiny_field(tv_weight=0.5)
    assert torch.allclose(g.regularization(), a)  # same counter, same points
    assert int(f.regularization_calls) == 1 and "regularization_calls" in f.state_dict()
    # the sparsity term is log(1 + 2 sigma^2) averaged over the points: zero for an empty field
    h = tiny_field(tv_weight=0.0, density_bias=-30.0)
    assert float(h.regularization().detach()) < 1e-6


def test_distortion_closed_form_and_its_gradient_joins_the_loss():
    from wscloc.nerf.losses import distortion

    w = torch.tensor([[0.5, 0.5, 0.0], [1.0, 0.0, 0.0]])
    t = torch.tensor([[0.0, 1.0, 5.0], [2.0, 3.0, 4.0]])
    delta = torch.tensor([[0.0, 0.0, 1.0], [0.3, 0.1, 0.1]])
    # ray 0: 2 * 0.5 * 0.5 * |0 - 1| = 0.5; ray 1: one interval, 1/3 * 1 * 0.3 = 0.1
    assert torch.allclose(distortion(w, t, delta), torch.tensor(0.3))
    brute = sum(float(w[0, i] * w[0, j] * (t[0, i] - t[0, j]).abs()) for i in range(3) for j in range(3))
    assert math.isclose(brute, 0.5)
    # the renderer adds weight * distortion to any loss built from out.rgb
    field = BlobField()
    rays = make_rays(16)
    kw = dict(occupancy=None, candidates=64, max_samples=64, termination=0.0)
    lam = 0.3
    out = render_rays_occupancy(field, rays, distortion_weight=lam, **kw)
    g_auto = torch.autograd.grad(out.rgb.square().sum(), field.w)[0]
    out2 = render_rays_occupancy(field, rays, distortion_weight=0.0, **kw)
    assert not hasattr(out2, "distortion") and torch.allclose(out.rgb, out2.rgb)
    g_plain = torch.autograd.grad(out2.rgb.square().sum(), field.w)[0]
    # BlobField's colour parameters do not change the weights: the prior adds nothing there
    assert torch.allclose(g_auto, g_plain)
    # ... but it does reach the density: compare with the explicit sum on a density parameter
    field.c.requires_grad_(True)
    out = render_rays_occupancy(field, rays, distortion_weight=lam, **kw)
    g_auto = torch.autograd.grad(out.rgb.square().sum(), field.c)[0]
    out2 = render_rays_occupancy(field, rays, distortion_weight=0.0, **kw)
    from wscloc.nerf.render import alpha_and_transmittance  # recompute the prior explicitly
    m = march(None, rays.origins, rays.dirs, rays.near, rays.far, 64, 64, False, None)
    x = rays.origins[m.ray] + m.z[:, None] * rays.dirs[m.ray]
    dn = rays.dirs.norm(dim=-1)
    pad = lambda v: torch.zeros(16, m.k, dtype=v.dtype).index_put((m.ray, m.col), v)
    delta = pad(m.dz * dn[m.ray])
    a, tr = alpha_and_transmittance(pad(field.density(x)), delta)
    explicit = out2.rgb.square().sum() + lam * distortion(a * tr, pad(m.z) * dn[:, None], delta)
    g_explicit = torch.autograd.grad(explicit, field.c)[0]
    assert torch.allclose(g_auto, g_explicit, rtol=1e-4, atol=1e-6) and g_auto.abs().sum() > 0
