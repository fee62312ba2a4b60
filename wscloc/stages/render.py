"""``wscloc render RUN``: images and depth maps from a run's trained radiance field, at the
refined pose of a training frame or at poses from a file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib import colormaps

from ..errors import WsclocError
from ..formats.hloc import read_hloc
from ..io import read_image, write_depth_png, write_image
from ..nerf.api import NerfRenderer
from ..run_dir import RunDir


def _read_poses(path):
    """Poses from a text file: lines 'NAME qw qx qy qz tx ty tz' (cam_from_world, hloc format)
    or 16 numbers (one 4x4 camera-to-world matrix).  Returns [(name, c2w)]."""

    path = Path(path)
    try:
        lines = [ln.split("#", 1)[0].strip() for ln in path.read_text().splitlines()]
    except OSError as e:
        raise WsclocError(f"{path}: cannot read ({e})") from None
    tokens = " ".join(lines).split()
    if len(tokens) == 16 and all(_is_float(t) for t in tokens):
        return [(path.stem, np.array([float(t) for t in tokens]).reshape(4, 4))]
    names, c2w = read_hloc(path, normalise=True)
    return [(n.replace("/", "_"), p) for n, p in zip(names, c2w)]


def _is_float(t: str) -> bool:
    try:
        float(t)
        return True
    except ValueError:
        return False


def _render_command(args) -> int:
    run = RunDir(args.run)
    r = NerfRenderer.load(run, device=args.device)
    frames = {f.name: f for f in run.frames()}
    jobs = []  # (output stem, c2w, intrinsics, default codes frame)
    for name in args.frame or []:
        if name not in r.index:
            raise WsclocError(f"--frame {name!r}: not a training frame of the radiance field")
        jobs.append((name.replace("/", "_"), r.refined_c2w(name), frames[name].intrinsics if name in frames else None, name))
    if args.pose:
        for stem, c2w in _read_poses(args.pose):
            jobs.append((stem, c2w, None, None))
    if not jobs:
        raise WsclocError("nothing to render: give --frame NAME (a training frame) or --pose FILE")
    default_intr = frames[r.names[0]].intrinsics
    out = Path(args.out) if args.out else run.nerf_dir / "renders"
    for stem, c2w, intr, own in jobs:
        intr = intr or default_intr
        if args.width or args.height:
            w = args.width or round(intr.width * args.height / intr.height)
            h = args.height or round(intr.height * args.width / intr.width)
            intr = intr.scaled(w, h)
        like = args.time_frame or own or r.nearest_frame(c2w)
        tau = args.tau
        if args.appearance_image:
            codes = r.codes_from_image(read_image(args.appearance_image), tau=tau, like_frame=like)
        else:
            base = r.codes_for_frame(args.appearance_frame or like)
            t = r.codes_for_frame(like).tau if tau is None else tau
            codes = type(base)(base.histogram, t, base.snap_to_seen)
        img = r.render(c2w, intr, codes, with_transient=args.transient)
        write_image(out / f"{stem}.png", (np.clip(img.rgb[0], 0, 1) * 255).round().astype(np.uint8))
        write_depth_png(out / f"{stem}.depth.png", img.depth[0])
        write_image(out / f"{stem}.depth_vis.png", _depth_vis(img.depth[0]))
        print(f"render: {out / (stem + '.png')} (+ .depth.png in label units x 1000, .depth_vis.png)")
    return 0


def _depth_vis(depth):
    ok = np.isfinite(depth)
    out = np.zeros(depth.shape + (3,), np.uint8)
    if ok.any():
        lo, hi = np.percentile(depth[ok], [2, 98])
        v = np.clip((depth - lo) / max(hi - lo, 1e-9), 0, 1)
        rgb = colormaps["turbo"](np.where(ok, v, 0))[..., :3]
        out = np.where(ok[..., None], (rgb * 255).round(), 0).astype(np.uint8)
    return out


def register(sub) -> None:
    r = sub.add_parser(
        "render", description="Render RGB and depth from RUN/nerf at the refined pose of a training frame (--frame) or at poses "
                    "from a file (--pose: lines 'NAME qw qx qy qz tx ty tz' world-to-camera as in hloc results, or one "
                    "4x4 camera-to-world matrix), in the frame of the run's labels.  Codes: the time code of --time-frame "
                    "(default: the rendered frame, or the nearest training frame) or --tau, the appearance of "
                    "--appearance-frame or of the histogram of --appearance-image.")
    r.add_argument("run", metavar="RUN")
    r.add_argument("--frame", action="append", metavar="NAME", help="a training frame (repeatable)")
    r.add_argument("--pose", metavar="FILE", help="poses to render")
    r.add_argument("--out", metavar="DIR", help="output folder (default RUN/nerf/renders)")
    r.add_argument("--time-frame", metavar="NAME", help="take the time code from this training frame")
    r.add_argument("--tau", type=float, default=None, help="explicit time coordinate in [0, 1]")
    r.add_argument("--appearance-frame", metavar="NAME", help="take the appearance code from this training frame")
    r.add_argument("--appearance-image", metavar="PATH", help="appearance code from this image's histogram")
    r.add_argument("--transient", action="store_true", help="include the transient component")
    r.add_argument("--width", type=int, default=0)
    r.add_argument("--height", type=int, default=0)
    r.add_argument("--device", default=None)
    r.set_defaults(func=_render_command)
