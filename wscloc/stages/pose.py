"""Stage 4, ``wscloc pose RUN`` (WFT-Pose), and ``wscloc localize RUN IMAGES... --out FILE``.

``main(config, run)`` trains one pose regressor (`wscloc.pose.train.PoseTrainer`) on the run's
labels with TE-based random view synthesis rendered by the frozen WFT-NeRF and the inter-frame
geometric loss, into RUN/pose/ (or RUN/pose/NAME/ with ``config.name``).  The parser is
generated from `PoseTrainConfig`; ``--preset`` takes the run presets' pose settings (default
``standard``: what ``wscloc run`` trains).

"""

from __future__ import annotations

import sys
from pathlib import Path

from ..config import (Option, StageCommand, add_training_processes, apply_torch_threads, config_from_dict, merge, nest,
                      overrides_from_args)
from ..presets import stage_preset
from ..pose.config import LOSS_WEIGHTINGS, ROTATIONS, PoseTrainConfig
from ..pose.train import PoseTrainer
from ..run_dir import RunDir


def main(config: PoseTrainConfig, run: str | Path | RunDir, *, overwrite: bool = False, progress: bool = True,
         log=None, renderer=None) -> dict:
    """Train (or resume) the pose model ``config.name`` of ``run``; returns its model.json.
    ``renderer``: the frozen radiance field (None: the run's WFT-NeRF, loaded when needed)."""
    log = log or (lambda m: print(m, file=sys.stderr))
    return PoseTrainer(run, config, renderer=renderer, log=log, progress=progress, overwrite=overwrite).train()


def _interpolated(text: str) -> bool:
    if text not in ("use", "drop"):
        raise ValueError(text)
    return text == "use"


OPTIONS = (
    Option("--model", "model", "regressor: posenet (ResNet-34) or dfnet (VGG-16)"),
    Option("--name", "name", "train into RUN/pose/NAME/ (several models side by side; `wscloc run` trains "
           "'baseline' and 'wscloc'); default RUN/pose/", type=str),
    Option("--backbone", "backbone", "torchvision backbone instead of the model's default: resnet18, resnet34, "
           "resnet50, vgg16, mobilenet_v2, mobilenet_v3_small (small ones suit CPUs)", type=str),
    Option("--pretrained", "pretrained", "initial backbone weights: imagenet (torchvision's ImageNet weights from "
           "torch's hub cache, $TORCH_HOME/hub/checkpoints, downloaded there if missing; offline and not cached: "
           "trains from scratch and says so), none (from scratch), or a local torchvision state dict (.pth or "
           ".safetensors); default: imagenet (every run preset's)", type=str,
           metavar="{imagenet,none,FILE}"),
    Option("--norm", "norm", "backbone normalisation (default: batch when weights were loaded, group when training "
           "from scratch: BatchNorm statistics are unreliable on a few dozen small images)", type=str,
           choices=("batch", "group")),
    Option("--labels", "labels", "train on the weak SfM labels or the WFT-NeRF refined ones",
           choices=("initial", "refined")),
    Option("--interpolated", "use_interpolated", "frames whose label the label stage interpolated (SfM did not "
           "register them): drop them (default; their guesses can be far off even after WFT-NeRF) or use them",
           type=_interpolated, metavar="{use,drop}"),
    Option("--no-rvs", "rvs", "no random view synthesis", const=False),
    Option("--no-if", "interframe", "no inter-frame geometric loss", const=False),
    Option("--width", "input_width", "input width of the regressor (default: working width, at most 160)", type=int),
    Option("--height", "input_height", "input height (default: from the width and the aspect ratio)", type=int),
    Option("--steps", "steps", "optimiser steps"),
    Option("--batch-size", "batch_size", "images per step besides the inter-frame pairs"),
    Option("--lr", "lr", "Adam learning rate, cosine-decayed"),
    Option("--rotation-weight", "rotation_weight", "posenet: beta of ||t - t_hat|| + beta ||q - q_hat||, "
           "translations normalised by the label spread"),
    Option("--rotation", "rotation", "posenet: what the head regresses for the rotation: quaternion (default), 6d "
           "(two matrix columns, Gram-Schmidt) or svd (a 3x3 matrix projected to a rotation, as DFNet)", type=str,
           choices=ROTATIONS),
    Option("--loss-weighting", "loss_weighting", "posenet: fixed (beta = --rotation-weight) or learned (translation and "
           "rotation weights trained with the network, homoscedastic uncertainty)", type=str, choices=LOSS_WEIGHTINGS),
    Option("--rvs-translation", "rvs_config.translation_m", "view synthesis: per-axis translation range in metres",
           metavar="M"),
    Option("--rvs-rotation", "rvs_config.rotation_deg", "view synthesis: per-axis rotation range in degrees",
           metavar="DEG"),
    Option("--rvs-views", "rvs_config.views_per_frame", "synthetic views per kept frame (default: the run's "
           "--every, x5 at 20 %, x10 at 10 %)", type=int, metavar="N"),
    Option("--rvs-refresh", "rvs_config.refresh_epochs", "redraw the synthetic views every this many epochs",
           metavar="EPOCHS"),
    Option("--units-per-metre", "rvs_config.units_per_metre", "label units per metre for the view-synthesis ranges "
           "(default: the labels' Sim(3) to ground truth when known, else the camera spread taken as 2 m)",
           type=float),
    Option("--if-pairs", "if_pairs", "inter-frame pairs per step"),
    Option("--if-matches", "if_matches", "matches sampled per pair"),
    Option("--if-point-weight", "if_point_weight", "weight of the point loss"),
    Option("--if-kl-weight", "if_kl_weight", "weight of the KL term"),
    Option("--if-start", "if_start", "fraction of the steps before the inter-frame loss starts"),
    Option("--val-fraction", "val_fraction", "kept training frames held out for validation (never the test split)"),
    Option("--seed", "seed", "random seed (also of the view synthesis)"),
    Option("--device", "device", "torch device (default: cuda when available, else cpu)", type=str),
)


def preset_overrides(preset_name: str, model: str) -> dict:
    """The pose settings of a run preset for regressor ``model``: a preset's backbone is
    PoseNet's; other models keep their own."""
    overrides = stage_preset("pose", preset_name)
    if model != "posenet":
        overrides.pop("backbone", None)
    return overrides


def _pose_command(args) -> int:
    apply_torch_threads(args)
    given = overrides_from_args(args)
    base = preset_overrides(args.preset, given.get("model", PoseTrainConfig.model))
    if "seed" in given:  # one seed for the regressor and its synthetic views
        base["rvs_config"] = {"seed": given["seed"]}
    config = config_from_dict(PoseTrainConfig, merge(base, nest(given)), "pose configuration")
    main(config, args.run, overwrite=args.overwrite, progress=not args.quiet)
    return 0


POSE = StageCommand(
    name="pose", description=(
        "Train a pose regressor on the run's labels with TE-based random view synthesis (rendered by the frozen "
        "WFT-NeRF) and the inter-frame geometric loss. `--labels initial --no-rvs --no-if` trains the paper's "
        "baseline (the regressor on raw SfM labels). Resumes from RUN/pose/checkpoint.* when interrupted; logs to "
        "RUN/pose/tensorboard/."
    ),
    config=PoseTrainConfig, options=OPTIONS, run=_pose_command,
    positionals=(("run", dict(metavar="RUN", help="run directory")),),
    preset_kind="pose", default_preset="standard",
    overwrite_help="discard this model (RUN/pose/ or RUN/pose/NAME/) and train again",
    extra=add_training_processes,
)


def register(sub) -> None:
    POSE.register(sub)
