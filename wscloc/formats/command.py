"""``wscloc info DATA`` and ``wscloc convert DATA OUT --to FORMAT``."""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from pathlib import Path

import numpy as np

from ..errors import WsclocError
from .scenes import READERS, load_scene, write_scene

READ_FORMATS = tuple(READERS)
WRITE_FORMATS = ("colmap", "transforms", "7scenes")


def _add_input_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--format", choices=READ_FORMATS, help="input format (default: detected from the files)")
    p.add_argument(
        "--poses-as",
        choices=("gt", "input"),
        help="treat the dataset's poses as ground truth (gt) or as input weak labels (input); default: gt for "
        "7scenes/cambridge, input for colmap/transforms unless the files say otherwise",
    )
    p.add_argument("--fov-deg", type=float,
                   help="photos / video: horizontal field of view in degrees (default: EXIF focal, else 60)")
    p.add_argument("--focal-px", type=float, help="photos / video: focal length in pixels (fx = fy)")
    p.add_argument("--fps", type=float, help="video: frames kept per second of video")
    p.add_argument("--num-frames", type=int,
                   help="video: keep about this many frames spread over the clip (default 100; ignored with --fps)")
    p.add_argument("--max-frames", type=int, help="video: keep at most this many frames (from the start)")


def register(sub) -> None:
    p = sub.add_parser(
        "info",
        description="Print the splits, sequences, image sizes, intrinsics and pose extent of a dataset.",
    )
    p.add_argument("data", metavar="DATA", help="dataset folder, a transforms.json file or a video file")
    _add_input_options(p)
    p.set_defaults(func=run_info)

    p = sub.add_parser(
        "convert",
        description="Convert DATA to another format at OUT (which must not exist or be empty). Images are "
        "copied; the output appears only when complete.",
    )
    p.add_argument("data", metavar="DATA", help="dataset folder, a transforms.json file or a video file")
    p.add_argument("out", metavar="OUT", help="output folder (must not exist or be empty)")
    p.add_argument("--to", required=True, choices=WRITE_FORMATS, help="output format")
    _add_input_options(p)
    p.set_defaults(func=run_convert)


def _load(args):
    return load_scene(args.data, args.format, poses_as=args.poses_as, fov_deg=args.fov_deg, focal_px=args.focal_px,
                      fps=args.fps, num_frames=args.num_frames, max_frames=args.max_frames)


def run_convert(args) -> int:
    out = Path(args.out)
    # Refuse a bad OUT before spending time on loading.
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise WsclocError(f"{out}: already exists and is not empty (choose another output or remove it)")
    scene = _load(args)
    write_scene(scene, out, args.to)
    print(f"wrote {len(scene.frames)} frames ({scene.source_format} -> {args.to}) to {out}")
    return 0


def describe(scene) -> str:
    """A human-readable summary of a scene: splits, sequences, sizes, intrinsics, poses."""

    lines = [f"{scene.root}: format {scene.source_format}, {len(scene.frames)} frames"]
    lines.append(f"  splits: train {len(scene.train)}, test {len(scene.test)}")
    lines.append("  sequences:")
    for split in ("train", "test"):
        for seq, frames in scene.sequences(split).items():
            t = [f.time_index for f in frames]
            lines.append(f"    {split:5s} {seq}: {len(frames)} frames, time {min(t)}..{max(t)}")
    sizes = Counter((f.intrinsics.width, f.intrinsics.height) for f in scene.frames)
    lines.append("  resolution: " + ", ".join(f"{w}x{h} ({n} frames)" for (w, h), n in sizes.most_common()))
    intr = Counter(f.intrinsics for f in scene.frames)
    shown = intr.most_common(5)
    lines.append(f"  intrinsics ({len(intr)} distinct):")
    for k, n in shown:
        dist = f" dist={list(k.dist)}" if k.dist else ""
        lines.append(
            f"    {k.width}x{k.height} fx={k.fx:.6g} fy={k.fy:.6g} cx={k.cx:.6g} cy={k.cy:.6g}{dist} ({n} frames)"
        )
    if len(intr) > len(shown):
        fx = np.array([f.intrinsics.fx for f in scene.frames])
        lines.append(f"    ... fx from {fx.min():.6g} to {fx.max():.6g}, median {np.median(fx):.6g}")
    for attr, label in (("gt_c2w", "ground-truth poses"), ("input_c2w", "input poses")):
        posed = [f for f in scene.frames if getattr(f, attr) is not None]
        if not posed:
            lines.append(f"  {label}: none")
            continue
        centres = np.array([getattr(f, attr)[:3, 3] for f in posed])
        lo, hi = centres.min(0), centres.max(0)
        path = 0.0
        for frames in scene.sequences().values():
            c = np.array([getattr(f, attr)[:3, 3] for f in frames if getattr(f, attr) is not None])
            if len(c) > 1:
                path += float(np.linalg.norm(np.diff(c, axis=0), axis=1).sum())
        lines.append(f"  {label}: {len(posed)} of {len(scene.frames)} frames ({attr}; lengths in dataset units)")
        lines.append(
            "    camera centres: " + ", ".join(f"{a} [{l:.4g}, {h:.4g}]" for a, l, h in zip("xyz", lo, hi))
            + f" (extent {' x '.join(f'{d:.4g}' for d in hi - lo)})"
        )
        lines.append(f"    path length (consecutive frames per sequence): {path:.4g}")
    depth = sum(f.depth_path is not None for f in scene.frames)
    if depth:
        lines.append(f"  depth maps: {depth} frames")
    extra = scene.extra or {}
    if extra.get("unlisted_sequences"):
        lines.append(f"  left out (in no split file): {', '.join(extra['unlisted_sequences'])}")
    if extra.get("focal_from_median"):
        lines.append(f"  {extra['focal_from_median']} images not in reconstruction.nvm got its median focal length")
    if extra.get("unposed_images"):
        lines.append(f"  {extra['unposed_images']} images of the COLMAP model have no pose and are left out")
    if "intrinsics" in extra:
        lines.append(f"  intrinsics {extra['intrinsics']}" + ("; the label stage lets SfM refine them"
                                                              if extra.get("intrinsics_guessed") else ""))
    if "video" in extra:
        v = extra["video"]
        lines.append(f"  video: {v['frames']} frames at {v['fps']:.4g} fps, 1 in {v['stride']} kept "
                     f"(decoded into {v['frames_dir']})")
    return "\n".join(lines)


def run_info(args) -> int:
    scene = _load(args)
    sys.stdout.write(describe(scene) + "\n")
    return 0
