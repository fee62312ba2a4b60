"""WFT-Pose training: any registered regressor on the run's labels, with TE-based random view
synthesis and the inter-frame geometric loss (paper section III-B).

One step: a batch of training pairs drawn from the pool (kept real frames + the current
round of synthetic views) gets the model's pose loss; when the inter-frame loss is on, the
batch also holds ``if_pairs`` pairs of consecutive kept frames with their verified SIFT
matches: the regressor's predicted poses of both frames render depth at the matched pixels
through the frozen radiance field and enter ``losses.interframe_loss`` (the real frames of
the pairs get the pose loss too).  The inter-frame loss starts after ``if_start`` of the
steps: before the regressor is roughly right, depth rendered at its poses is meaningless.

Validation: a few kept training frames, evenly spread along the trajectory, are held out
from training (never the test split); their error against their labels is logged.

Outputs in RUN/pose/: config.json, model.safetensors + model.json (written last: a finished
model), checkpoint.* (for resume), rvs/ (cached synthetic views), tensorboard/.
"""

from __future__ import annotations

import io
import math
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from .. import distributed, threads
from ..device import adam, pick_device
from ..errors import WsclocError
from ..features import load_features, load_matches
from ..geometry import pose_errors, umeyama
from ..io import atomic_write_bytes, atomic_write_json, read_image, read_json
from ..metrics import FIT_STATUSES, MIN_ALIGNMENT_FRAMES, ROTATION_ONLY_STATUSES, alignment_mask, label_status
from ..run_dir import CONFIG_JSON, MODEL_JSON, RunDir, RunFrame
from . import data
from .config import NON_SEMANTIC, PoseTrainConfig
from .losses import interframe_loss
from .models import PoseRegressor, build_model, load_model, model_class, save_model
from .renderer import Renderer, load_renderer
from .rvs import STORE_DIR, ViewSynthesizer, default_views_per_frame, label_units_per_metre


def input_size(config: PoseTrainConfig, frames: list[RunFrame]) -> tuple[int, int]:
    w0, h0 = frames[0].intrinsics.width, frames[0].intrinsics.height
    if config.input_width and config.input_height:
        return int(config.input_width), int(config.input_height)
    if config.input_width:
        return int(config.input_width), max(1, round(config.input_width * h0 / w0))
    if config.input_height:
        return max(1, round(config.input_height * w0 / h0)), int(config.input_height)
    w = min(w0, 160)
    return w, max(1, round(w * h0 / w0))


def validation_indices(n: int, fraction: float) -> np.ndarray:
    """Indices of held-out frames among n kept frames in trajectory order: evenly spread,
    none at the ends; none when fewer than 2 frames would remain for training."""
    k = int(round(fraction * n))
    if k == 0 or n - k < 2:
        return np.zeros(0, dtype=np.int64)
    return np.unique(((np.arange(k) + 0.5) * n / k).astype(np.int64).clip(0, n - 1))


def run_every(run: RunDir, frames: list[RunFrame]) -> int:
    """The run's frame subsampling factor: RUN/prepare/config.json, else the median gap of
    time indices between consecutive kept frames of a sequence."""
    path = run.prepare_config_json
    if path.is_file():
        every = read_json(path).get("every")
        if isinstance(every, int) and every >= 1:
            return every
    gaps = []
    by_seq: dict[str, list[int]] = {}
    for f in frames:
        by_seq.setdefault(f.sequence, []).append(f.time_index)
    for ts in by_seq.values():
        ts = sorted(ts)
        gaps += [b - a for a, b in zip(ts, ts[1:])]
    return int(np.median(gaps)) if gaps else 1


# What one pose model writes into its folder (RUN/pose/ or RUN/pose/NAME/).
OWN_ENTRIES = (CONFIG_JSON, MODEL_JSON, "model.safetensors", "checkpoint.json", "checkpoint.safetensors",
               "checkpoint_state.pt", "rvs", "tensorboard")
RESERVED_NAMES = ("rvs", "tensorboard", STORE_DIR)


@dataclass
class InterFramePair:
    i: int  # index into the training frames
    j: int
    uv_i: np.ndarray  # (M, 2) float64 pixels at the working resolution
    uv_j: np.ndarray


def load_pairs(run: RunDir, names: list[str], min_matches: int) -> list[InterFramePair]:
    """Verified matches between consecutive kept frames (the paper's inter-frame pairs; prepare's
    other pairs are left out), for pairs whose two frames are both in ``names`` (the frames
    being trained on)."""

    feats = load_features(run)
    matches = load_matches(run, feats)
    where = {n: k for k, n in enumerate(names)}
    out = []
    for (a, b), m, adjacent in zip(matches["pairs"], matches["matches"], matches["adjacent"]):
        na, nb = feats["names"][a], feats["names"][b]
        if not adjacent or na not in where or nb not in where or len(m) < min_matches:
            continue
        out.append(InterFramePair(
            where[na], where[nb], feats["keypoints"][a][m[:, 0]].astype(np.float64),
            feats["keypoints"][b][m[:, 1]].astype(np.float64),
        ))
    return out


@dataclass
class _Setup:
    """What a training run works with (built by PoseTrainer._setup)."""

    first: RunFrame  # a kept frame: its size is the size query images should have
    train_frames: list[RunFrame]
    train_c2w: np.ndarray  # (N, 4, 4) labels
    train_positioned: np.ndarray  # (N,) bool: False for rotation-only labels (their centre is no label)
    val_frames: list[RunFrame]
    val_c2w: np.ndarray
    real_images: torch.Tensor  # (N, 3, H, W) uint8
    val_images: torch.Tensor | None
    width: int
    height: int
    scale: float  # RMS spread of the training camera centres, label units
    units_per_metre: float
    units_source: str
    label_to_gt: dict | None
    model: PoseRegressor
    optimizer: torch.optim.Optimizer
    forward: torch.nn.Module  # the model, in DistributedDataParallel under torchrun
    synth: ViewSynthesizer | None = None
    pairs: list[InterFramePair] = field(default_factory=list)
    pool: int = 0  # real frames + synthetic views + the repeats of rotation-only frames
    n_views: int = 0  # synthetic views in the pool
    repeats: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # real-frame index per repeat
    steps_per_epoch: int = 1
    views: object = None  # the current round of SyntheticViews
    views_images: torch.Tensor | None = None
    views_round: int | None = None


def _save_state(path: Path, optimizer: torch.optim.Optimizer, step: int) -> None:
    buf = io.BytesIO()
    state = {"optimizer": optimizer.state_dict(), "step": int(step), "torch_rng": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda_rng"] = torch.cuda.get_rng_state_all()
    torch.save(state, buf)
    atomic_write_bytes(path, buf.getvalue())


def _save_checkpoint(out: Path, st: "_Setup", step: int) -> None:
    # optimiser / RNG state first and checkpoint.json last: a kill in between leaves
    # checkpoint.json and the state at different steps, which _resume_step discards
    _save_state(out / "checkpoint_state.pt", st.optimizer, step)
    save_model(out, st.model, {"step": step}, stem="checkpoint")


class _NoSummary:
    """The TensorBoard writer of the ranks that do not write."""

    def add_scalar(self, *args, **kwargs) -> None:
        pass

    def close(self) -> None:
        pass


def _state_step(path: Path) -> int | None:
    """The step ``_save_state`` recorded in ``path``; None when it cannot be read (the resume
    then refuses the file with its reason)."""
    try:  # weights_only: a checkpoint is data, never code to run
        return int(torch.load(path, map_location="cpu", weights_only=True)["step"])
    except Exception:  # a truncated or foreign file: the resume proper names the problem
        return None


class PoseTrainer:
    """Train a regressor on a run (see the module docstring).  ``renderer``: the frozen
    radiance field; None loads the run's (only when view synthesis or the inter-frame loss is
    on).  Under torchrun each rank trains on its share of every batch (`wscloc.distributed`);
    rank 0 alone logs and writes."""

    def __init__(self, run: str | Path | RunDir, config: PoseTrainConfig, renderer: Renderer | None = None,
                 log: Callable[[str], None] = print, progress: bool = True, overwrite: bool = False):
        model_class(config.model)  # an unknown model name fails before any work
        self.run = run if isinstance(run, RunDir) else RunDir(run)
        self.config = config
        self.device = distributed.start(pick_device(config.device))
        self.log = log if distributed.is_main() else (lambda m: None)
        self.progress = progress and distributed.is_main()
        self.overwrite = overwrite
        self.run.check()
        name = config.name
        if name in RESERVED_NAMES:
            raise WsclocError(f"pose model name {name!r} is reserved (RUN/pose/{name}/ holds files of the default model or of the run)")
        self.out = self.run.pose_dir(name)
        self._renderer = renderer

    # -- set-up ----------------------------------------------------------------------------
    def _resume_step(self) -> int:
        """Check RUN/pose against this configuration, writing nothing; returns the step to
        resume from (0 for a fresh start, -1 when the same model is already trained)."""
        cfg_path = self.out / CONFIG_JSON
        has_state = (self.out / MODEL_JSON).is_file() or (self.out / "checkpoint.json").is_file()
        if self.overwrite or not (cfg_path.is_file() and has_state):
            return 0
        old = read_json(cfg_path)
        new = self.config.to_dict()
        diff = sorted(k for k in set(old) | set(new) if k not in NON_SEMANTIC and old.get(k) != new.get(k))
        if diff:
            raise WsclocError(
                f"{self.out}: holds a pose model trained with another configuration (differs in: "
                f"{', '.join(diff)}); pass --overwrite to start over"
            )
        if (self.out / MODEL_JSON).is_file():
            return -1
        if (self.out / "checkpoint.json").is_file() and (self.out / "checkpoint_state.pt").is_file():
            step = int(read_json(self.out / "checkpoint.json").get("step", 0))
            saved = _state_step(self.out / "checkpoint_state.pt")
            if saved is not None and saved != step:
                self.log(f"pose: {self.out}: the checkpoint was cut off while being written; training starts over")
                return 0
            return step
        return 0

    def _prepare_output(self, start: int) -> None:
        """Only once every input has loaded: clear this model's files (--overwrite), create
        RUN/pose and write its config."""
        if self.overwrite and self.out.exists():
            # only this model's own files: RUN/pose/ also holds the named models' folders
            for entry in OWN_ENTRIES:
                for p in self.out.glob(entry):
                    shutil.rmtree(p) if p.is_dir() else p.unlink()
        if start == 0:
            self.out.mkdir(parents=True, exist_ok=True)
            atomic_write_json(self.out / CONFIG_JSON, self.config.to_dict())

    def _frames_and_labels(self) -> tuple[list[RunFrame], np.ndarray, np.ndarray, np.ndarray]:
        """Kept training frames with a label, their labels (N, 4, 4), which of them were
        registered or given rather than interpolated (N,) bool: those fix the Sim(3) to ground
        truth, as in the label stage's quality report; and which have a position (N,) bool:
        rotation-only labels (`ROTATION_ONLY_STATUSES`) train the rotation alone."""
        cfg = self.config
        frames = self.run.frames("train")
        labels = data.load_labels(self.run, cfg.labels)
        status = label_status(self.run.labels_dir(cfg.labels))
        use_interp = bool(cfg.use_interpolated)
        kept, poses, solid, positioned, missing, dropped = [], [], [], [], [], []
        for f in frames:
            c2w = data.frame_label(labels, f)
            interp = status.get(f.name) == "interpolated"
            if c2w is None:
                missing.append(f.name)
            elif interp and not use_interp:
                dropped.append(f.name)
            else:
                kept.append(f)
                poses.append(c2w)
                solid.append(status.get(f.name, "given") in FIT_STATUSES)
                positioned.append(status.get(f.name) not in ROTATION_ONLY_STATUSES)
        if missing:
            self.log(f"pose: {len(missing)} of {len(frames)} kept frames have no {cfg.labels} label "
                     f"(not registered), left out: {', '.join(missing[:5])}{' ...' if len(missing) > 5 else ''}")
        if dropped:
            self.log(f"pose: {len(dropped)} frames with interpolated {cfg.labels} labels left out "
                     f"(SfM did not register them): {', '.join(dropped[:5])}{' ...' if len(dropped) > 5 else ''}")
        n_rot = len(kept) - sum(positioned)
        if n_rot:
            self.log(f"pose: {n_rot} frames with a rotation-only ({', '.join(ROTATION_ONLY_STATUSES)}) label train "
                     f"their rotation alone: {', '.join(f.name for f, p in zip(kept, positioned) if not p)}")
        if sum(positioned) < 2:
            raise WsclocError(
                f"{self.run.labels_dir(cfg.labels)}: only {sum(positioned)} of the {len(frames)} kept training "
                f"frames have a usable label with a position; need at least 2 to train a pose regressor"
            )
        return kept, np.stack(poses), np.array(solid), np.array(positioned)

    def _renderer_or_load(self) -> Renderer:
        if self._renderer is None:
            self._renderer = load_renderer(self.run, self.device)
        return self._renderer

    # -- training --------------------------------------------------------------------------
    def train(self) -> dict:
        cfg = self.config
        start = self._resume_step()
        if start < 0:
            self.log(f"pose: {self.out / 'model.json'} is already trained with this configuration "
                     f"(pass --overwrite to train again)")
            return read_json(self.out / MODEL_JSON)
        t_start = time.time()
        torch.manual_seed(cfg.seed)
        # every precondition (labels, images, matches, the radiance field, a resumable
        # checkpoint) is loaded before anything is created under RUN/pose
        st = self._setup(start)
        if start > 0:
            self._resume(st.optimizer)
            self.log(f"pose: resuming from step {start}")
        if distributed.rank() > 0:  # dropout masks of its own, from a state no checkpoint needs
            torch.manual_seed(int(np.random.SeedSequence([cfg.seed, start, distributed.rank()]).generate_state(1)[0]))
        distributed.on_main(self._prepare_output, start)

        writer = SummaryWriter(str(self.out / "tensorboard")) if distributed.is_main() else _NoSummary()
        bar = None
        if self.progress:

            bar = tqdm(total=cfg.steps, initial=start, desc=f"pose ({cfg.model})", unit="step", dynamic_ncols=True)
        last_val: dict = {}
        history = []
        for step in range(start, cfg.steps):
            threads.reclaim()  # the threads lent to a stage beside this one, once it ends
            loss, pose_loss, terms, lr = self._step(st, step)
            if step % cfg.log_every == 0 or step == cfg.steps - 1:
                batch = distributed.mean_record({"total": loss, "pose": pose_loss})  # the whole batch's
                writer.add_scalar("loss/total", batch["total"], step)
                writer.add_scalar("loss/pose", batch["pose"], step)
                writer.add_scalar("lr", lr, step)
                if terms is not None:
                    writer.add_scalar("loss/interframe_point", float(terms.point.detach()), step)
                    writer.add_scalar("loss/interframe_kl", float(terms.kl.detach()), step)
            done = step + 1
            if st.val_images is not None and (done % cfg.val_every == 0 or done == cfg.steps):
                last_val = self._evaluate(st.model, st.val_images, st.val_c2w, st.units_per_metre)
                for k, v in last_val.items():
                    writer.add_scalar(f"val/{k}", v, step)
                history.append({"step": done, **last_val})
            if done % cfg.checkpoint_every == 0 and done < cfg.steps:
                distributed.on_main(_save_checkpoint, self.out, st, done)
            if bar is not None:
                post = {"loss": f"{loss:.4f}"}
                if terms is not None:
                    post["if"] = f"{float(terms.total.detach()):.4f}"
                if last_val:
                    post["val_t"] = f"{last_val['median_translation']:.3g}"
                    post["val_r"] = f"{last_val['median_rotation_deg']:.3g}"
                bar.set_postfix(post)
                bar.update(1)
        if bar is not None:
            bar.close()
        writer.close()
        distributed.on_main(self._finish, st, last_val, history, time.time() - t_start if start == 0 else None)
        return read_json(self.out / MODEL_JSON)

    def _setup(self, start: int = 0) -> "_Setup":
        """Frames, labels, images, validation split, normalisation, model (from the checkpoint
        when resuming at ``start`` > 0), optimiser, view synthesis and inter-frame pairs."""
        cfg = self.config
        frames, labels, solid, positioned = self._frames_and_labels()
        width, height = input_size(cfg, frames)
        # validation among the frames with a position (its error is measured in both)
        is_val = np.zeros(len(frames), bool)
        is_val[np.flatnonzero(positioned)[validation_indices(int(positioned.sum()), cfg.val_fraction)]] = True
        train_frames = [f for f, v in zip(frames, is_val) if not v]
        val_frames = [f for f, v in zip(frames, is_val) if v]
        train_c2w, val_c2w = labels[~is_val], labels[is_val]
        train_positioned = positioned[~is_val]
        self.log(f"pose: {cfg.model} on {len(train_frames)} frames with {cfg.labels} labels "
                 f"({len(val_frames)} held out for validation), input {width}x{height}, device {self.device}")

        def load(fs):
            return data.to_tensor(np.stack([data.resize_rgb(read_image(self.run.image_path(f)), width, height) for f in fs]))

        centres = train_c2w[train_positioned, :3, 3]
        centre = centres.mean(0)
        scale = float(np.sqrt(np.mean(np.sum((centres - centre) ** 2, -1)))) if len(centres) > 1 else 1.0
        scale = scale if scale > 1e-9 else 1.0
        gt = np.stack([f.gt_c2w for f in frames]) if all(f.gt_c2w is not None for f in frames) else None
        fit = alignment_mask(solid)
        units_per_metre, units_source = label_units_per_metre(labels[fit], None if gt is None else gt[fit], cfg.rvs_config)
        label_to_gt = None
        if gt is not None and fit.sum() >= MIN_ALIGNMENT_FRAMES:
            try:
                s, R, t = umeyama(labels[fit, :3, 3], gt[fit, :3, 3], with_scale=True)
                label_to_gt = {"scale": float(s), "rotation": np.asarray(R).tolist(), "translation": np.asarray(t).tolist(),
                               "frames": int(fit.sum()),
                               "from": "Umeyama on the camera centres of the kept training frames (interpolated labels excluded)"}
            except WsclocError as e:  # collinear centres: leave the note out
                self.log(f"pose: no Sim(3) from labels to ground truth ({e})")

        if start > 0:  # the checkpoint's architecture and its record of the initial weights
            model, _ = load_model(self.out, device=self.device, stem="checkpoint")
        else:
            model = build_model(cfg.model_config(width, height), log=self.log)
        model.set_normalisation(centre, scale)
        model.to(self.device).train()
        optimizer = adam([p for p in model.parameters() if p.requires_grad], lr=cfg.lr, weight_decay=cfg.weight_decay)
        st = _Setup(frames[0], train_frames, train_c2w, train_positioned, val_frames, val_c2w, load(train_frames),
                    load(val_frames) if val_frames else None, width, height, scale, units_per_metre, units_source,
                    label_to_gt, model, optimizer, distributed.data_parallel(model, self.device, find_unused_parameters=True))
        st.synth = self._synthesizer(st)
        if cfg.interframe:
            # depth rendered at a rotation-only frame's pose means nothing: its pairs are left out
            st.pairs = [p for p in load_pairs(self.run, [f.name for f in train_frames], cfg.if_min_matches)
                        if train_positioned[p.i] and train_positioned[p.j]]
            if not st.pairs:
                self.log("pose: no pair of consecutive training frames has enough verified matches; "
                         "inter-frame loss off")
            else:
                self._renderer_or_load()
                self.log(f"pose: inter-frame loss on {len(st.pairs)} frame pairs "
                         f"(median {int(np.median([len(p.uv_i) for p in st.pairs]))} matches), from step "
                         f"{int(cfg.if_start * cfg.steps)}")
        st.n_views = len(st.synth.frames) * st.synth.views_per_frame if st.synth else 0
        if st.synth:
            # every kept frame weighs the same in an epoch: a frame with a position comes with its
            # synthetic views, a rotation-only frame has none, so its own image comes that often
            st.repeats = np.repeat(np.flatnonzero(~train_positioned), st.synth.views_per_frame)
        pool = len(train_frames) + st.n_views + len(st.repeats)
        st.pool = pool
        st.steps_per_epoch = max(1, math.ceil(pool / cfg.batch_size))
        return st

    def _synthesizer(self, st: "_Setup") -> ViewSynthesizer | None:
        cfg = self.config
        if not cfg.rvs:
            return None
        every = run_every(self.run, self.run.frames("train"))
        vpf = cfg.rvs_config.views_per_frame if cfg.rvs_config.views_per_frame is not None else default_views_per_frame(every)
        if vpf <= 0:
            return None
        renderer = self._renderer_or_load()
        # views are rendered about frames with a position only
        around = [f for f, p in zip(st.train_frames, st.train_positioned) if p]
        synth = ViewSynthesizer(
            renderer, [f.name for f in around], st.train_c2w[st.train_positioned],
            [f.intrinsics.scaled(st.width, st.height) for f in around], cfg.rvs_config, vpf,
            st.units_per_metre, self.out / "rvs", identity=str(getattr(renderer, "identity", "")),
            store_dir=self.run.pose_dir() / STORE_DIR,
        )
        self.log(f"pose: view synthesis x{vpf} per frame ({vpf * len(around)} views), "
                 f"+-{cfg.rvs_config.translation_m:g} m = +-{synth.translation:.4g} label units "
                 f"({st.units_source}), +-{cfg.rvs_config.rotation_deg:g} deg, redrawn every "
                 f"{cfg.rvs_config.refresh_epochs} epochs")
        return synth

    def _step(self, st: "_Setup", step: int):
        """One optimiser step; returns (loss, pose loss, inter-frame terms or None, lr)."""
        cfg = self.config
        n_real = len(st.train_frames)
        epoch = step // st.steps_per_epoch
        if st.synth is not None:
            r = st.synth.round_of_epoch(epoch)
            if r != st.views_round:  # rank 0 renders and caches the round, the others read its cache
                st.views = distributed.main_first(lambda: st.synth.views(r, progress=self.progress))
                st.views_images = data.to_tensor(st.views.images)
                st.views_round = r
        # the pool batch (indices < n_real: real frames, then synthetic views), one
        # permutation per epoch, seeded by (seed, epoch): a resumed run draws the same batches
        perm = np.random.default_rng([cfg.seed, epoch]).permutation(st.pool)
        pos = (step % st.steps_per_epoch) * cfg.batch_size
        idx = perm[pos:pos + cfg.batch_size]
        if len(idx) >= distributed.world_size():  # else every rank takes the whole (last, short) batch
            idx = distributed.shard(idx)
        real = np.concatenate([idx[idx < n_real], st.repeats[idx[idx >= n_real + st.n_views] - n_real - st.n_views]])
        syn = idx[(idx >= n_real) & (idx < n_real + st.n_views)] - n_real
        parts = [st.real_images[real]]
        targets = [torch.as_tensor(st.train_c2w[real])]
        positioned = [torch.as_tensor(st.train_positioned[real])]
        if len(syn):
            parts.append(st.views_images[syn])
            targets.append(torch.as_tensor(st.views.c2w[syn]))
            positioned.append(torch.ones(len(syn), dtype=torch.bool))
        use_if = bool(st.pairs) and step >= int(cfg.if_start * cfg.steps)
        chosen: list[InterFramePair] = []
        if use_if:
            prng = np.random.default_rng([cfg.seed, step, 1])
            chosen = [st.pairs[k] for k in prng.choice(len(st.pairs), size=cfg.if_pairs, replace=len(st.pairs) < cfg.if_pairs)]
            if len(chosen) >= distributed.world_size():
                chosen = distributed.shard(chosen)
            a, b = [p.i for p in chosen], [p.j for p in chosen]
            parts += [st.real_images[a], st.real_images[b]]
            targets += [torch.as_tensor(st.train_c2w[a]), torch.as_tensor(st.train_c2w[b])]
            positioned.append(torch.ones(2 * len(a), dtype=torch.bool))
        images = data.to_float(torch.cat(parts), self.device)
        target = torch.cat(targets).to(self.device)
        positioned = torch.cat(positioned).to(self.device)

        lr = cfg.lr * (cfg.lr_final + (1 - cfg.lr_final) * 0.5 * (1 + math.cos(math.pi * step / cfg.steps)))
        for g in st.optimizer.param_groups:
            g["lr"] = lr
        raw = st.forward(images)
        pose_loss = st.model.loss(raw, target, None if bool(positioned.all()) else positioned)
        loss = pose_loss
        terms = None
        if use_if:
            n = len(chosen)
            c2w_pred = st.model.raw_to_c2w(raw[-2 * n:])
            terms = self._interframe(c2w_pred[:n], c2w_pred[n:], chosen, st.train_frames, st.scale, prng)
            loss = loss + terms.total.to(loss.dtype)
        value = float(loss.detach())
        if not math.isfinite(value):
            self._diverged("loss", value, step)
        st.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        # an infinite clip bound clips nothing but still measures the gradient
        grad_norm = float(torch.nn.utils.clip_grad_norm_(
            st.model.parameters(), cfg.grad_clip if cfg.grad_clip > 0 else math.inf))
        if not math.isfinite(grad_norm):
            self._diverged("gradient norm", grad_norm, step)
        st.optimizer.step()
        return value, float(pose_loss.detach()), terms, lr

    def _diverged(self, what: str, value: float, step: int) -> None:
        """Stop before a non-finite value reaches the weights, a checkpoint or the model."""
        last = self.out / "checkpoint.json"
        if last.is_file():
            good = f"the last good checkpoint is {self.out / 'checkpoint.safetensors'} (step {read_json(last).get('step')})"
        else:
            good = "no checkpoint was saved before it"
        raise WsclocError(
            f"{self.out}: pose training diverged: the {what} became {value} at step {step}; {good}. With the same "
            "settings it diverges again: train again with a lower --lr and --overwrite"
        )

    def _finish(self, st: "_Setup", last_val: dict, history: list, seconds: float | None) -> dict:
        cfg = self.config
        # the fit of the frames with a position; rotation-only frames have no translation to miss
        keep = torch.as_tensor(st.train_positioned)
        fit = self._evaluate(st.model, st.real_images[keep], st.train_c2w[st.train_positioned], st.units_per_metre)
        result = {
            "labels": cfg.labels, "input_size": [st.width, st.height], "steps": cfg.steps,
            "source_size": [st.first.intrinsics.width, st.first.intrinsics.height],
            "train_frames": [f.name for f in st.train_frames], "val_frames": [f.name for f in st.val_frames],
            "rotation_only_frames": [f.name for f, p in zip(st.train_frames, st.train_positioned) if not p],
            "label_scale": st.scale, "units_per_metre": st.units_per_metre, "units_per_metre_from": st.units_source,
            "label_to_gt": st.label_to_gt, "train_fit": fit, "val": last_val, "val_history": history,
            "synthetic_views": st.n_views, "interframe_pairs": len(st.pairs),
            "train_seconds": None if seconds is None else round(seconds, 1),
        }
        save_model(self.out, st.model, result)  # model.json last: marks the finished model
        for stale in ("checkpoint.json", "checkpoint.safetensors", "checkpoint_state.pt"):
            (self.out / stale).unlink(missing_ok=True)
        self.log(f"pose: training fit median {fit['median_translation']:.4g} units / {fit['median_rotation_deg']:.3g} deg"
                 + (f"; validation {last_val['median_translation']:.4g} units / {last_val['median_rotation_deg']:.3g} deg"
                    if last_val else "") + f"; model in {self.out}")
        return read_json(self.out / MODEL_JSON)

    def _interframe(self, c2w_i, c2w_j, chosen, frames, scale, prng):
        cfg = self.config
        M = cfg.if_matches
        uv_i = np.zeros((len(chosen), M, 2))
        uv_j = np.zeros((len(chosen), M, 2))
        mask = np.zeros((len(chosen), M))
        for b, p in enumerate(chosen):
            sel = prng.choice(len(p.uv_i), size=min(M, len(p.uv_i)), replace=False)
            uv_i[b, : len(sel)] = p.uv_i[sel]
            uv_j[b, : len(sel)] = p.uv_j[sel]
            uv_i[b, len(sel):] = p.uv_i[sel[0]]  # padding: a real pixel, masked out
            uv_j[b, len(sel):] = p.uv_j[sel[0]]
            mask[b, : len(sel)] = 1
        dev = self.device
        uv_i_t, uv_j_t = torch.as_tensor(uv_i, device=dev), torch.as_tensor(uv_j, device=dev)
        renderer = self._renderer_or_load()
        d_i = renderer.render_depth_at(c2w_i, uv_i_t, [frames[p.i].intrinsics for p in chosen], [frames[p.i].name for p in chosen])
        d_j = renderer.render_depth_at(c2w_j, uv_j_t, [frames[p.j].intrinsics for p in chosen], [frames[p.j].name for p in chosen])
        K_i = torch.stack([torch.as_tensor(frames[p.i].intrinsics.K) for p in chosen]).to(dev)
        K_j = torch.stack([torch.as_tensor(frames[p.j].intrinsics.K) for p in chosen]).to(dev)
        return interframe_loss(
            c2w_i, c2w_j, uv_i_t, uv_j_t, d_i, d_j, K_i, K_j, mask=torch.as_tensor(mask, device=dev), scale=scale,
            point_weight=cfg.if_point_weight, kl_weight=cfg.if_kl_weight,
        )

    @torch.no_grad()
    def _evaluate(self, model: PoseRegressor, images: torch.Tensor, c2w: np.ndarray, units_per_metre: float) -> dict:
        model.eval()
        preds = []
        for k in range(0, len(images), 64):
            preds.append(model.predict(data.to_float(images[k:k + 64], self.device)).cpu().numpy())
        model.train()
        t, r = pose_errors(np.concatenate(preds), c2w)
        return {
            "median_translation": float(np.median(t)), "median_rotation_deg": float(np.median(r)),
            "mean_translation": float(np.mean(t)), "mean_rotation_deg": float(np.mean(r)),
            "median_translation_m": float(np.median(t) / units_per_metre),
        }

    def _resume(self, optimizer: torch.optim.Optimizer) -> None:
        path = self.out / "checkpoint_state.pt"
        try:  # weights_only: a checkpoint is data, never code to run
            state = torch.load(path, map_location=self.device, weights_only=True)
            optimizer.load_state_dict(state["optimizer"])
        except Exception as e:  # pickle errors, truncated files, another optimiser's state
            raise WsclocError(f"{path}: cannot resume from it ({type(e).__name__}: {str(e).splitlines()[0]}); "
                              "pass --overwrite to train again") from None
        # the dropout masks of an interrupted run continue exactly where they stopped
        torch.set_rng_state(state["torch_rng"].cpu())
        if "cuda_rng" in state and torch.cuda.is_available():
            torch.cuda.set_rng_state_all([t.cpu() for t in state["cuda_rng"]])
