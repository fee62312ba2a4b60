"""``wscloc localize RUN IMAGES... --out FILE``: poses of new images with a run's trained pose
regressor, in the hloc format (`wscloc.pose.localize`)."""

from __future__ import annotations

import sys
import warnings

from ..pose.localize import ground_truth_path, localize_run, note_path


def _localize(args) -> int:

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        loc = localize_run(args.run, args.images, args.out, batch_size=args.batch_size, device=args.device,
                           name=args.name, refine=args.refine,
                           log=lambda m: print(f"wscloc localize: {m}", file=sys.stderr))
    for w in caught:
        print(f"wscloc localize: warning: {w.message}", file=sys.stderr)
    sim3 = loc.meta.get("label_to_gt")
    if loc.skipped:
        print(f"wscloc localize: skipped {loc.skipped} files of the given folders that are not colour images "
              f"(depth maps, masks)", file=sys.stderr)
    print(f"wscloc localize: {len(loc.names)} poses from {loc.model_dir} (world-to-camera, in the frame of its "
          f"{loc.meta.get('labels', '?')} labels: arbitrary SfM units unless mapped) -> {args.out}; notes in "
          f"{note_path(args.out)}", file=sys.stderr)
    if loc.regressor_c2w is not None:
        fell = len(loc.names) - sum(a["refined"] for a in loc.refinement["images"].values())
        print(f"wscloc localize: refined against the radiance field: {len(loc.names) - fell} of {len(loc.names)} "
              f"confident; {fell} fell back to the regressor's pose (per-image confidence in {note_path(args.out)})",
              file=sys.stderr)
    if sim3:
        print(f"wscloc localize: label frame -> ground truth: Sim(3) with scale {sim3['scale']:.6g} "
              f"(see {note_path(args.out)}); the poses in ground-truth units (metres) -> "
              f"{ground_truth_path(args.out)}", file=sys.stderr)
    return 0


def register(sub) -> None:
    q = sub.add_parser(
        "localize", description=(
            "Write one line per image, 'name qw qx qy qz tx ty tz' (world-to-camera, in the frame of the labels "
            "the regressor was trained on), and FILE.json with that frame and its Sim(3) to ground truth when "
            "known. Each pose is refined against the run's radiance field unless --no-refine; FILE.json then gives "
            "per image its confidence and the regressor's own pose. Images must be RGB; another size is resized "
            "(with a warning) if the aspect ratio matches the training images, else refused."
        ),
    )
    q.add_argument("run", metavar="RUN", help="run directory with a trained pose model (what `wscloc run` made)")
    q.add_argument("images", metavar="IMAGES", nargs="*",
                   help="image files or directories of images (files there that are not colour images are skipped)")
    q.add_argument("--out", required=True, metavar="FILE", help="output file (hloc format)")
    q.add_argument("--batch-size", type=int, default=32)
    q.add_argument("--name", default=None,
                   help="the pose model, RUN/pose/NAME/ or RUN/NAME/ (default: the run's main one: the model its "
                        "evaluation measured better, else the WSCLoc one)")
    q.add_argument("--no-refine", dest="refine", action="store_false",
                   help="the regressor's poses as they are (default: each refined against the run's radiance field, "
                        "with a calibrated confidence; a pose below it, or with evidence weaker than the calibration's "
                        "right placements, falls back to the regressor's)")
    q.add_argument("--device", default=None, help="torch device (default: cuda when available, else cpu)")
    q.set_defaults(func=_localize)
