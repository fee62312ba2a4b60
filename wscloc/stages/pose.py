"""`wscloc pose RUN` (stage 4, WFT-Pose) and `wscloc localize RUN IMAGES... --out FILE`.

The parsers only collect options into `PoseTrainConfig` / arguments of `localize_run`; the
work is in wscloc.pose.  Heavy imports stay inside the command functions.
"""

from __future__ import annotations

import sys


def _pose(args) -> int:
    from ..pose.config import PoseTrainConfig, RVSConfig
    from ..pose.train import train_pose

    rvs = RVSConfig(
        translation_m=args.rvs_translation, rotation_deg=args.rvs_rotation, views_per_frame=args.rvs_views,
        refresh_epochs=args.rvs_refresh, units_per_metre=args.units_per_metre, seed=args.seed,
    )
    config = PoseTrainConfig(
        model=args.model, backbone=args.backbone, pretrained=args.pretrained, norm=args.norm, input_width=args.width,
        use_interpolated=args.interpolated == "use",
        input_height=args.height, labels=args.labels, rvs=not args.no_rvs, interframe=not args.no_if,
        steps=args.steps, batch_size=args.batch_size, lr=args.lr, rotation_weight=args.rotation_weight,
        if_pairs=args.if_pairs, if_matches=args.if_matches, if_point_weight=args.if_point_weight,
        if_kl_weight=args.if_kl_weight, if_start=args.if_start, val_fraction=args.val_fraction, seed=args.seed,
        device=args.device, rvs_config=rvs,
    )
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    train_pose(args.run, config, log=lambda m: print(m, file=sys.stderr), progress=not args.quiet,
               overwrite=args.overwrite, name=args.name)
    return 0


def _localize(args) -> int:
    import warnings

    from ..pose.localize import localize_run, note_path

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        loc = localize_run(args.run, args.images, args.out, batch_size=args.batch_size, device=args.device,
                           name=args.name)
    for w in caught:
        print(f"wscloc localize: warning: {w.message}", file=sys.stderr)
    sim3 = loc.meta.get("label_to_gt")
    print(f"wscloc localize: {len(loc.names)} poses (world-to-camera, {loc.meta.get('labels', '?')} label frame) "
          f"-> {args.out}; notes in {note_path(args.out)}", file=sys.stderr)
    if sim3:
        print(f"wscloc localize: label frame -> ground truth: Sim(3) with scale {sim3['scale']:.6g} "
              f"(see {note_path(args.out)})", file=sys.stderr)
    return 0


def register(sub) -> None:
    from ..pose.config import PoseTrainConfig, RVSConfig

    d = RVSConfig()
    c = PoseTrainConfig()
    p = sub.add_parser(
        "pose", help="stage 4: WFT-Pose, train a pose regressor -> RUN/pose/",
        description=(
            "Train a pose regressor on the run's labels with TE-based random view synthesis (rendered by the "
            "frozen WFT-NeRF) and the inter-frame geometric loss. `--labels initial --no-rvs --no-if` trains the "
            "paper's baseline (the regressor on raw SfM labels). Resumes from RUN/pose/checkpoint.* when "
            "interrupted; logs to RUN/pose/tensorboard/."
        ),
    )
    p.add_argument("run", metavar="RUN", help="run directory")
    p.add_argument("--model", default=c.model, help="regressor: posenet (ResNet-34) or dfnet (VGG-16) (default %(default)s)")
    p.add_argument("--backbone", default=None,
                   help="torchvision backbone instead of the model's default: resnet18, resnet34, resnet50, vgg16, "
                        "mobilenet_v2, mobilenet_v3_small (small ones suit CPUs)")
    p.add_argument("--pretrained", default=None, metavar="FILE",
                   help="local file with ImageNet weights of the backbone (torchvision state dict, .pth or "
                        ".safetensors); default: train from scratch. Nothing is downloaded")
    p.add_argument("--norm", default=None, choices=["batch", "group"],
                   help="backbone normalisation (default: group when training from scratch, batch with --pretrained; "
                        "BatchNorm statistics are unreliable on a few dozen small images)")
    p.add_argument("--labels", default=c.labels, choices=["initial", "refined"],
                   help="train on the weak SfM labels or the WFT-NeRF refined ones (default %(default)s)")
    p.add_argument("--interpolated", choices=["use", "drop"], default="drop",
                   help="frames whose label the label stage interpolated (SfM did not register them): drop them "
                        "(default; their guesses can be far off even after WFT-NeRF) or use them")
    p.add_argument("--no-rvs", action="store_true", help="no random view synthesis")
    p.add_argument("--no-if", action="store_true", help="no inter-frame geometric loss")
    p.add_argument("--width", type=int, default=None, help="input width of the regressor (default: working width, at most 160)")
    p.add_argument("--height", type=int, default=None, help="input height (default: from the width and the aspect ratio)")
    p.add_argument("--steps", type=int, default=c.steps, help="optimiser steps (default %(default)s)")
    p.add_argument("--batch-size", type=int, default=c.batch_size, help="images per step besides the inter-frame pairs (default %(default)s)")
    p.add_argument("--lr", type=float, default=c.lr, help="Adam learning rate, cosine-decayed (default %(default)s)")
    p.add_argument("--rotation-weight", type=float, default=c.rotation_weight,
                   help="posenet: beta of ||t - t_hat|| + beta ||q - q_hat||, translations normalised by the label "
                        "spread (default %(default)s)")
    p.add_argument("--rvs-translation", type=float, default=d.translation_m, metavar="M",
                   help="view synthesis: per-axis translation range in metres (default %(default)s)")
    p.add_argument("--rvs-rotation", type=float, default=d.rotation_deg, metavar="DEG",
                   help="view synthesis: per-axis rotation range in degrees (default %(default)s)")
    p.add_argument("--rvs-views", type=int, default=None, metavar="N",
                   help="synthetic views per kept frame (default: the run's --every, x5 at 20%%, x10 at 10%%)")
    p.add_argument("--rvs-refresh", type=int, default=d.refresh_epochs, metavar="EPOCHS",
                   help="redraw the synthetic views every this many epochs (default %(default)s)")
    p.add_argument("--units-per-metre", type=float, default=None,
                   help="label units per metre for the view-synthesis ranges (default: the labels' Sim(3) to ground "
                        "truth when known, else the camera spread taken as 2 m)")
    p.add_argument("--if-pairs", type=int, default=c.if_pairs, help="inter-frame pairs per step (default %(default)s)")
    p.add_argument("--if-matches", type=int, default=c.if_matches, help="matches sampled per pair (default %(default)s)")
    p.add_argument("--if-point-weight", type=float, default=c.if_point_weight, help="weight of the point loss (default %(default)s)")
    p.add_argument("--if-kl-weight", type=float, default=c.if_kl_weight, help="weight of the KL term (default %(default)s)")
    p.add_argument("--if-start", type=float, default=c.if_start,
                   help="fraction of the steps before the inter-frame loss starts (default %(default)s)")
    p.add_argument("--val-fraction", type=float, default=c.val_fraction,
                   help="kept training frames held out for validation (default %(default)s; never the test split)")
    p.add_argument("--seed", type=int, default=c.seed)
    p.add_argument("--device", default=None, help="torch device (default: cuda when available, else cpu)")
    p.add_argument("--threads", type=int, default=0, help="CPU threads for torch (default: torch's choice)")
    p.add_argument("--overwrite", action="store_true", help="discard this model (RUN/pose/ or RUN/pose/NAME/) and train again")
    p.add_argument("--name", default=None,
                   help="train into RUN/pose/NAME/ (several models side by side; `wscloc run` trains 'baseline' "
                        "and 'wscloc'); default RUN/pose/")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_pose)

    q = sub.add_parser(
        "localize", help="poses of new images with the trained regressor, hloc format",
        description=(
            "Write one line per image, 'name qw qx qy qz tx ty tz' (world-to-camera, in the frame of the labels "
            "the regressor was trained on), and FILE.json with that frame and its Sim(3) to ground truth when "
            "known. Images must be RGB; another size is resized (with a warning) if the aspect ratio matches the "
            "training images, else refused."
        ),
    )
    q.add_argument("run", metavar="RUN", help="run directory with a trained pose model (RUN/pose/)")
    q.add_argument("images", metavar="IMAGES", nargs="*", help="image files or directories of images")
    q.add_argument("--out", required=True, metavar="FILE", help="output file (hloc format)")
    q.add_argument("--batch-size", type=int, default=32)
    q.add_argument("--name", default=None, help="the pose model in RUN/pose/NAME/ (default RUN/pose/)")
    q.add_argument("--device", default=None, help="torch device (default: cuda when available, else cpu)")
    q.set_defaults(func=_localize)
