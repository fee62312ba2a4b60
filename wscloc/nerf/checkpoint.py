"""Checkpoints of a WFT-NeRF training run: RUN/nerf/checkpoints/step_NNNNNNN.safetensors.

One file per saved step, written atomically; the newest ``keep_checkpoints`` are kept.  A file
holds the model (``model.*``), the pose corrections (``poses.*``), both optimisers' states
(``optim.field.*``, ``optim.pose.*``) and the sampling RNG (``rng.sample``) as tensors, and as
metadata the format tag, the step, the training-trajectory config, the frame names and the
scene normalisation.  A resume restores all of it, so it continues exactly where an
uninterrupted run would be.  This module is the one place that knows the file names.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from safetensors import SafetensorError
from safetensors.torch import safe_open, save

from ..errors import WsclocError
from ..io import atomic_write_bytes
from .sampling import SceneNormalization

if TYPE_CHECKING:  # the trainer imports this module
    from .trainer import Trainer

CHECKPOINT_FORMAT = "wscloc-nerf-checkpoint-1"
_PATTERN = "step_*.safetensors"  # zero-padded steps: name order is step order


def checkpoints_dir(nerf_dir: str | Path) -> Path:
    """Where the checkpoints of a NeRF output directory (RUN/nerf) live."""
    return Path(nerf_dir) / "checkpoints"


def checkpoint_path(nerf_dir: str | Path, step: int) -> Path:
    return checkpoints_dir(nerf_dir) / f"step_{step:07d}.safetensors"


def checkpoint_paths(nerf_dir: str | Path) -> list[Path]:
    """The checkpoints of RUN/nerf, oldest first (empty when there are none)."""
    return sorted(checkpoints_dir(nerf_dir).glob(_PATTERN))


def latest_checkpoint(nerf_dir: str | Path) -> Path | None:
    found = checkpoint_paths(nerf_dir)
    return found[-1] if found else None


def strip_prefix(tensors: dict, prefix: str) -> dict:
    """The tensors whose names start with ``prefix``, named without it."""
    return {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}


def read_checkpoint(path: str | Path) -> tuple[dict, dict[str, torch.Tensor]]:
    """(metadata, tensors) of a checkpoint; WsclocError for an unreadable or foreign file."""
    path = Path(path)
    if not path.is_file():
        raise WsclocError(f"{path}: checkpoint not found")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = dict(f.metadata() or {})
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise WsclocError(f"{path}: corrupt or unreadable checkpoint ({e}); delete it to resume from an older one, "
                          f"or pass --overwrite") from None
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise WsclocError(f"{path}: not a wscloc NeRF checkpoint (format {meta.get('format')!r}, "
                          f"expected {CHECKPOINT_FORMAT!r})")
    for k in ("step", "config", "frames", "normalization"):
        if k not in meta:
            raise WsclocError(f"{path}: checkpoint metadata lacks {k!r}")
    return meta, tensors


# -- a trainer's state ---------------------------------------------------------------------------


def trainer_tensors(tr: Trainer) -> dict[str, torch.Tensor]:
    """Everything of ``tr`` a resume needs, as named CPU tensors."""
    out = {}
    for k, v in tr.model.state_dict().items():
        out["model." + k] = v
    for k, v in tr.poses.state_dict().items():
        out["poses." + k] = v
    for name, opt in (("field", tr.field_opt), ("pose", tr.pose_opt)):
        for pid, st in opt.state_dict()["state"].items():
            for key, val in st.items():
                out[f"optim.{name}.{pid}.{key}"] = val if isinstance(val, torch.Tensor) else torch.tensor(val)
    out["rng.sample"] = tr.generator.get_state()
    out["frames.active"] = tr.active.clone()
    return {k: v.detach().cpu().clone().contiguous() for k, v in out.items()}


def _metadata(tr: Trainer) -> dict:
    return {"format": CHECKPOINT_FORMAT, "step": str(tr.step),
            "config": json.dumps(tr.cfg.trajectory_dict(), sort_keys=True),
            "frames": json.dumps(list(tr.data.names)),
            "normalization": json.dumps(tr.norm.to_dict()),
            "placements": json.dumps({"placed": tr.placements, "failed": tr.failed_placements})}


def save_trainer(tr: Trainer, nerf_dir: str | Path) -> Path:
    """Write ``tr``'s state as the checkpoint of its step; drop all but the newest
    ``keep_checkpoints`` (at least one)."""
    path = checkpoint_path(nerf_dir, tr.step)
    atomic_write_bytes(path, save(trainer_tensors(tr), metadata=_metadata(tr)))
    for old in checkpoint_paths(nerf_dir)[: -max(tr.cfg.keep_checkpoints, 1)]:
        old.unlink(missing_ok=True)
    return path


def load_trainer(tr: Trainer, path: str | Path) -> None:
    """Restore model, poses, optimiser states, RNG and step of ``tr`` from ``path``.  A corrupt
    file, another format, a different configuration or different frames is a WsclocError."""
    path = Path(path)
    meta, tensors = read_checkpoint(path)
    saved_cfg = json.loads(meta.get("config", "{}"))
    mine = json.loads(json.dumps(tr.cfg.trajectory_dict(), sort_keys=True))
    if saved_cfg != mine:
        diff = sorted(k for k in set(saved_cfg) | set(mine) if saved_cfg.get(k) != mine.get(k))
        detail = "; ".join(f"{k}: {saved_cfg.get(k)!r} -> {mine.get(k)!r}" for k in diff[:6])
        raise WsclocError(f"{path}: checkpoint was trained with a different configuration ({detail}); "
                          f"rerun with the same options or pass --overwrite to start over")
    if json.loads(meta.get("frames", "[]")) != list(tr.data.names):
        raise WsclocError(f"{path}: checkpoint was trained on different frames than the run's labels now hold; "
                          f"pass --overwrite to start over")
    tr.norm = SceneNormalization.from_dict(json.loads(meta["normalization"]))
    try:
        tr.model.load_state_dict(strip_prefix(tensors, "model."), strict=True)
        tr.poses.load_state_dict(strip_prefix(tensors, "poses."), strict=True)
    except RuntimeError as e:
        raise WsclocError(f"{path}: checkpoint does not match this model ({str(e).splitlines()[0]}...)") from None
    tr.model.to(tr.device)
    tr.poses.to(tr.device)
    for name, opt in (("field", tr.field_opt), ("pose", tr.pose_opt)):
        sd = opt.state_dict()
        state: dict = {}
        for k, v in strip_prefix(tensors, f"optim.{name}.").items():
            pid, key = k.split(".", 1)
            state.setdefault(int(pid), {})[key] = v
        sd["state"] = state
        try:
            opt.load_state_dict(sd)
        except (ValueError, KeyError, RuntimeError) as e:
            raise WsclocError(f"{path}: optimiser state does not match this model ({e})") from None
    tr.generator.set_state(tensors["rng.sample"])
    if "frames.active" in tensors:
        tr.active = tensors["frames.active"].bool().clone()
        placements = json.loads(meta.get("placements", "{}"))
        tr.placements, tr.failed_placements = placements.get("placed", {}), placements.get("failed", {})
        tr._build_epipolar()
    tr.step = int(meta["step"])
