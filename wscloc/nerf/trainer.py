"""The WFT-NeRF trainer: the field and the per-frame sim(3) corrections optimised jointly
with the NeRF-W loss (plus the keypoint reprojection and epipolar losses); checkpoints,
resume, divergence checks, TensorBoard.

Use :class:`Trainer` with a :class:`~wscloc.nerf.data.TrainingData` (from a run directory with
``wscloc.nerf.stage.load_training_data``, or built in memory by tests) and a
:class:`~wscloc.nerf.config.NerfConfig` (``make_config`` gives the presets).
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch import nn
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from .. import distributed, threads
from ..device import adam, pick_device
from ..errors import WsclocError
from ..geometry.rotation_averaging import average_rotations, relative_rotations
from ..sfm.adjust import adjust_given_poses
from . import checkpoint
from .completion import complete_frames
from .config import NerfConfig
from .data import TrainingData
from .encodings import time_coordinates
from .losses import epipolar_loss, keypoint_reprojection_loss, nerfw_loss, psnr
from ..metrics import aligned_pose_errors, alignment_mask
from .model import WFTNeRF, build_model
from .occupancy import render_rays_auto
from .poses import PoseCorrections
from .render import Rays, camera_rays
from .sampling import RayBatch, SceneNormalization, TrainingRays, compute_normalization, frame_depths


class TrainingDiverged(WsclocError):
    """Training produced non-finite values; the last good checkpoint is kept."""


def _all_finite(tensors: list[torch.Tensor]) -> bool:
    """True when every element of every tensor is finite, with one device sync: a sum is
    NaN / inf exactly when an element is (short of a float overflow of the sum, which would
    only stop training early with a clear message).  One check per tensor would sync once
    per tensor, which dominates a step of the fast field."""
    if not tensors:
        return True
    with torch.no_grad():
        return bool(torch.isfinite(torch.stack([t.detach().sum(dtype=torch.float64) for t in tensors])).all())


class _JointModules(nn.Module):
    """The field and the pose corrections as one module, so that DistributedDataParallel
    averages the gradients of both; its forward runs the given loss function."""

    def __init__(self, model: nn.Module, poses: nn.Module):
        super().__init__()
        self.model, self.poses = model, poses

    def forward(self, loss_fn: Callable, *args):
        return loss_fn(*args)


def _rank_share(batch: RayBatch) -> RayBatch:
    """This rank's rays of the global batch (all of it in a single process)."""
    return RayBatch(*(distributed.shard(getattr(batch, f.name)) for f in dataclasses.fields(batch)))


def _lr(progress: float, start: float, end: float) -> float:
    """Exponential decay from ``start`` at progress 0 to ``end`` at progress 1."""
    if start <= 0:
        return 0.0
    return start * (end / start) ** min(max(progress, 0.0), 1.0) if end > 0 else start * (1 - progress)


class Trainer:
    """Joint optimisation of a WFT-NeRF and the training frames' sim(3) corrections.

    out_dir: RUN/nerf (checkpoints in out_dir/checkpoints, TensorBoard logs in out_dir/tb), or
    None to keep everything in memory (tests).
    """

    def __init__(self, data: TrainingData, cfg: NerfConfig, out_dir: str | Path | None = None,
                 device: str | torch.device | None = None, normalization: SceneNormalization | None = None,
                 log: Callable[[str], None] | None = None, tensorboard: bool = True):
        self.data, self.cfg = data, cfg
        self.device = distributed.start(pick_device(cfg.device) if device is None else torch.device(device))
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.log = log or (lambda s: None)
        K = [k.K for k in data.intrinsics]
        sizes = [(k.width, k.height) for k in data.intrinsics]
        self.norm = normalization or compute_normalization(
            data.init_c2w, K, sizes, data.points, source=data.points_source or "points", near=cfg.near, far=cfg.far)
        tau = time_coordinates(data.sequences, data.time_indices)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed)
            self.model: WFTNeRF = build_model(cfg, data.histograms, np.asarray(tau)).to(self.device)
        # Frames with an interpolated initial label train nothing until render-and-match places
        # them (wscloc.nerf.completion): a label tens of degrees off would corrupt the field.
        self.active = torch.as_tensor(data.fit_frames(), dtype=torch.bool)
        if int(self.active.sum()) < 2:
            self.active[:] = True
        # the frames bundle adjustment placed (SfM's, and given labels that `_bundle_adjusted`
        # placed), held by the anchor (cfg.anchor_weight)
        self.anchored = torch.as_tensor([data.flags.get(n) == "registered" for n in data.names], dtype=torch.bool)
        given = self.active & ~self.anchored  # the data's own labels (noisy ones, a user's), in training
        start = self._averaged_rotations(given.numpy()) if cfg.rotation_averaging else data.init_c2w
        self.bundle_adjusted = np.zeros(len(data.names), bool)
        if cfg.bundle_adjustment:
            start = self._bundle_adjusted(start, given.numpy())
            self.anchored |= torch.as_tensor(self.bundle_adjusted)
            given &= ~self.anchored
        # three or more anchored frames fix the gauge themselves, so the mean gauge's projection,
        # which would move them with every other frame's correction, is left out
        gauge = cfg.gauge
        if cfg.anchor_weight > 0 and int(self.anchored.sum()) >= 3 and gauge == "mean":
            gauge = "none"
        self.poses = PoseCorrections(self.norm.c2w_to_normalised(start), use_scale=cfg.use_scale,
                                     gauge=gauge, side=cfg.correction_side).to(self.device)
        self._anchor_depth = None  # (F,) median scene depth per frame, what the anchor divides a shift by
        self._hold = torch.where(self.anchored, cfg.anchor_weight, torch.where(given, cfg.given_weight, 0.0)).double()
        if bool((self._hold > 0).any()):
            self._anchor_depth = torch.as_tensor(frame_depths(data.init_c2w, K, sizes, data.points, self.norm),
                                                 dtype=torch.float64, device=self.device)
        kps = None if cfg.uniform_rays else data.keypoints
        parts = None if cfg.uniform_rays else data.partners
        self.rays = TrainingRays(data.images, K, [k.dist for k in data.intrinsics], kps, parts)
        self.placements: dict[str, dict] = {}  # frame name -> render-and-match outcome (placed)
        self.failed_placements: dict[str, dict] = {}  # frame name -> the last failed try
        self._build_epipolar()
        self._focal = torch.tensor([math.sqrt(k.fx * k.fy) for k in data.intrinsics], dtype=torch.float64,
                                   device=self.device)
        self.large_corrections: dict[int, str] = {}  # frame index -> the first limit it passed
        self.generator = torch.Generator().manual_seed(cfg.seed)
        self.field_opt = adam(self.model.parameters(), lr=cfg.lr_field)
        pose_groups = [{"params": [self.poses.rho], "lr": cfg.lr_rho, "name": "rho"},
                       {"params": [self.poses.phi], "lr": cfg.lr_phi, "name": "phi"}]
        if cfg.use_scale:
            pose_groups.append({"params": [self.poses.sigma], "lr": cfg.lr_sigma, "name": "sigma"})
        self.pose_opt = adam(pose_groups)
        self.step = 0
        self.history: list[dict] = []
        self._writer = None
        self._tensorboard = tensorboard and self.out_dir is not None and distributed.is_main()
        # several ranks: each renders its share of the batch, DDP averages the gradients
        self._forward = distributed.data_parallel(_JointModules(self.model, self.poses), self.device,
                                                  find_unused_parameters=True)
        self.last_checkpoint: Path | None = None

    def _averaged_rotations(self, free: np.ndarray) -> np.ndarray:
        """The labels (F, 4, 4) with the rotations of the ``free`` frames (bool (F,)) replaced by
        the robust average of the verified pairs' relative rotations (`average_rotations`), the
        other frames in training held; the camera centres, and frames in no pair, as labelled."""
        d = self.data
        if not free.any() or not d.match_pairs:
            return d.init_c2w
        on = self.active.numpy()
        pairs = [p for p in d.match_pairs if on[p[0]] and on[p[1]]]
        rel = relative_rotations(pairs, d.intrinsics, prior=d.init_c2w[:, :3, :3], seed=self.cfg.seed)
        if not rel:
            self.log("nerf: rotation averaging: no verified pair fixes its relative rotation (too few matches, or "
                     "matches over too narrow a view); the given rotations are kept")
            return d.init_c2w
        R, info = average_rotations(d.init_c2w[:, :3, :3], rel, fixed=~free)
        start = d.init_c2w.copy()
        start[:, :3, :3] = R
        self.log(f"nerf: rotations of {info['frames']} given labels averaged over {info['pairs']} verified pairs: "
                 f"median change {info['median_change_deg']:.2f} deg, pair residual {info['median_residual_deg']:.2f} deg")
        return start

    def _bundle_adjusted(self, start: np.ndarray, free: np.ndarray) -> np.ndarray:
        """``start`` (F, 4, 4) with the ``free`` frames (the given labels in training) bundle-adjusted
        on the verified pairs (`wscloc.sfm.adjust`); sets ``self.bundle_adjusted`` to the frames
        it placed, which the anchor then holds like SfM's.  The free frames it could not place
        go back to their given labels: their rotation-averaged start rests on the same few
        matches that could not place them (on the phone orbit, labels 5 deg off came out of the
        averaging 20-180 deg off, and the field then took them 0.6-1.9 units away)."""
        d = self.data
        if not free.any() or not d.match_pairs:
            return start
        res = adjust_given_poses(start, d.intrinsics, d.match_pairs, free, self.active.numpy(), d.sequences,
                                 d.time_indices)
        if "skipped" in res.info:
            self.log(f"nerf: bundle adjustment of the given labels skipped: {res.info['skipped']}")
            return start
        i = res.info
        self.bundle_adjusted = res.adjusted
        unplaced = free & ~res.adjusted
        res.c2w[unplaced] = d.init_c2w[unplaced]
        held = [f"{i[k]} {why}" for k, why in (("held_narrow", "with matches over a narrow view"),
                                                ("held_few", "with too few matches"),
                                                ("held_pair", "in two-frame groups over a narrow view"),
                                                ("rejected", "turned or moved far more than the others")) if i[k]]
        self.log(f"nerf: bundle adjustment placed {i['adjusted']} of {int(free.sum())} given labels on {i['points']} "
                 f"points of prepare's verified matches (median change {i['median_shift']:.3g} units / "
                 f"{i['median_turn_deg']:.2f} deg; centre priors {i['prior_sigma']:.3g} units)"
                 + (f"; kept as given: {', '.join(held)}" if held else ""))
        return res.c2w

    def _build_epipolar(self) -> None:
        """The epipolar loss's matches: the verified pairs between active frames."""
        self._epi = None
        pairs = [p for p in (self.data.match_pairs or []) if self.active[p[0]] and self.active[p[1]]]
        if self.cfg.epipolar_weight > 0 and pairs:
            fi = np.concatenate([np.full(len(u), i) for i, j, u, v in pairs])
            fj = np.concatenate([np.full(len(u), j) for i, j, u, v in pairs])
            xi = np.concatenate([self.rays.undistort(i, u) for i, j, u, v in pairs])
            xj = np.concatenate([self.rays.undistort(j, v) for i, j, u, v in pairs])
            self._epi = tuple(torch.from_numpy(a).to(self.device) for a in (fi, fj, xi, xj))

    def place_frame(self, i: int, c2w: np.ndarray, outcome: dict) -> None:
        """Frame i's label becomes the rigid label-frame pose ``c2w`` (its correction starts
        again from zero) and the frame joins training."""
        P = torch.as_tensor(self.norm.c2w_to_normalised(np.asarray(c2w, dtype=np.float64)), dtype=torch.float64)
        with torch.no_grad():
            self.poses.init_c2w[i] = P.to(self.poses.init_c2w.device)
            for prm in (self.poses.rho, self.poses.phi, self.poses.sigma):
                prm[i] = 0.0
        self.active[i] = True
        self.placements[self.data.names[i]] = outcome
        self.failed_placements.pop(self.data.names[i], None)
        self._build_epipolar()

    def _share_completion(self) -> None:
        """Every rank takes rank 0's render-and-match outcome (rank 0 alone runs it: renders on
        different devices could place a frame on one rank and not on another)."""
        if not distributed.is_distributed():
            return
        active = self.active.to(self.device, torch.uint8)
        distributed.broadcast_([active, self.poses.init_c2w, self.poses.rho, self.poses.phi, self.poses.sigma])
        self.active = active.bool().cpu()
        self.placements, self.failed_placements = distributed.broadcast_object(
            (self.placements, self.failed_placements))
        self._build_epipolar()

    def completion_steps(self) -> set[int]:
        return {int(round(p * self.cfg.steps)) for p in self.cfg.complete_at}

    # -- one step ---------------------------------------------------------------------------
    def progress(self, step: int | None = None) -> float:
        return (self.step if step is None else step) / max(self.cfg.steps, 1)

    def _set_lrs(self, p: float) -> None:
        c = self.cfg
        for g in self.field_opt.param_groups:
            g["lr"] = _lr(p, c.lr_field, c.lr_field_end)
        lrs = {"rho": _lr(p, c.lr_rho, c.lr_rho_end), "phi": _lr(p, c.lr_phi, c.lr_phi_end),
               "sigma": _lr(p, c.lr_sigma, c.lr_sigma_end)}
        for g in self.pose_opt.param_groups:
            g["lr"] = lrs[g["name"]]

    def make_rays(self, frame: torch.Tensor, xy: torch.Tensor, c2w_all: torch.Tensor | None = None) -> Rays:
        """Rays of training frames ``frame`` (R,) at normalised camera coordinates xy (R, 2)
        with the current (differentiable) poses and the frames' codes."""
        frame = frame.to(self.device)
        c2w_all = self.poses.c2w() if c2w_all is None else c2w_all
        scale_all = torch.exp(self.poses.xi()[:, 6])
        o, d = camera_rays(c2w_all[frame], xy.to(self.device))
        app, trn, tim = self.model.frame_codes()
        r = frame.shape[0]
        near = torch.full((r,), self.norm.near, dtype=torch.float32, device=self.device)
        far = torch.full((r,), self.norm.far, dtype=torch.float32, device=self.device)
        return Rays(o, d, scale_all[frame], near, far, app[frame], trn[frame], tim[frame])

    def train_step(self) -> dict:
        c, p = self.cfg, self.progress()
        self._set_lrs(p)
        active = torch.nonzero(self.active).flatten()
        if 0 < c.frames_per_step < len(active):
            frames = active[torch.randperm(len(active), generator=self.generator)[: c.frames_per_step]]
        else:
            frames = active
        per_frame = max(1, c.rays_per_step // len(frames))
        batch = self.rays.sample(self.generator, frames, per_frame, 0.0 if c.uniform_rays else c.keypoint_fraction)
        if batch.partner is not None and not bool(self.active.all()):  # no reprojection into unplaced frames
            batch.partner = torch.where(self.active[batch.partner.clamp(min=0)], batch.partner, -1)
        loss, terms, out, target = self._forward(self._losses, _rank_share(batch), p)
        if not torch.isfinite(loss):
            bad = [k for k, v in terms.items() if not torch.isfinite(v)]
            self._diverged(f"the loss is {float(loss.detach())} (non-finite terms: {', '.join(bad)})")
        self._update(loss, frames, p)
        self.step += 1
        rec = {"step": self.step, "loss": float(loss.detach()), "psnr": psnr(out.rgb, target)}
        rec.update({k: float(v.detach()) for k, v in terms.items() if k != "total"})
        if out.rgb_coarse is not None:
            rec["psnr_coarse"] = psnr(out.rgb_coarse, target)
        return rec

    def _jitter_generator(self) -> torch.Generator:
        """The generator of this step's sample positions along the rays of this rank: seeded by
        (seed, step, rank), so a checkpoint holds no state of it and a resume with another
        number of ranks draws what an uninterrupted run with that number would."""
        seed = np.random.SeedSequence([self.cfg.seed, self.step, distributed.rank()]).generate_state(1)[0]
        return torch.Generator().manual_seed(int(seed))

    def _losses(self, batch: RayBatch, p: float):
        """(loss, its terms, the render, the target colours) of a batch of rays."""
        c = self.cfg
        c2w_all = self.poses.c2w()
        rays = self.make_rays(batch.frame, batch.xy, c2w_all)
        out = render_rays_auto(self.model.field, rays, c.n_coarse, c.n_fine, progress=p, perturb=True,
                               generator=self._jitter_generator(), with_transient=c.transient, beta_min=c.beta_min)
        target = batch.rgb.to(self.device)
        terms = nerfw_loss(out, target, coarse_weight=c.coarse_weight, transient_weight=c.transient_weight)
        loss = terms["total"]
        if c.match_weight > 0 and p >= c.pose_start and batch.partner is not None:
            m = keypoint_reprojection_loss(rays, out, batch.partner.to(self.device), batch.partner_xy.to(self.device),
                                           c2w_all, self._focal, c.match_huber_px)
            if m is not None:
                terms["match"] = c.match_weight * m
                loss = loss + terms["match"].to(loss.dtype)
        if self._epi is not None and p >= c.pose_start:
            terms["epipolar"] = c.epipolar_weight * self.epipolar_loss(c2w_all)
            loss = loss + terms["epipolar"].to(loss.dtype)
        if c.regularization_weight > 0 and hasattr(self.model.field, "regularization"):
            terms["regularization"] = c.regularization_weight * self.model.field.regularization()
            loss = loss + terms["regularization"]
        if c.prior_weight > 0:  # the "prior" gauge's regulariser; with "mean" a pull toward the labels
            loss = loss + c.prior_weight * self.poses.prior().to(loss.dtype)
        if self._anchor_depth is not None:
            terms["anchor"] = self.anchor_loss(c2w_all)
            loss = loss + terms["anchor"].to(loss.dtype)
        return loss, terms, out, target

    def anchor_loss(self, c2w_all: torch.Tensor) -> torch.Tensor:
        """Mean over the held frames of the image motion their corrections cause, squared and
        weighted: the camera centre's shift over the frame's median scene depth, and for the
        SfM-registered frames (``anchor_weight``) also the rotation (rad); given labels
        (``given_weight``) are held by their centres alone.
        In these units one weight holds a room and a street alike (a normalised unit is 2 m of
        the room and 50 m of the street).  ``c2w_all``: the corrected poses (`PoseCorrections.c2w`)."""
        a = (self._hold > 0).to(self.device)
        w = self._hold.to(self.device)[a]
        P, P0 = c2w_all[a], self.poses.init_c2w[a]
        shift = ((P[:, :3, 3] - P0[:, :3, 3]).norm(dim=-1) / self._anchor_depth[a]) ** 2
        turn = (self.poses.xi()[a, 3:6] ** 2).sum(-1) * self.anchored.to(self.device)[a]
        return (w * (shift + turn)).mean()

    def _update(self, loss: torch.Tensor, frames: torch.Tensor, p: float) -> None:
        """One optimiser step of the field and, once pose updates have begun, of the
        corrections of the frames in the batch; the gauge and the bounds after it."""
        c, n = self.cfg, self.poses.num_frames
        self.field_opt.zero_grad(set_to_none=True)
        self.pose_opt.zero_grad(set_to_none=True)
        loss.backward()
        for what, params in (("radiance-field", list(self.model.parameters())),
                             ("pose-correction", [self.poses.rho, self.poses.phi, self.poses.sigma])):
            if not _all_finite([prm.grad for prm in params if prm.grad is not None]):
                self._diverged(f"the {what} gradients are not finite")
        self.field_opt.step()
        if p >= c.pose_start:
            if len(frames) < n:  # frames outside the batch keep their corrections (no Adam drift)
                keep = torch.ones(n, dtype=torch.bool)
                keep[frames] = False
                keep = keep.to(self.device)
                saved = [prm.detach().clone() for prm in (self.poses.rho, self.poses.phi, self.poses.sigma)]
            self.pose_opt.step()
            if len(frames) < n:
                with torch.no_grad():
                    for prm, old in zip((self.poses.rho, self.poses.phi, self.poses.sigma), saved):
                        prm[keep] = old[keep]
            self.poses.apply_gauge()
        if not _all_finite(list(self.model.parameters())):
            self._diverged("a radiance-field parameter became non-finite after the update")
        for i, what in self.poses.check_bounds(c.max_shift, c.max_rotation_deg, c.max_log_scale,
                                               self.data.names).items():
            if i not in self.large_corrections:
                self.large_corrections[i] = what
                self.log(f"nerf: large pose correction, {what}; the initial label was far off (training goes on)")

    @property
    def epipolar_matches(self) -> int:
        """How many verified matches the epipolar loss uses (0: off)."""
        return 0 if self._epi is None else int(self._epi[0].shape[0])

    def epipolar_loss(self, c2w_all: torch.Tensor) -> torch.Tensor:
        """The (unweighted) epipolar loss of the run's verified matches under poses c2w_all
        (F, 4, 4); only when the loss is on (``epipolar_matches`` > 0)."""
        return epipolar_loss(c2w_all, *self._epi, self._focal, self.cfg.epipolar_huber_px)

    def _diverged(self, what: str) -> None:
        where = f"the last good checkpoint {self.last_checkpoint} is kept" if self.last_checkpoint else \
            "no checkpoint had been written yet"
        raise TrainingDiverged(
            f"training diverged at step {self.step + 1}: {what}; {where}. Lower the learning rates "
            f"(lr_field={self.cfg.lr_field:g}, lr_rho={self.cfg.lr_rho:g}, lr_phi={self.cfg.lr_phi:g}) or check the inputs")

    # -- the loop ---------------------------------------------------------------------------
    def train(self, stop_at: int | None = None, progress_bar: bool = False) -> list[dict]:
        """Train until ``stop_at`` (default: cfg.steps) steps are done; checkpoints every
        ``checkpoint_every`` steps and at the end when out_dir is set."""
        c = self.cfg
        target = c.steps if stop_at is None else min(stop_at, c.steps)
        bar = None
        if progress_bar and self.step < target:
            bar = tqdm(total=target, initial=self.step, desc="wscloc nerf", unit="step", dynamic_ncols=True)
        t0 = time.perf_counter()
        completion_steps = self.completion_steps()
        try:
            while self.step < target:
                threads.reclaim()  # the threads lent to a stage beside this one, once it ends
                if self.step in completion_steps and not bool(self.active.all()):
                    if distributed.is_main():
                        complete_frames(self)
                    self._share_completion()
                rec = self.train_step()
                if self.step % c.log_every == 0 or self.step == target:
                    rec = distributed.mean_record(rec)  # the global batch's loss, not this rank's share
                    rec.update({"pose_" + k: v for k, v in self.poses.update_size().items()})
                    rec["seconds"] = time.perf_counter() - t0
                    if self.data.gt_c2w is not None:
                        err = aligned_pose_errors(self.refined_c2w(), self.data.gt_c2w,
                                                  fit_mask=alignment_mask(self.data.fit_frames()))["summary"]
                        rec["label_median_translation"] = err["trans_median"]
                        rec["label_median_rotation_deg"] = err["rot_median_deg"]
                    self.history.append(rec)
                    self._tb(rec)
                    if bar is not None:
                        bar.set_postfix(loss=f"{rec['loss']:.4f}", psnr=f"{rec['psnr']:.2f}",
                                        dR=f"{rec['pose_rotation_deg_mean']:.2f}")
                if bar is not None:
                    bar.update(1)
                if self.out_dir is not None and (self.step % c.checkpoint_every == 0 or self.step == target):
                    self.save_checkpoint()
        finally:
            if bar is not None:
                bar.close()
            if self._writer is not None:
                self._writer.flush()
        return self.history

    def _tb(self, rec: dict) -> None:
        if not self._tensorboard:
            return
        if self._writer is None:
            self._writer = SummaryWriter(str(self.out_dir / "tb"), purge_step=self.step)
        for k, v in rec.items():
            if k != "step" and isinstance(v, (int, float)) and math.isfinite(v):
                self._writer.add_scalar(k.replace("pose_", "pose/").replace("label_", "label/"), v, self.step)

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    # -- poses out ----------------------------------------------------------------------------
    def refined_c2w(self) -> np.ndarray:
        """(F, 4, 4) rigid refined labels in the label frame (world units)."""
        return self.norm.c2w_from_normalised(self.poses.rigid_c2w())

    def refined_scales(self) -> np.ndarray:
        with torch.no_grad():
            return self.poses.scale().cpu().numpy()

    # -- checkpoints (the format: wscloc.nerf.checkpoint) -------------------------------------
    def save_checkpoint(self) -> Path:
        """Rank 0 writes the checkpoint (the ranks hold the same state); the others wait for it."""
        assert self.out_dir is not None
        distributed.on_main(checkpoint.save_trainer, self, self.out_dir)
        self.last_checkpoint = checkpoint.checkpoint_path(self.out_dir, self.step)
        return self.last_checkpoint

    def latest_checkpoint(self) -> Path | None:
        return None if self.out_dir is None else checkpoint.latest_checkpoint(self.out_dir)

    def load_checkpoint(self, path: str | Path) -> None:
        """Restore model, poses, optimiser states, RNG and step.  A corrupt file, another
        format, a different configuration or different frames is a WsclocError."""
        checkpoint.load_trainer(self, path)
        self.last_checkpoint = Path(path)

    def resume(self) -> bool:
        """Load the latest checkpoint in out_dir if there is one; True if resumed."""
        last = self.latest_checkpoint()
        if last is None:
            return False
        self.load_checkpoint(last)
        self.log(f"resumed from {last} (step {self.step})")
        return True
