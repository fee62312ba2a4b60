"""``wscloc synth OUT``: write the built-in synthetic scene in the 7-Scenes layout."""

from __future__ import annotations

import argparse
import time

from .. import presets
from ..errors import WsclocError
from ..io import read_json
from .degrade import SWITCHES
from .generate import preset_config, synthesize

HELP = """\
Render a built-in synthetic scene: a textured box room (real photographs from
scikit-image as textures) with textured boxes inside, seen along handheld-like camera
paths, a street walked along, or an object seen from rings of views, with exact
camera-to-world poses and depth.  Output in the 7-Scenes layout:
OUT/seq-NN/frame-NNNNNN.{color.png,depth.png,pose.txt}, TrainSplit.txt, TestSplit.txt,
intrinsics.json, synth.json.

presets:
  tiny   64 x 48 pixels, 3 sequences x 10 frames (2 train, 1 test), clean: renders in seconds
  room   320 x 240 pixels (7-Scenes field of view, fx = 292.5), a room of about 5 x 4.3 x 2.6 m
         with 8-14 boxes, 6 sequences x 80 frames (train 1, 2, 4, 6; test 3, 5), about 4 cm
         and 1.5-2 degrees of motion per frame, with every capture degradation on; about
         150 s of CPU time (about 80 s on 2 idle cores)
  street 320 x 240 pixels, a 60-80 m street with facades, sky (depth 0), sunlight and
         shadows, pedestrians and carts passing; 2 training walks and a test walk
         (sequence 3, between the two) of 170 frames at a walking pace (18 cm a frame), on
         lanes 1.5-3 m apart, depths 2-100 m, with every capture degradation on
  object 320 x 240 pixels, an object of 3-5 stacked textured boxes on a table in a plain
         studio; 2 training rings and a test ring (sequence 3) of 48 views at elevations of
         20, 45 and 32 degrees, all looking at it; exposure drift and noise only
  street-tiny, object-tiny   40 x 30 pixels, a handful of clean frames: for tests

degradations (defaults: on for room and street, off for the tiny presets): motion blur
(mean of sub-frame renders over a per-frame exposure time along the path), exposure
(per-frame gain, gamma and white balance drifting like auto-exposure), noise (shot + read
noise before 8-bit quantisation), rolling shutter (one pose per image row, top row
first).  The stored pose and depth are always those of the nominal instant (exposure
centre, middle row).

Settings apply in this order: the preset, then --config, then --degrade/--no-degrade, then
the single-degradation switches and the other options.  The same settings give the same bytes.
"""


def register(sub) -> None:
    p = sub.add_parser(
        "synth", description=HELP, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("out", metavar="OUT", help="output directory (must not exist or be empty, unless --overwrite)")
    p.add_argument("--preset", choices=presets.names("synth"), default="room", help="scene and capture preset (default: room)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the scene, paths and captures (default: 0)")
    p.add_argument("--config", metavar="FILE",
                   help="JSON object overriding preset settings, with the keys of synth.json's \"config\" "
                        "(width, height, focal, sequences, frames, test_sequences, step_m, degradations: {...})")
    p.add_argument("--degrade", action=argparse.BooleanOptionalAction, default=None,
                   help="switch every degradation on or off (default: the preset's)")
    for name, what in (
        ("motion-blur", "motion blur"), ("exposure", "per-frame exposure changes"),
        ("noise", "sensor noise"), ("rolling-shutter", "rolling shutter"),
    ):
        p.add_argument(f"--{name}", dest=name.replace("-", "_"), action=argparse.BooleanOptionalAction,
                       default=None, help=f"{what} on or off")
    p.add_argument("--width", type=int, help="image width in pixels (height follows the preset's aspect unless given)")
    p.add_argument("--height", type=int, help="image height in pixels")
    p.add_argument("--sequences", type=int, help="number of sequences")
    p.add_argument("--frames", type=int, help="frames per sequence")
    p.add_argument("--test-sequences", metavar="N,N", help="comma-separated 1-based test sequence numbers")
    p.add_argument("--workers", type=int, default=None,
                   help="render in this many processes; the output is the same (default: 2 for datasets of "
                        "more than about 64 frames at 320x240, else 1)")
    p.add_argument("--overwrite", action="store_true", help="replace OUT if it exists (atomically, on success)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def config_from_args(args) -> "SynthConfig":  # noqa: F821

    cfg = preset_config(args.preset, args.seed)
    if args.config:
        cfg = cfg.with_overrides(read_json(args.config), where=str(args.config))
        if cfg.preset != args.preset:
            raise WsclocError(f"{args.config}: preset {cfg.preset!r} differs from --preset {args.preset!r}")
    overrides: dict = {}
    deg = {}
    if args.degrade is not None:
        deg.update({k: bool(args.degrade) for k in SWITCHES})
    for k in SWITCHES:
        if getattr(args, k) is not None:
            deg[k] = bool(getattr(args, k))
    if deg:
        overrides["degradations"] = deg
    if args.width is not None or args.height is not None:
        w = args.width if args.width is not None else round(args.height * cfg.width / cfg.height)
        h = args.height if args.height is not None else round(args.width * cfg.height / cfg.width)
        overrides.update(width=w, height=h)
    for k in ("sequences", "frames"):
        if getattr(args, k) is not None:
            overrides[k] = getattr(args, k)
    if args.test_sequences is not None:
        try:
            overrides["test_sequences"] = [int(x) for x in args.test_sequences.split(",") if x.strip()]
        except ValueError:
            raise WsclocError(f"--test-sequences: expected comma-separated integers, got {args.test_sequences!r}") from None
    elif "sequences" in overrides:
        # Keep the preset's test sequences that still exist, else the last one (none if only one).
        n = overrides["sequences"]
        kept = [i for i in cfg.test_sequences if i <= n]
        overrides["test_sequences"] = [] if n == 1 else (kept if kept and len(kept) < n else [n])
    return cfg.with_overrides(overrides, where="command line") if overrides else cfg


def run(args) -> int:
    if args.workers is not None and args.workers < 1:
        raise WsclocError(f"--workers: expected a positive integer, got {args.workers}")
    cfg = config_from_args(args)
    start = time.perf_counter()
    meta = synthesize(args.out, cfg, overwrite=args.overwrite, progress=not args.quiet, workers=args.workers)
    n = sum(s["frames"] for s in meta["sequences"].values())
    on = [k for k, v in cfg.degradations.to_dict().items() if v is True]
    print(
        f"wscloc synth: {n} frames in {len(meta['sequences'])} sequences ({cfg.width}x{cfg.height}, "
        f"degradations: {', '.join(on) or 'none'}) -> {args.out} in {time.perf_counter() - start:.1f} s"
    )
    return 0
