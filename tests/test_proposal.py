"""Inference renders from a baked density lattice (wscloc.nerf.proposal)."""

from __future__ import annotations

import math

import pytest
import torch

from test_grid_field import BlobField, make_rays, tiny_field
from wscloc.errors import WsclocError
from wscloc.nerf.occupancy import OccupancyConfig, OccupancyGrid, render_rays_auto, render_rays_occupancy
from wscloc.nerf.proposal import BakedDensity, baked_density, render_rays_baked


class OccupiedBlob(BlobField):
    """The analytic ball with an occupancy grid fitted to it, taking per-ray codes as the grid
    field does (its colour depends on the position alone)."""

    accepts_ray_index = True

    def __init__(self, **kw):
        super().__init__(**kw)
        self.floater = 0.0
        self.occupancy = OccupancyGrid(OccupancyConfig(resolution=32))
        self.occupancy.update(self.density)

    def density(self, x, progress=None):
        # a floater far from the ball, switched on after the occupancy grid was fitted: in a
        # cell the grid marks empty, which training renders never sample
        sigma = super().density(x, progress)
        return sigma + self.floater * ((x - torch.tensor([0.2, -0.1, 0.75], dtype=x.dtype)).norm(dim=-1) < 0.1)

    def forward(self, x, dirs, appearance, transient, time_code, progress=None, with_transient=True, ray_index=None):
        return super().forward(x, dirs, appearance, transient, time_code, progress)


def test_lattice_holds_the_field_at_its_vertices_and_interpolates_the_log_between():
    field = BlobField(sharp=20.0)
    baked = BakedDensity(field, None, 17)
    lin = torch.linspace(-1.0, 1.0, 17)
    vertices = torch.stack([lin[[3, 8, 11]], lin[[5, 8, 2]], lin[[9, 8, 16]]], -1)
    # (densities below 1e-4 per unit are floored there: no proposal weight can tell them apart)
    assert torch.allclose(baked.density(vertices), field.density(vertices).clamp_min(1e-4), rtol=1e-3)
    # halfway between two neighbouring vertices along x: the geometric mean of their densities
    a, b = vertices[1], vertices[1] + torch.tensor([2.0 / 16, 0.0, 0.0])
    mid = baked.density(((a + b) / 2)[None])[0]
    expect = math.sqrt(float(field.density(a[None])[0]) * float(field.density(b[None])[0]))
    assert mid == pytest.approx(expect, rel=1e-4)
    # far from the ball the density is floored, not zero: every log is finite
    assert torch.isfinite(baked.log_sigma).all() and float(baked.density(torch.tensor([[0.95, 0.95, 0.95]]))) < 1e-3


def test_inference_render_matches_the_exact_render_with_a_sixth_of_the_samples():
    field = OccupiedBlob(sharp=200.0)
    rays = make_rays(64, seed=3)
    exact = render_rays_occupancy(field, rays, occupancy=None, candidates=1024, max_samples=1024, termination=0.0)
    stats: dict = {}
    fast = render_rays_baked(field, rays, BakedDensity(field, None, 64, field.occupancy), proposals=64, samples=16,
                             progress=None, stats=stats)
    assert stats["samples"] == 16 * 64 and stats["lattice_reads"] == 64 * 64 and stats["proposals"] == 0
    hit = exact.opacity > 0.5
    assert 10 < hit.sum() < 64  # some rays hit the ball, some miss it
    assert (fast.opacity - exact.opacity).abs().max() < 0.02
    assert (fast.rgb - exact.rgb).abs().max() < 0.02
    # depth of the ball's surface to a fraction of a lattice cell (2 / 64)
    assert (fast.depth - exact.depth)[hit].abs().max() < 0.005


def test_inference_render_skips_what_the_occupancy_grid_marks_empty():
    field = OccupiedBlob(sharp=200.0)
    n = 32
    o = torch.tensor([[0.2, -0.1, -0.95]]).expand(n, 3).clone()
    o[:, :2] += 0.02 * torch.randn(n, 2, generator=torch.Generator().manual_seed(0))
    d = torch.tensor([[0.0, 0.0, 1.0]]).expand(n, 3)
    e = torch.zeros(n, 0)
    from wscloc.nerf.render import Rays

    rays = Rays(o, d, torch.ones(n), torch.zeros(n), torch.full((n,), 3.0), e, e, e)
    before = render_rays_baked(field, rays, BakedDensity(field, None, 64, field.occupancy), 64, 16, None)
    field.floater = 50.0  # behind the ball along these rays, in cells marked empty
    baked = BakedDensity(field, None, 64, field.occupancy)
    after = render_rays_baked(field, rays, baked, 64, 16, None)
    trained = render_rays_occupancy(field, rays, termination=0.0)
    assert torch.allclose(after.rgb, before.rgb) and torch.allclose(after.depth, before.depth)
    assert torch.allclose(after.depth, trained.depth, atol=0.01)
    assert float(baked.density(torch.tensor([[0.2, -0.1, 0.75]]))) < 1e-3


def test_the_lattice_is_rebuilt_when_the_field_or_its_progress_changes():
    field = tiny_field()
    a = baked_density(field, 0.5, 9)
    assert baked_density(field, 0.5, 9) is a  # cached
    assert baked_density(field, 0.7, 9) is not a  # another coarse-to-fine progress
    b = baked_density(field, 0.7, 9)
    with torch.no_grad():
        field.geo[0].bias.add_(0.5)  # as an optimiser step does
    c = baked_density(field, 0.7, 9)
    assert c is not b and not torch.equal(c.log_sigma, b.log_sigma)


def test_only_gradient_free_inference_renders_read_the_lattice():
    field = tiny_field()
    field.eval()
    from wscloc.nerf.render import Rays

    n = 20
    g = torch.Generator().manual_seed(2)
    o = torch.rand(n, 3, generator=g) * 0.4 - 0.2
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
    codes = [torch.randn(n, k, generator=g) for k in (field.spec.appearance_dim, field.spec.transient_dim,
                                                      field.spec.time_dim)]
    rays = Rays(o, d, torch.ones(n), torch.full((n,), 0.05), torch.full((n,), 2.0), *codes)

    def render(**kw):
        render_rays_auto(field, rays, 0, 0, **kw)
        return field.occupancy.last_stats

    with torch.no_grad():
        assert render(inference=True)["lattice_reads"] == n * field.occupancy.cfg.inference_proposals
        assert render()["lattice_reads"] == 0  # a plain no-grad render samples as in training
        assert render(inference=True, perturb=True)["lattice_reads"] == 0  # stochastic: as in training
        field.occupancy.cfg.proposal_resolution = 0
        assert render(inference=True)["proposals"] > 0 and render(inference=True)["lattice_reads"] == 0
        field.occupancy.cfg.proposal_resolution = 16
    assert render(inference=True)["lattice_reads"] == 0  # gradients on and the field trainable
    for p in field.parameters():
        p.requires_grad_(False)
    assert render(inference=True)["lattice_reads"] > 0  # a frozen field: gradients reach the rays only


def test_pose_gradient_through_a_frozen_fields_baked_depth():
    # moving a camera forward along its ray by e brings a solid surface e closer: d depth / d
    # (origin . direction) = -1, through the field's densities at samples placed without gradient
    field = OccupiedBlob(sharp=40.0)
    for p in field.parameters():
        p.requires_grad_(False)
    field.occupancy.cfg.proposal_resolution = 64
    n = 8
    g = torch.Generator().manual_seed(0)
    o = (torch.tensor([[0.2, -0.1, -0.9]]) + 0.05 * torch.randn(n, 3, generator=g)).requires_grad_(True)
    d = torch.nn.functional.normalize(torch.tensor([[0.0, 0.0, 1.0]]) + 0.1 * torch.randn(n, 3, generator=g), dim=-1)
    e = torch.zeros(n, 0)
    from wscloc.nerf.render import Rays

    rays = Rays(o, d, torch.ones(n), torch.zeros(n), torch.full((n,), 3.0), e, e, e)
    out = render_rays_auto(field, rays, 0, 0, inference=True, coarse_only=True)
    assert field.occupancy.last_stats["lattice_reads"] > 0 and (out.opacity > 0.99).all()
    out.depth.sum().backward()
    along = (o.grad * d).sum(-1)
    assert torch.allclose(along, torch.full_like(along, -1.0), atol=0.08)


def test_bad_inference_budgets_are_refused():
    with pytest.raises(WsclocError, match="proposal_resolution"):
        OccupancyConfig(proposal_resolution=1)
    with pytest.raises(WsclocError, match="inference_samples"):
        OccupancyConfig(inference_samples=1)
