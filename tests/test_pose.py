"""WFT-Pose: regressors, losses, view synthesis, trainer, localization (tiny synthetic scene)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
import torchvision
from PIL import Image
from safetensors.torch import save_file
from torch.distributions import MultivariateNormal, kl_divergence

import wscloc.pose.train as train_mod
from wscloc.cli import main
from wscloc.errors import WsclocError
from wscloc.features import load_matches, save_matches
from wscloc.formats.colmap import write_colmap_text
from wscloc.geometry import (
    axis_angle_to_matrix,
    matrix_to_quat_wxyz,
    pose_errors,
    project_to_so3,
    rotation_angle,
    se3_exp,
)
from wscloc.io import read_image, read_json, write_image
from wscloc.nerf.api import NerfRenderer
from wscloc.stages.nerf import main as nerf_main
from wscloc.nerf.config import make_config
from wscloc.pose import data, losses, models
from wscloc.pose.config import PoseTrainConfig, RVSConfig
from wscloc.formats.hloc import read_hloc
from wscloc.pose.localize import Localizer, localize_run, note_path, write_hloc
from wscloc.pose.renderer import Renderer, load_renderer
from wscloc.pose.rvs import ViewSynthesizer, label_units_per_metre, sample_perturbations
from wscloc.pose.train import PoseTrainer, load_pairs, validation_indices
from wscloc.stages.pose import main as pose_main
from wscloc.stages.eval import PoseModel, label_to_gt_sim3
from wscloc.synth.renderer import render

SMALL = dict(backbone="mobilenet_v3_small", hidden_dim=64, dropout=0.0)

def random_rotations(rng, n):
    return axis_angle_to_matrix(rng.normal(size=(n, 3)))


# -- models ---------------------------------------------------------------------------------


def test_registry_builds_both_models_and_a_third_is_one_class(tmp_path):
    torch.manual_seed(0)
    x = torch.rand(3, 3, 24, 32)
    for name, raw_dim in (("posenet", 7), ("dfnet", 12)):
        m = models.build_model(models.ModelConfig(name=name, input_width=32, input_height=24, **SMALL)).eval()
        assert m(x).shape == (3, raw_dim)
        c2w = m.predict(x)
        assert c2w.shape == (3, 4, 4) and c2w.dtype == torch.float64
        R = c2w[:, :3, :3]
        assert torch.allclose(R.transpose(1, 2) @ R, torch.eye(3, dtype=torch.float64).expand(3, 3, 3), atol=1e-12)
        assert torch.allclose(torch.linalg.det(R), torch.ones(3, dtype=torch.float64))
        assert torch.equal(c2w[:, 3], torch.tensor([0, 0, 0, 1.0], dtype=torch.float64).expand(3, 4))

    with pytest.raises(WsclocError, match="unknown pose model 'atloc'.*dfnet, posenet"):
        models.build_model(models.ModelConfig(name="atloc"))
    with pytest.raises(WsclocError, match="unknown pose model"):
        pose_main(PoseTrainConfig(model="atloc"), tmp_path)
    with pytest.raises(WsclocError, match="unknown backbone 'resnet7'"):
        models.build_model(models.ModelConfig(backbone="resnet7"))
    with pytest.raises(WsclocError, match="too small for backbone 'vgg16'"):
        models.build_model(models.ModelConfig(name="dfnet", input_width=24, input_height=18))

    @models.register_model
    class AxisAngleNet(models.PoseRegressor):  # a third model: one class + its registration
        name = "axisangle-test"
        default_backbone = "mobilenet_v3_small"
        raw_dim = 6

        def decode(self, raw):
            return axis_angle_to_matrix(raw[:, 3:]), raw[:, :3]

        def pose_loss(self, raw, R_gt, t_gt):
            R, t = self.decode(raw)
            return ((R - R_gt) ** 2).mean() + ((t - t_gt) ** 2).mean()

    try:
        m = models.build_model(models.ModelConfig(name="axisangle-test", input_width=32, input_height=24))
        assert m.predict(x).shape == (3, 4, 4)
        save_dir = tmp_path / "m"
        models.save_model(save_dir, m)
        m2, meta = models.load_model(save_dir)
        assert meta["model"]["name"] == "axisangle-test"
        assert torch.equal(m2.predict(x), m.eval().predict(x))
    finally:
        del models.MODELS["axisangle-test"]


def test_default_backbones_are_the_papers():
    posenet = models.build_model(models.ModelConfig(name="posenet", input_width=32, input_height=24))
    # ResNet-34: BasicBlocks in stages of 3, 4, 6, 3
    assert [len(posenet.backbone[k]) for k in range(4, 8)] == [3, 4, 6, 3]
    assert posenet.feature_dim == 512
    dfnet = models.build_model(models.ModelConfig(name="dfnet", input_width=32, input_height=32))
    convs = [m for m in dfnet.backbone.modules() if isinstance(m, torch.nn.Conv2d)]
    assert len(convs) == 13 and convs[-1].out_channels == 512  # VGG-16's 13 conv layers
    assert isinstance(dfnet.head, torch.nn.Linear) and (dfnet.head.in_features, dfnet.head.out_features) == (512, 12)


def test_pretrained_weights_come_from_a_local_file_only(tmp_path):
    torch.manual_seed(1)
    ref = torchvision.models.resnet18(weights=None)
    torch.save(ref.state_dict(), tmp_path / "resnet18.pth")
    save_file({k: v.contiguous() for k, v in ref.state_dict().items()}, str(tmp_path / "resnet18.safetensors"))
    for f in ("resnet18.pth", "resnet18.safetensors"):
        m = models.build_model(models.ModelConfig(backbone="resnet18", pretrained=str(tmp_path / f), input_width=32, input_height=24))
        assert torch.equal(m.backbone[0].weight, ref.conv1.weight)
        assert isinstance(m.backbone[1], torch.nn.BatchNorm2d)  # pretrained: torchvision's BatchNorm kept
        assert torch.equal(m.backbone[1].running_var, ref.bn1.running_var)
    scratch = models.build_model(models.ModelConfig(backbone="resnet18", input_width=32, input_height=24))
    assert not torch.equal(scratch.backbone[0].weight, ref.conv1.weight)
    assert isinstance(scratch.backbone[1], torch.nn.GroupNorm)  # from scratch: GroupNorm
    with pytest.raises(WsclocError, match="not found"):
        models.build_model(models.ModelConfig(backbone="resnet18", pretrained=str(tmp_path / "missing.pth")))
    with pytest.raises(WsclocError, match="not a torchvision resnet34 state dict"):
        models.build_model(models.ModelConfig(backbone="resnet34", pretrained=str(tmp_path / "resnet18.pth")))
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(WsclocError, match="cannot read weights"):
        models.build_model(models.ModelConfig(backbone="resnet18", pretrained=str(tmp_path / "junk.pth")))


def test_special_procrustes_is_the_svd_projection_with_a_finite_gradient():
    rng = np.random.default_rng(0)
    R = torch.as_tensor(random_rotations(rng, 4))
    near = R + 1e-4 * torch.as_tensor(rng.normal(size=(4, 3, 3)))  # singular values all ~1
    far = torch.as_tensor(rng.normal(size=(4, 3, 3)))  # includes det < 0 matrices
    assert (torch.linalg.det(far) < 0).any() and (torch.linalg.det(far) > 0).any()
    for M in (near, far):
        assert torch.allclose(models.special_procrustes(M), project_to_so3(M), atol=1e-12)
        assert torch.autograd.gradcheck(models.special_procrustes, (M.clone().requires_grad_(),), eps=1e-7, atol=1e-5)
    # autograd through torch.linalg.svd is what this replaces: it fails for the nearly
    # orthonormal matrices a trained network outputs
    M = (R + 1e-9 * torch.as_tensor(rng.normal(size=(4, 3, 3)))).requires_grad_()
    g = torch.autograd.grad(models.special_procrustes(M)[..., 0, 1].sum(), M)[0]
    assert torch.isfinite(g).all()


# -- losses ---------------------------------------------------------------------------------


def test_posenet_loss_is_the_closed_form_and_sign_invariant():
    rng = np.random.default_rng(2)
    t, t_hat = torch.as_tensor(rng.normal(size=(5, 3))), torch.as_tensor(rng.normal(size=(5, 3)))
    q = torch.as_tensor(matrix_to_quat_wxyz(random_rotations(rng, 5)))
    q_hat = torch.as_tensor(rng.normal(size=(5, 4)))
    beta = 3.0
    qn = q_hat / q_hat.norm(dim=1, keepdim=True)
    expect = np.mean([
        np.linalg.norm(t[k] - t_hat[k]) + beta * min(np.linalg.norm(qn[k] - q[k]), np.linalg.norm(qn[k] + q[k]))
        for k in range(5)
    ])
    assert float(losses.posenet_loss(t_hat, q_hat, t, q, beta)) == pytest.approx(expect, rel=1e-12)
    assert float(losses.posenet_loss(t_hat, -q_hat, t, q, beta)) == pytest.approx(expect, rel=1e-12)
    assert float(losses.posenet_loss(t, 2.5 * q, t, q, beta)) == pytest.approx(0, abs=1e-12)


def test_dfnet_loss_is_mse_over_the_twelve_values():
    rng = np.random.default_rng(3)
    R = torch.as_tensor(random_rotations(rng, 4))
    t = torch.as_tensor(rng.normal(size=(4, 3)))
    raw = torch.as_tensor(rng.normal(size=(4, 12)))
    target = torch.cat([R, t[..., None]], -1).reshape(4, 12)
    assert float(losses.dfnet_loss(raw, R, t)) == pytest.approx(float(((raw - target) ** 2).mean()), rel=1e-12)
    assert float(losses.dfnet_loss(target, R, t)) == 0.0


@pytest.mark.parametrize("name", ["posenet", "dfnet"])
def test_a_rotation_only_label_trains_the_rotation_and_leaves_the_translation_free(name):
    torch.manual_seed(0)
    m = models.build_model(models.ModelConfig(name=name, input_width=32, input_height=24, **SMALL))
    rng = np.random.default_rng(4)
    target = torch.eye(4, dtype=torch.float64).repeat(3, 1, 1)
    target[:, :3, :3] = torch.as_tensor(random_rotations(rng, 3))
    target[:, :3, 3] = torch.as_tensor(rng.normal(size=(3, 3)))
    raw = m(torch.rand(3, 3, 24, 32)).detach().requires_grad_(True)
    positioned = torch.tensor([True, False, True])
    far = target.clone()
    far[1, :3, 3] += 100.0  # the rotation-only label's centre is no label: moving it changes nothing
    loss = m.loss(raw, target, positioned)
    assert float(loss) == pytest.approx(float(m.loss(raw, far, positioned)), rel=1e-12)
    assert float(loss) < float(m.loss(raw, target))  # its translation term is gone
    loss.backward()
    t_cols = slice(0, 3) if name == "posenet" else [3, 7, 11]
    assert torch.all(raw.grad[1, t_cols] == 0) and torch.any(raw.grad[1] != 0)  # rotation only
    assert torch.any(raw.grad[0, t_cols] != 0)
    all_true = torch.ones(3, dtype=torch.bool)
    assert float(m.loss(raw, target, all_true)) == pytest.approx(float(m.loss(raw, target)), rel=1e-12)


def test_gaussian_kl_matches_torch_distributions():
    rng = np.random.default_rng(4)
    A = torch.as_tensor(rng.normal(size=(3, 3, 3)))
    Bm = torch.as_tensor(rng.normal(size=(3, 3, 3)))
    cov1, cov2 = A @ A.transpose(1, 2) + 0.1 * torch.eye(3), Bm @ Bm.transpose(1, 2) + 0.1 * torch.eye(3)
    mu1, mu2 = torch.as_tensor(rng.normal(size=(3, 3))), torch.as_tensor(rng.normal(size=(3, 3)))
    expect = kl_divergence(MultivariateNormal(mu1, cov1), MultivariateNormal(mu2, cov2))
    assert torch.allclose(losses.gaussian_kl(mu1, cov1, mu2, cov2), expect, rtol=1e-10)


def _pair_inputs(room, i=3, j=4):
    poses = room.trajectory(12)
    uv_i, uv_j = room.exact_matches(poses[i], poses[j])
    assert len(uv_i) > 30
    return poses[i], poses[j], torch.as_tensor(uv_i)[None], torch.as_tensor(uv_j)[None]


def _if_loss(room, renderer, c2w_i, c2w_j, uv_i, uv_j, **kw):
    K = torch.as_tensor(room.intrinsics.K)
    d_i = renderer.render_depth_at(c2w_i, uv_i, [room.intrinsics], ["i"])
    d_j = renderer.render_depth_at(c2w_j, uv_j, [room.intrinsics], ["j"])
    return losses.interframe_loss(c2w_i, c2w_j, uv_i, uv_j, d_i, d_j, K, K, **kw)


def test_interframe_loss_is_zero_at_ground_truth_and_grows_with_relative_pose_error(tiny_room):
    r = tiny_room.renderer()
    P_i, P_j, uv_i, uv_j = _pair_inputs(tiny_room)
    gi, gj = torch.as_tensor(P_i)[None], torch.as_tensor(P_j)[None]
    at_gt = _if_loss(tiny_room, r, gi, gj, uv_i, uv_j, kl_weight=1.0)
    assert float(at_gt.point) < 1e-9 and abs(float(at_gt.kl)) < 1e-9

    # the same global motion of both cameras (no relative error) moves the rendered depth:
    # only relative-pose errors that the depth cannot explain may cost
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    totals, points, kls = [], [], []
    for deg, cm in ((0.5, 0.5), (1, 1), (2, 2), (4, 4)):
        D = np.eye(4)
        D[:3, :3] = axis_angle_to_matrix(np.deg2rad(deg) * axis)
        D[:3, 3] = 0.01 * cm * axis
        terms = _if_loss(tiny_room, r, gi, torch.as_tensor(P_j @ D)[None], uv_i, uv_j, kl_weight=1.0)
        totals.append(float(terms.total))
        points.append(float(terms.point))
        kls.append(float(terms.kl))
    assert all(a < b for a, b in zip(totals, totals[1:])), totals
    assert all(a < b for a, b in zip(points, points[1:])), points
    assert points[0] > 1e-3 and kls[-1] > 0


def test_interframe_pairs_are_the_adjacent_pairs_only(tiny_room, tmp_path):
    """prepare also writes other verified pairs (for the NeRF's epipolar loss); the inter-frame
    loss keeps the paper's consecutive kept frames."""
    run, _ = tiny_room.make_run(tmp_path / "run", n=5)
    names = [f.name for f in run.frames("train")]
    m = load_matches(run)
    n_adjacent = len(m["pairs"])
    pairs = np.concatenate([m["pairs"], [[0, 2]]])
    save_matches(run.matches_npz, pairs, m["matches"] + [m["matches"][0]], np.concatenate([m["putative"], [3]]),
                 np.concatenate([m["adjacent"], [False]]))
    got = load_pairs(run, names, min_matches=1)
    assert [(p.i, p.j) for p in got] == [(k, k + 1) for k in range(n_adjacent)]


def test_interframe_loss_gradient_reaches_the_poses(tiny_room):
    r = tiny_room.renderer()
    P_i, P_j, uv_i, uv_j = _pair_inputs(tiny_room)
    xi0 = torch.tensor([0.02, -0.01, 0.015, 0.01, 0.02, -0.015], dtype=torch.float64)

    def loss_of(xi):
        c2w_j = torch.as_tensor(P_j)[None] @ se3_exp(xi)[None]
        return _if_loss(tiny_room, r, torch.as_tensor(P_i)[None], c2w_j, uv_i, uv_j, kl_weight=0.5).total

    xi = xi0.clone().requires_grad_()
    grad = torch.autograd.grad(loss_of(xi), xi)[0]
    eps = 1e-6
    fd = torch.stack([(loss_of(xi0 + eps * e) - loss_of(xi0 - eps * e)) / (2 * eps) for e in torch.eye(6, dtype=torch.float64)])
    assert grad.abs().max() > 1e-3
    assert torch.allclose(grad, fd, rtol=1e-3, atol=1e-6), (grad, fd)
    # and following it corrects the relative pose: the loss falls by an order of magnitude
    xi = xi0.clone().requires_grad_()
    opt = torch.optim.Adam([xi], lr=3e-3)
    first = float(loss_of(xi).detach())
    for _ in range(60):
        opt.zero_grad()
        loss = loss_of(xi)
        loss.backward()
        opt.step()
    assert float(loss_of(xi).detach()) < 0.1 * first


def test_interframe_loss_ignores_padding_and_missing_depth(tiny_room):
    r = tiny_room.renderer()
    P_i, P_j, uv_i, uv_j = _pair_inputs(tiny_room)
    D = np.eye(4)
    D[:3, 3] = [0.02, 0.0, 0.01]
    gi, gj = torch.as_tensor(P_i)[None], torch.as_tensor(P_j @ D)[None]
    ref = _if_loss(tiny_room, r, gi, gj, uv_i, uv_j)
    pad = 7
    uv_i_p = torch.cat([uv_i, uv_i[:, :1].expand(1, pad, 2)], 1)
    uv_j_p = torch.cat([uv_j, uv_j[:, :1].expand(1, pad, 2)], 1)
    mask = torch.cat([torch.ones(1, uv_i.shape[1]), torch.zeros(1, pad)], 1)
    padded = _if_loss(tiny_room, r, gi, gj, uv_i_p, uv_j_p, mask=mask)
    assert float(padded.total) == pytest.approx(float(ref.total), rel=1e-10)
    K = torch.as_tensor(tiny_room.intrinsics.K)
    d_i = r.render_depth_at(gi, uv_i, [tiny_room.intrinsics], ["i"]).clone()
    d_j = r.render_depth_at(gj, uv_j, [tiny_room.intrinsics], ["j"])
    # a match without depth counts as a masked one: same loss, same (finite) gradient
    without_first = torch.ones_like(d_i)
    without_first[0, 0] = 0
    gm = gi.clone().requires_grad_()
    masked = losses.interframe_loss(gm, gj, uv_i, uv_j, d_i, d_j, K, K, mask=without_first)
    masked.total.backward()
    d_i[0, 0] = float("nan")
    terms = losses.interframe_loss(gi.requires_grad_(), gj, uv_i, uv_j, d_i, d_j, K, K)
    terms.total.backward()
    assert float(terms.total.detach()) == pytest.approx(float(masked.total.detach()), rel=1e-12)
    assert torch.isfinite(gi.grad).all() and torch.allclose(gi.grad, gm.grad, rtol=1e-10, atol=0)


# -- view synthesis -------------------------------------------------------------------------


def test_view_synthesis_renders_at_the_poses_it_records(tiny_room, tmp_path):
    poses = tiny_room.trajectory(4)
    names = [f"f{k}" for k in range(4)]
    K = tiny_room.intrinsics.scaled(32, 24)
    cfg = RVSConfig(translation_m=0.2, rotation_deg=10.0, render_batch=3)
    r = tiny_room.renderer()
    synth = ViewSynthesizer(r, names, poses, [K] * 4, cfg, views_per_frame=3, units_per_metre=1.0,
                            cache_dir=tmp_path / "rvs", identity=r.identity)
    views = synth.views(0)
    assert len(views) == 12 and views.images.shape == (12, 24, 32, 3)
    assert views.sources == [n for n in names for _ in range(3)]
    for im, pose in zip(views.images, views.c2w):
        rgb, _ = render(tiny_room.scene, K, pose)
        assert np.abs(im.astype(float) - rgb * 255).max() <= 0.5 + 1e-6  # only the uint8 rounding
    # each view was rendered with its source frame's codes
    assert [n for call in r.rgb_calls for n in call[2]] == views.sources
    # perturbations inside the ranges, and actually using them
    src = np.repeat(np.arange(4), 3)
    dc = views.c2w[:, :3, 3] - poses[src, :3, 3]
    assert np.abs(dc).max() <= 0.2 and np.abs(dc).max() > 0.1
    rel = np.einsum("nji,njk->nik", poses[src, :3, :3], views.c2w[:, :3, :3])
    ang = np.asarray(rotation_angle(rel, degrees=True))
    assert ang.max() <= np.sqrt(3) * 10 + 1e-9 and ang.min() > 0.1

    # the cache: a new synthesizer of the same set loads round 0 without rendering
    r2 = tiny_room.renderer()
    again = ViewSynthesizer(r2, names, poses, [K] * 4, cfg, 3, 1.0, tmp_path / "rvs", identity=r.identity)
    cached = again.views(0)
    assert r2.rgb_calls == [] and np.array_equal(cached.images, views.images) and np.array_equal(cached.c2w, views.c2w)
    # a refresh round draws new poses and replaces the old round on disk
    nxt = again.views(again.round_of_epoch(cfg.refresh_epochs))
    assert nxt.round == 1 and not np.allclose(nxt.c2w, views.c2w)
    assert sorted(p.name for p in (tmp_path / "rvs").iterdir()) == ["round_0001"]
    # another configuration is another set: the cache is not reused
    other = ViewSynthesizer(r2, names, poses, [K] * 4, RVSConfig(translation_m=0.1), 3, 1.0, tmp_path / "rvs")
    assert other.load(1) is None


def test_perturbation_ranges_are_per_axis_uniform():
    rng = np.random.default_rng(5)
    base = np.eye(4)[None]
    out, src = sample_perturbations(base, 4000, translation=0.5, rotation_deg=10.0, rng=rng)
    assert out.shape == (4000, 4, 4) and (src == 0).all()
    d = out[:, :3, 3]
    assert np.abs(d).max() <= 0.5 and np.allclose(d.std(0), 0.5 / np.sqrt(3), rtol=0.05)
    # with R = Rz Ry Rx and a small angle about one axis only, the angle is uniform too
    out1, _ = sample_perturbations(base, 4000, translation=0.0, rotation_deg=10.0, rng=rng)
    ang = np.asarray(rotation_angle(out1[:, :3, :3], degrees=True))
    assert ang.max() <= np.sqrt(3) * 10 and np.median(ang) > 5


def test_metres_become_label_units_through_the_label_scale():
    rng = np.random.default_rng(6)
    gt = np.tile(np.eye(4), (6, 1, 1))
    gt[:, :3, 3] = rng.normal(size=(6, 3))
    R = axis_angle_to_matrix(np.array([0.2, -0.4, 0.1]))
    labels = gt.copy()
    labels[:, :3, 3] = 2.5 * gt[:, :3, 3] @ R.T + [1.0, 2.0, 3.0]  # label units = 2.5 per metre
    upm, how = label_units_per_metre(labels, gt, RVSConfig())
    assert upm == pytest.approx(2.5, rel=1e-9) and "Sim(3)" in how
    upm, how = label_units_per_metre(labels, None, RVSConfig(assumed_spread_m=2.0))
    spread = np.sqrt(np.mean(np.sum((labels[:, :3, 3] - labels[:, :3, 3].mean(0)) ** 2, -1)))
    assert upm == pytest.approx(spread / 2.0) and "heuristic" in how
    assert label_units_per_metre(labels, gt, RVSConfig(units_per_metre=7.0)) == (7.0, "configuration")


# -- training -------------------------------------------------------------------------------


def test_validation_frames_are_spread_and_never_the_ends():
    idx = validation_indices(20, 0.1)
    assert list(idx) == [5, 15]
    assert len(validation_indices(4, 0.1)) == 0 and len(validation_indices(2, 0.5)) == 0


@pytest.fixture(scope="module")
def trained(tiny_room, tmp_path_factory):
    """A regressor trained for 200 steps on the tiny run's 12 frames (no synthesis, no IF)."""
    root = tmp_path_factory.mktemp("trained")
    run, poses = tiny_room.make_run(root / "run")
    cfg = PoseTrainConfig(model="posenet", input_width=24, labels="refined", rvs=False, interframe=False, steps=200,
                          batch_size=12, lr=1e-3, val_fraction=0.0, **SMALL)
    result = pose_main(cfg, run, progress=False, log=lambda m: None)
    return run, poses, result


def test_a_regressor_fits_its_training_poses(trained):
    run, poses, result = trained
    fit = result["train_fit"]
    assert result["input_size"] == [24, 18]
    # the labels spread ~0.84 m; the fit is within 2 % of that and 2 degrees
    assert fit["median_translation"] < 0.02 * result["label_scale"], fit
    assert fit["median_rotation_deg"] < 2.0, fit
    model, meta = models.load_model(run.stage_dir("pose"))
    frames = run.frames("train")
    x = data.to_float(data.to_tensor(np.stack([data.resize_rgb(read_image(run.image_path(f)), 24, 18) for f in frames])), "cpu")
    t, r = pose_errors(model.predict(x).numpy(), poses)
    assert np.median(t) == pytest.approx(fit["median_translation"], rel=1e-6)
    assert meta["label_to_gt"]["scale"] == pytest.approx(1.0, abs=1e-9)  # refined labels = ground truth here
    assert (run.stage_dir("pose") / "tensorboard").is_dir()
    # the same configuration again: nothing to do
    again = pose_main(PoseTrainConfig(**{**_config_of(run)}), run, progress=False, log=lambda m: None)
    assert again["train_fit"] == fit


def _config_of(run):
    return read_json(run.stage_dir("pose") / "config.json")


def test_wscloc_training_with_synthesis_and_interframe_loss_resumes_exactly(tiny_room, tmp_path, monkeypatch):
    cfg = PoseTrainConfig(model="dfnet", input_width=24, labels="refined", steps=6, batch_size=4, lr=1e-3,
                          if_pairs=2, if_matches=32, if_start=0.0, val_fraction=0.1, val_every=3, checkpoint_every=3,
                          rvs_config=RVSConfig(views_per_frame=1, refresh_epochs=1), **SMALL)
    run_a, _ = tiny_room.make_run(tmp_path / "a", n=10)
    renderer_a = tiny_room.renderer()
    result_a = pose_main(cfg, run_a, renderer=renderer_a, progress=False, log=lambda m: None)
    assert result_a["synthetic_views"] == 9 and result_a["interframe_pairs"] == 7  # frame 5 is held out
    assert result_a["val_frames"] == ["seq-01/frame-000005.png"]
    assert renderer_a.depth_calls == 2 * 6 and renderer_a.rgb_calls  # IF every step, views rendered
    assert (run_a.stage_dir("pose") / "rvs").is_dir()

    # the same training interrupted after its first checkpoint, then resumed
    run_b, _ = tiny_room.make_run(tmp_path / "b", n=10)
    real_save = train_mod.save_model

    def save_then_stop(*args, **kwargs):  # checkpoint.json is the checkpoint's last write
        real_save(*args, **kwargs)
        if kwargs.get("stem") == "checkpoint":
            raise KeyboardInterrupt

    monkeypatch.setattr(train_mod, "save_model", save_then_stop)
    with pytest.raises(KeyboardInterrupt):
        pose_main(cfg, run_b, renderer=tiny_room.renderer(), progress=False, log=lambda m: None)
    monkeypatch.setattr(train_mod, "save_model", real_save)
    assert not (run_b.stage_dir("pose") / "model.json").exists()
    # a checkpoint torn by a kill (its state from another step than checkpoint.json) is not resumed
    torn = tmp_path / "torn"
    shutil.copytree(run_b.path, torn)
    state = torch.load(torn / "pose" / "checkpoint_state.pt", weights_only=True)
    torch.save({**state, "step": 0}, torn / "pose" / "checkpoint_state.pt")
    torn_logs = []
    assert PoseTrainer(torn, cfg, renderer=tiny_room.renderer(), log=torn_logs.append)._resume_step() == 0
    assert any("cut off while being written" in m for m in torn_logs)
    logs = []
    pose_main(cfg, run_b, renderer=tiny_room.renderer(), progress=False, log=logs.append)
    assert any("resuming from step 3" in m for m in logs)
    wa = models.load_model(run_a.stage_dir("pose"))[0].state_dict()
    wb = models.load_model(run_b.stage_dir("pose"))[0].state_dict()
    assert all(torch.allclose(wa[k], wb[k], rtol=1e-5, atol=1e-6) for k in wa)
    assert not (run_b.stage_dir("pose") / "checkpoint.json").exists()

    # another configuration on a finished run is refused rather than mixed
    with pytest.raises(WsclocError, match="differs in: steps"):
        pose_main(PoseTrainConfig(**{**cfg.to_dict(), "steps": 7}), run_b, renderer=tiny_room.renderer(), progress=False)


def test_missing_labels_and_renderer_are_clear_errors(tiny_room, tmp_path):
    run, _ = tiny_room.make_run(tmp_path / "run", n=4, labels=("initial",))
    with pytest.raises(WsclocError, match=r"labels/refined: no refined labels; run `wscloc nerf .*--labels initial"):
        pose_main(PoseTrainConfig(labels="refined", rvs=False, interframe=False, **SMALL), run, progress=False)
    with pytest.raises(WsclocError, match="no trained radiance field|no radiance-field renderer"):
        pose_main(PoseTrainConfig(labels="initial", rvs=True, input_width=24, steps=1, **SMALL), run, progress=False, log=lambda m: None)


# -- localization ---------------------------------------------------------------------------


def test_hloc_files_round_trip(tmp_path):
    rng = np.random.default_rng(7)
    c2w = np.tile(np.eye(4), (5, 1, 1))
    c2w[:, :3, :3] = random_rotations(rng, 5)
    c2w[:, :3, 3] = rng.normal(size=(5, 3))
    names = [f"q/img{k}.png" for k in range(5)]
    path = tmp_path / "poses.txt"
    write_hloc(path, names, c2w, note={"x": 1})
    lines = path.read_text().splitlines()
    parts = lines[2].split()
    # world-to-camera: t = -R^T c, q of R^T, w >= 0
    q = np.array([float(v) for v in parts[1:5]])
    assert parts[0] == "q/img2.png" and q[0] >= 0
    assert np.allclose([float(v) for v in parts[5:]], -c2w[2, :3, :3].T @ c2w[2, :3, 3], atol=1e-12)
    assert np.allclose(q, matrix_to_quat_wxyz(c2w[2, :3, :3].T), atol=1e-12)
    names2, c2w2 = read_hloc(path)
    assert names2 == names and np.allclose(c2w2, c2w, atol=1e-12)
    assert note_path(path).name == "poses.txt.json"
    bad = tmp_path / "bad.txt"
    bad.write_text("a 1 0 0 0 0 0 0\nb 1 0 0 0 0 0\n")
    with pytest.raises(WsclocError, match=r"bad.txt:2: expected 'name qw qx qy qz tx ty tz'"):
        read_hloc(bad)
    bad.write_text("a 2 0 0 0 0 0 0\n")
    with pytest.raises(WsclocError, match=r"bad.txt:1: quaternion must be .* unit norm"):
        read_hloc(bad)


def test_localize_writes_the_models_predictions(trained, tmp_path):
    run, poses, result = trained
    frames = run.frames("test")
    images = [str(run.image_path(f)) for f in frames]
    out = tmp_path / "loc.txt"
    loc = localize_run(run, images, out)
    names, c2w = read_hloc(out)
    assert names == images
    model, _ = models.load_model(run.stage_dir("pose"))
    x = data.to_float(data.to_tensor(np.stack([data.read_query_image(p, 24, 18, (40, 30))[0] for p in images])), "cpu")
    assert np.allclose(c2w, model.predict(x).numpy(), atol=1e-9)
    assert np.allclose(c2w, loc.c2w, atol=1e-9)
    note = json.loads(note_path(out).read_text())
    assert note["label_to_ground_truth_sim3"]["scale"] == pytest.approx(1.0, abs=1e-9)
    assert "world-to-camera" in note["format"]
    # a directory gives its images in natural order
    by_dir = Localizer.from_run(run).localize([run.images_dir])
    assert len(by_dir.names) == len(run.frames())


def test_localize_bad_inputs(trained, tiny_room, tmp_path):
    run, _, _ = trained
    loc = Localizer.from_run(run)
    src = run.image_path(run.frames("test")[0])
    rgb = read_image(src)
    with pytest.raises(WsclocError, match="no images to localize"):
        localize_run(run, [], tmp_path / "o.txt")
    grey = tmp_path / "grey.png"
    write_image(grey, rgb[..., 0])
    with pytest.raises(WsclocError, match=r"grey.png: image has mode L \(1 channel\); expected an 8-bit RGB"):
        loc.localize([grey])
    wide = tmp_path / "wide.png"
    write_image(wide, np.concatenate([rgb, rgb], 1))
    with pytest.raises(WsclocError, match=r"wide.png: image is 80x30, aspect ratio 2.6667.*40x30"):
        loc.localize([wide])
    big = tmp_path / "big.png"
    write_image(big, np.asarray(Image.fromarray(rgb).resize((80, 60), Image.NEAREST)))
    with pytest.warns(UserWarning, match="not 40x30 like the training images and were resized"):
        res = loc.localize([big, src])
    t, r = pose_errors(res.c2w[0], res.c2w[1])
    assert t < 0.2 and r < 10  # the resized copy lands near the original
    spaced = tmp_path / "a b.png"
    write_image(spaced, rgb)
    with pytest.raises(WsclocError, match="white space"):
        loc.localize([spaced])
    with pytest.raises(WsclocError, match="image not found"):
        loc.localize([tmp_path / "missing.png"])
    empty_run = tmp_path / "empty"
    tiny_room.make_run(empty_run, n=3)
    with pytest.raises(WsclocError, match="no trained pose model"):
        localize_run(empty_run, [src], tmp_path / "o.txt")
    assert not (tmp_path / "o.txt").exists()


def test_command_line_trains_the_baseline_and_reports_bad_input(tiny_room, tmp_path, capsys):
    run, _ = tiny_room.make_run(tmp_path / "run", n=6)
    base = ["pose", str(run.path), "--labels", "initial", "--no-rvs", "--no-if", "--backbone", "mobilenet_v3_small",
            "--width", "24", "--steps", "3", "--quiet", "--val-fraction", "0"]
    assert main(base) == 0
    assert (run.stage_dir("pose") / "model.json").is_file()
    out = tmp_path / "q.txt"
    assert main(["localize", str(run.path), str(run.images_dir), "--out", str(out)]) == 0
    assert len(read_hloc(out)[0]) == 9
    capsys.readouterr()
    assert main(["localize", str(run.path), "--out", str(out)]) == 2
    assert "no images to localize" in capsys.readouterr().err
    assert main(["pose", str(run.path), "--model", "nope"]) == 2
    assert "unknown pose model 'nope'; known models: dfnet, posenet" in capsys.readouterr().err
    assert main(base + ["--steps", "4"]) == 2
    assert "(differs in: steps); pass --overwrite" in capsys.readouterr().err
    assert main(base + ["--steps", "4", "--overwrite"]) == 0
    # named models live beside the default one; overwriting the default keeps them
    assert main(base + ["--name", "baseline"]) == 0
    assert (run.stage_dir("pose") / "baseline" / "model.json").is_file()
    assert main(base + ["--steps", "5", "--overwrite"]) == 0
    assert (run.stage_dir("pose") / "baseline" / "model.json").is_file()
    out2 = tmp_path / "q2.txt"
    assert main(["localize", str(run.path), str(run.images_dir), "--out", str(out2), "--name", "baseline"]) == 0
    assert read_hloc(out2)[0] == read_hloc(out)[0]
    assert main(base + ["--name", "rvs"]) == 2
    assert "reserved" in capsys.readouterr().err


def test_the_runs_radiance_field_plugs_in_through_the_protocol(tiny_room, tmp_path):
    """The trained WFT-NeRF of a run (a few steps of the tiny preset) as the Renderer: colour
    images at any pose, depth differentiable in the pose, and a full WSCLoc training step."""
    run, poses = tiny_room.make_run(tmp_path / "run", n=6, labels=("initial",))
    nerf_main(make_config("tiny", steps=4, checkpoint_every=4, device="cpu", test_views=1), run.path, progress=False, log=lambda m: None)
    r = load_renderer(run)
    assert isinstance(r, Renderer) and r.identity.startswith("step_")
    names = [f.name for f in run.frames("train")]
    K = tiny_room.intrinsics.scaled(24, 18)
    # the field's own renders at those poses, with each named frame's codes
    nerf = NerfRenderer.load(run, device="cpu")
    codes = [nerf.codes_for_frame(n) for n in names[:2]]
    rgb = r.render_rgb(torch.as_tensor(poses[:2]), K, names[:2])
    assert rgb.shape == (2, 18, 24, 3) and float(rgb.min()) >= 0 and float(rgb.max()) <= 1
    assert np.array_equal(rgb.numpy(), nerf.render(poses[:2], K, codes).rgb)
    c2w = torch.as_tensor(poses[:2]).clone().requires_grad_()
    uv = torch.as_tensor(np.array([[[10.0, 12.0], [20.0, 5.0], [30.5, 20.0]]] * 2))
    d = r.render_depth_at(c2w, uv, [tiny_room.intrinsics] * 2, names[:2])
    want = nerf.depth_at(torch.as_tensor(poses[:2]), uv, tiny_room.intrinsics, codes)
    assert d.shape == (2, 3) and torch.equal(torch.isnan(d), torch.isnan(want))
    assert torch.allclose(torch.nan_to_num(d), torch.nan_to_num(want).to(d.dtype), rtol=1e-6, atol=0)
    torch.nan_to_num(d).sum().backward()
    assert torch.isfinite(c2w.grad).all()
    cfg = PoseTrainConfig(model="posenet", input_width=24, labels="refined", steps=2, batch_size=4, if_pairs=1,
                          if_matches=16, if_start=0.0, val_fraction=0.0, rvs_config=RVSConfig(views_per_frame=1), **SMALL)
    result = pose_main(cfg, run, progress=False, log=lambda m: None)
    assert result["synthetic_views"] == 6 and result["interframe_pairs"] == 5


def test_interpolated_labels_are_left_out_of_the_baseline_and_of_the_alignment(tiny_room, tmp_path):
    run, poses = tiny_room.make_run(tmp_path / "run", n=6)
    frames = run.frames("train")
    bad = poses.copy()
    bad[2, :3, 3] += [0.5, -0.3, 0.2]  # an interpolated guess, far off
    for kind in ("initial", "refined"):
        write_colmap_text(run.labels_dir(kind), [(f.name, tiny_room.intrinsics, p) for f, p in zip(frames, bad)],
                          flags={frames[2].name: ("interpolated",)})
    cfg = dict(input_width=24, rvs=False, interframe=False, steps=1, val_fraction=0.0, **SMALL)
    logs = []
    base = pose_main(PoseTrainConfig(labels="initial", **cfg, name="b"), run, progress=False, log=logs.append)
    assert frames[2].name not in base["train_frames"] and len(base["train_frames"]) == 5
    assert any("1 frames with interpolated initial labels left out" in m for m in logs)
    ref = pose_main(PoseTrainConfig(labels="refined", **cfg, name="w"), run, progress=False, log=lambda m: None)
    assert frames[2].name not in ref["train_frames"]  # left out with refined labels too, by default
    ref = pose_main(PoseTrainConfig(labels="refined", use_interpolated=True, **cfg, name="w2"), run, progress=False, log=lambda m: None)
    assert frames[2].name in ref["train_frames"]
    # the Sim(3) to ground truth ignores the interpolated label: exactly the identity here
    sim3 = ref["label_to_gt"]
    assert sim3["frames"] == 5 and sim3["scale"] == pytest.approx(1.0, abs=1e-9)
    assert np.allclose(sim3["translation"], 0, atol=1e-9)
    # ... and so does eval's (from the model's training frames, interpolated ones left out)
    model = PoseModel("pose/w2", run.pose_dir("w2"), {"labels": "refined"}, ref)
    by_name = {f.name: f for f in frames}
    labels = {f.name: p for f, p in zip(frames, bad)}
    s_, R_, t_, fit = label_to_gt_sim3(model, labels, by_name, {frames[2].name})
    assert frames[2].name not in fit and s_ == pytest.approx(1.0, abs=1e-9) and np.allclose(t_, 0, atol=1e-9)
    s_, _, t_, fit = label_to_gt_sim3(model, labels, by_name)
    assert frames[2].name in fit and not np.allclose(t_, 0, atol=1e-3)  # the far-off guess tilts it
    forced = pose_main(PoseTrainConfig(labels="initial", use_interpolated=True, **cfg, name="c"), run, progress=False, log=lambda m: None)
    assert len(forced["train_frames"]) == 6


def test_an_oriented_label_trains_its_rotation_only(tiny_room, tmp_path):
    run, poses = tiny_room.make_run(tmp_path / "run", n=6)
    frames = run.frames("train")
    labels = poses.copy()
    labels[2, :3, 3] += [0.5, -0.3, 0.2]  # its centre is an interpolated guess; its rotation is known
    write_colmap_text(run.labels_dir("initial"), [(f.name, tiny_room.intrinsics, p) for f, p in zip(frames, labels)])
    (run.labels_dir("initial") / "labels.json").write_text(json.dumps({"frames": [
        {"name": f.name, "status": "oriented" if k == 2 else "registered"} for k, f in enumerate(frames)]}))
    logs = []
    cfg = PoseTrainConfig(labels="initial", input_width=24, rvs=False, interframe=False, steps=1, val_fraction=0.2,
                          name="o", **SMALL)
    out = pose_main(cfg, run, progress=False, log=logs.append)
    assert frames[2].name in out["train_frames"] and out["rotation_only_frames"] == [frames[2].name]
    assert frames[2].name not in out["val_frames"]
    assert any("1 frames with a rotation-only" in m for m in logs)
    assert out["label_to_gt"]["frames"] == 5 and out["label_to_gt"]["scale"] == pytest.approx(1.0, abs=1e-9)
    # the translations are normalised over the frames with a position only
    model, _ = models.load_model(run.pose_dir("o"))
    train = [k for k, f in enumerate(frames) if f.name in out["train_frames"] and k != 2]
    np.testing.assert_allclose(model.t_centre.numpy(), labels[train, :3, 3].mean(0), atol=1e-9)


# -- initial backbone weights: imagenet | none | FILE -----------------------------------------


def _cache_imagenet_resnet18(torch_home, monkeypatch) -> torch.nn.Module:
    """A ResNet-18 state dict (random, of the real shapes) where torchvision keeps its ImageNet
    weights under TORCH_HOME; the model it came from."""
    monkeypatch.setenv("TORCH_HOME", str(torch_home))
    torch.manual_seed(3)
    ref = torchvision.models.resnet18(weights=None)
    path = models.hub_cache_file(torchvision.models.ResNet18_Weights.IMAGENET1K_V1)
    assert path == torch_home / "hub" / "checkpoints" / "resnet18-f37072fd.pth"  # torchvision's own file name
    path.parent.mkdir(parents=True)
    torch.save(ref.state_dict(), path)
    return ref


def test_imagenet_weights_come_from_torchvisions_enum_in_the_torch_hub_cache(tmp_path, monkeypatch):
    ref = _cache_imagenet_resnet18(tmp_path / "torch", monkeypatch)
    lines = []
    m = models.build_model(models.ModelConfig(backbone="resnet18", pretrained="imagenet", input_width=32,
                                              input_height=24), log=lines.append)
    assert lines == []
    assert torch.equal(m.backbone[0].weight, ref.conv1.weight)
    assert torch.equal(m.backbone[7][1].conv2.weight, ref.layer4[1].conv2.weight)
    assert isinstance(m.backbone[1], torch.nn.BatchNorm2d) and torch.equal(m.backbone[1].running_mean, ref.bn1.running_mean)
    assert m.config.weights == "imagenet (torchvision ResNet18_Weights.IMAGENET1K_V1)" and m.config.norm == "batch"
    # the input is normalised as those weights expect: ImageNet mean and standard deviation
    assert torch.allclose(m.pixel_mean.flatten(), torch.tensor(torchvision.models.ResNet18_Weights.IMAGENET1K_V1.transforms().mean))
    assert torch.allclose(m.pixel_std.flatten(), torch.tensor(torchvision.models.ResNet18_Weights.IMAGENET1K_V1.transforms().std))
    assert models.hub_cache_file(models.imagenet_weights("vgg16")).name == "vgg16-397923af.pth"  # DFNet's VGG-16


def test_imagenet_offline_says_so_once_and_trains_from_scratch(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "empty"))
    monkeypatch.setattr(models, "_UNAVAILABLE", set())
    tries = []

    def offline(url, *args, **kwargs):
        tries.append(url)
        raise models.urllib.error.URLError("Name or service not known")

    monkeypatch.setattr(torch.hub, "download_url_to_file", offline)
    lines = []
    cfg = models.ModelConfig(backbone="resnet18", pretrained="imagenet", input_width=32, input_height=24)
    for _ in range(2):
        m = models.build_model(cfg, log=lines.append)
        assert m.config.weights == "none (imagenet weights not available offline)"
        assert isinstance(m.backbone[1], torch.nn.GroupNorm)  # from scratch: GroupNorm, as with `none`
    assert tries == ["https://download.pytorch.org/models/resnet18-f37072fd.pth"]  # tried once, torchvision's URL
    assert len(lines) == 2 and all("\n" not in line for line in lines)  # one line per model
    assert "no ImageNet weights for resnet18" in lines[0] and "training from scratch" in lines[0]


def test_pretrained_none_loads_nothing_and_a_missing_file_is_an_error(tmp_path, monkeypatch):
    def no_download(url, *args, **kwargs):
        raise AssertionError(f"downloaded {url}")

    monkeypatch.setattr(torch.hub, "download_url_to_file", no_download)
    lines = []
    m = models.build_model(models.ModelConfig(backbone="resnet18", pretrained="none", input_width=32, input_height=24),
                           log=lines.append)
    assert lines == [] and m.config.weights == "none" and isinstance(m.backbone[1], torch.nn.GroupNorm)
    assert PoseTrainConfig.from_dict({"pretrained": None}).pretrained == "none"  # configurations of older runs
    with pytest.raises(WsclocError, match="expected imagenet, none or a local state-dict file"):
        models.build_model(models.ModelConfig(backbone="resnet18", pretrained=str(tmp_path / "imagenet.pth")))


def test_model_json_and_the_report_record_the_weights_used(tiny_room, tmp_path, monkeypatch, capsys):
    run, _ = tiny_room.make_run(tmp_path / "run", n=6)
    base = ["pose", str(run.path), "--labels", "initial", "--no-rvs", "--no-if", "--backbone", "resnet18",
            "--width", "24", "--steps", "1", "--quiet", "--val-fraction", "0"]
    assert main(base + ["--name", "offline"]) == 0  # the preset's imagenet, with nothing cached
    err = capsys.readouterr().err
    assert err.count("no ImageNet weights") == 1
    ref = _cache_imagenet_resnet18(tmp_path / "torch", monkeypatch)
    assert main(base + ["--name", "imagenet"]) == 0
    assert main(base + ["--name", "scratch", "--pretrained", "none"]) == 0
    weights_file = tmp_path / "resnet18.pth"
    torch.save(ref.state_dict(), weights_file)
    assert main(base + ["--name", "file", "--pretrained", str(weights_file)]) == 0
    expected = {"offline": "none (imagenet weights not available offline)",
                "imagenet": "imagenet (torchvision ResNet18_Weights.IMAGENET1K_V1)", "scratch": "none",
                "file": f"file {weights_file}"}
    for name, weights in expected.items():
        d = run.stage_dir("pose") / name
        assert read_json(d / "model.json")["model"]["weights"] == weights
        assert models.load_model(d)[0].config.weights == weights  # loading keeps the record
    assert read_json(run.stage_dir("pose") / "imagenet" / "config.json")["pretrained"] == "imagenet"
    assert main(["eval", str(run.path), "--partial"]) == 0
    metrics = read_json(run.eval_dir / "metrics.json")
    assert {k: v["weights"] for k, v in metrics["models"].items()} == {f"pose/{k}": v for k, v in expected.items()}
    assert "imagenet (torchvision ResNet18_Weights.IMAGENET1K_V1)" in (run.eval_dir / "report.md").read_text()


def test_dfnet_on_another_backbone_than_vgg16_is_labelled_as_such(tmp_path):
    def title(backbone, labels="refined", rvs=True):
        cfg = {"labels": labels, "rvs": rvs, "interframe": rvs}
        return PoseModel("pose/x", tmp_path, cfg, {"model": {"name": "dfnet", "backbone": backbone}}).title()

    assert title("vgg16") == "WSCLoc (DFNet)" and title(None) == "WSCLoc (DFNet)"
    assert title("resnet18") == "WSCLoc (DFNet, ResNet-18)"
    assert title("resnet18", "initial", False) == "DFNet (ResNet-18) on initial labels"


# -- rotation representations and loss weighting --------------------------------------------


def test_rotation_representations_decode_to_rotations_and_are_zero_at_the_truth():
    rng = np.random.default_rng(5)
    R = torch.as_tensor(random_rotations(rng, 6), dtype=torch.float32)
    exact = {"quaternion": torch.as_tensor(np.asarray(matrix_to_quat_wxyz(R.double())), dtype=torch.float32),
             "6d": torch.cat([R[:, :, 0], R[:, :, 1]], -1), "svd": R.reshape(-1, 9)}
    for kind, r in exact.items():
        assert torch.allclose(models.decode_rotation(kind, r), R, atol=1e-5), kind
        assert models.rotation_distance(kind, r, R).abs().max() < 1e-5, kind
        noisy = r + 0.3 * torch.as_tensor(rng.normal(size=r.shape), dtype=torch.float32)
        D = models.decode_rotation(kind, noisy)
        assert torch.allclose(D @ D.transpose(1, 2), torch.eye(3).expand(6, 3, 3), atol=1e-5), kind
        assert torch.allclose(torch.linalg.det(D), torch.ones(6), atol=1e-5), kind
        assert (models.rotation_distance(kind, noisy, R) > 0.05).all(), kind
    # the quaternion distance does not see the sign of q
    q = exact["quaternion"]
    assert models.rotation_distance("quaternion", -q, R).abs().max() < 1e-5


def test_learned_loss_weights_are_kendalls_and_train_with_the_network(tmp_path):
    dt, dr = torch.tensor([0.5, 1.5]), torch.tensor([0.2, 0.4])
    s = torch.tensor([0.3, -2.0])
    expected = 1.0 * np.exp(-0.3) + 0.3 + 0.3 * np.exp(2.0) - 2.0
    assert losses.weighted_pose_loss(dt, dr, 7.0, s).item() == pytest.approx(expected, rel=1e-6)
    assert losses.weighted_pose_loss(dt, dr, 2.0).item() == pytest.approx(np.mean([0.5 + 0.4, 1.5 + 0.8]), rel=1e-6)
    cfg = models.ModelConfig(input_width=32, input_height=24, rotation="6d", loss_weighting="learned", **SMALL)
    m = models.build_model(cfg)
    assert m.raw_dim == 9 and torch.equal(m.log_vars.detach(), torch.tensor([0.0, -3.0]))
    raw = m(torch.rand(2, 3, 24, 32))
    m.loss(raw, torch.eye(4, dtype=torch.float64).expand(2, 4, 4)).backward()
    assert m.log_vars.grad is not None and (m.log_vars.grad != 0).all()
    with torch.no_grad():
        m.log_vars.copy_(torch.tensor([0.25, -1.0]))
    models.save_model(tmp_path, m)
    loaded, meta = models.load_model(tmp_path)
    assert meta["model"]["rotation"] == "6d" and meta["model"]["loss_weighting"] == "learned"
    assert torch.equal(loaded.log_vars.detach(), torch.tensor([0.25, -1.0]))
    with pytest.raises(WsclocError, match="PoseNet's options"):
        models.build_model(models.ModelConfig(name="dfnet", rotation="6d", input_width=32, input_height=32))
    with pytest.raises(WsclocError, match="rotation must be one of quaternion, 6d, svd"):
        PoseTrainConfig(rotation="euler")
