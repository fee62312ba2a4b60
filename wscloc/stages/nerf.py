"""``wscloc nerf RUN`` (stage 3, WFT-NeRF) and ``wscloc render RUN`` (images and depth from the
trained radiance field)."""

from __future__ import annotations

import json

ABLATIONS = {
    "no_scale": ("use_scale", False, "SE(3) corrections only (no per-frame scale)"),
    "no_time": ("time_encoding", "none", "no explicit time encoding"),
    "no_c2f": ("coarse_to_fine", False, "full positional encoding from the first step (no coarse-to-fine)"),
    "no_transient": ("transient", False, "no transient head (plain MSE loss)"),
    "uniform_rays": ("uniform_rays", True, "uniform rays only (no SIFT-keypoint rays; implies no reprojection loss)"),
    "no_match": ("match_weight", 0.0, "no keypoint reprojection loss (beyond the paper; the paper preset has none)"),
    "no_epipolar": ("epipolar_weight", 0.0, "no epipolar loss of the verified matches (beyond the paper; the paper "
                                            "preset has none)"),
}


def _parse_value(text: str):
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def config_from_args(args):
    from ..errors import WsclocError
    from ..nerf.train import make_config

    overrides: dict = {}
    for item in args.set or []:
        if "=" not in item:
            raise WsclocError(f"--set expects KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        k = k.strip()
        if k.startswith("field."):
            overrides.setdefault("field_options", {})[k[len("field."):]] = _parse_value(v)
        else:
            overrides[k] = _parse_value(v)
    if args.backend is not None:
        overrides["backend"] = args.backend
    for flag, (key, value, _) in ABLATIONS.items():
        if getattr(args, flag):
            overrides[key] = value
    for key in ("steps", "near", "far", "device", "seed"):
        v = getattr(args, key, None)
        if v is not None:
            overrides[key] = v
    try:
        return make_config(args.preset, **overrides)
    except TypeError as e:
        raise WsclocError(f"bad NeRF configuration: {e}") from None


def _nerf_command(args) -> int:
    import torch

    from ..nerf.stage import run_nerf

    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = config_from_args(args)
    run_nerf(args.run, cfg, restart=args.restart, progress_bar=not args.no_progress,
             max_test_views=args.max_test_views)
    return 0


def _read_poses(path):
    """Poses from a text file: lines 'NAME qw qx qy qz tx ty tz' (cam_from_world, hloc format)
    or 16 numbers (one 4x4 camera-to-world matrix).  Returns [(name, c2w)]."""
    from pathlib import Path

    import numpy as np

    from ..errors import WsclocError
    from ..formats.hloc import read_hloc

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
    from pathlib import Path

    import numpy as np

    from ..errors import WsclocError
    from ..io import read_image, write_depth_png, write_image
    from ..nerf.api import NerfRenderer
    from ..run_dir import RunDir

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
    out = Path(args.out) if args.out else run.stage_dir("nerf") / "renders"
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
    import numpy as np
    from matplotlib import colormaps

    ok = np.isfinite(depth)
    out = np.zeros(depth.shape + (3,), np.uint8)
    if ok.any():
        lo, hi = np.percentile(depth[ok], [2, 98])
        v = np.clip((depth - lo) / max(hi - lo, 1e-9), 0, 1)
        rgb = colormaps["turbo"](np.where(ok, v, 0))[..., :3]
        out = np.where(ok[..., None], (rgb * 255).round(), 0).astype(np.uint8)
    return out


def register(sub) -> None:
    p = sub.add_parser(
        "nerf", help="stage 3: WFT-NeRF with sim(3) pose refinement -> RUN/labels/refined, RUN/nerf",
        description="Train the WFT-NeRF radiance field jointly with one sim(3) correction per kept frame, starting "
                    "from RUN/labels/initial.  Resumes from the last checkpoint in RUN/nerf/checkpoints.  Writes the "
                    "refined labels (COLMAP text) to RUN/labels/refined with quality.json when ground truth is known, "
                    "and RUN/nerf/metrics.json (training / test-view PSNR).  TensorBoard logs: RUN/nerf/tb.")
    p.add_argument("run", metavar="RUN")
    p.add_argument("--preset", default="small", help="paper (DFNet NeRF-H scale, GPU), small (MLP at CPU size, default), fast (grid backend, "
                        "what `wscloc run` uses), tiny (tests)")
    p.add_argument("--backend", default=None, help="field backend: mlp (paper-faithful) or grid (fast)")
    p.add_argument("--steps", type=int, default=None, help="training steps (preset's by default)")
    p.add_argument("--near", type=float, default=None, help="near z-depth in normalised scene units (default: derived)")
    p.add_argument("--far", type=float, default=None, help="far z-depth in normalised scene units (default: derived)")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--device", default=None, help="auto (default: cuda if available), cpu, cuda, cuda:1 ...")
    for flag, (_, _, text) in ABLATIONS.items():
        p.add_argument("--" + flag.replace("_", "-"), action="store_true", help=f"ablation: {text}")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override any NerfConfig key (JSON value), e.g. --set lr_phi=5e-4, --set field.width=128; "
                        "keys: see wscloc/nerf/train.py NerfConfig")
    p.add_argument("--restart", action="store_true", help="discard existing checkpoints and start over")
    p.add_argument("--max-test-views", type=int, default=20, help="test views rendered for the test PSNR (0 = all)")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = torch's default)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_nerf_command)

    r = sub.add_parser(
        "render", help="images and depth maps from the trained radiance field",
        description="Render RGB and depth from RUN/nerf at the refined pose of a training frame (--frame) or at poses "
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
