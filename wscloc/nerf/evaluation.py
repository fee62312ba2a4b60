"""How well a trained radiance field renders: PSNR of training views at their refined poses
and of test views at their ground-truth poses mapped into the label frame."""

from __future__ import annotations

import cv2
import numpy as np

from ..geometry import align_poses_sim3, umeyama
from ..io import read_image
from ..metrics import alignment_mask
from ..run_dir import RunDir
from .api import NerfRenderer, psnr_np
from .data import TestView, TrainingData
from .trainer import Trainer


def _at_width(img: np.ndarray, intr, width: int):
    """(image, intrinsics) area-downsampled to ``width`` when it is smaller than the image's."""
    if not 0 < width < img.shape[1]:
        return img, intr
    height = max(1, round(img.shape[0] * width / img.shape[1]))
    return cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA), intr.scaled(width, height)


def training_view_psnr(renderer: NerfRenderer, data: TrainingData, max_frames: int, width: int = 0) -> dict:
    """PSNR of whole training images at the refined poses with their own codes (static +
    transient composite, as trained) on up to ``max_frames`` evenly spaced frames, rendered at
    most ``width`` wide (0: full size)."""
    n = len(data.names)
    pick = np.unique(np.linspace(0, n - 1, min(max_frames, n)).round().astype(int)) if max_frames > 0 else np.arange(n)
    vals, vals_static = [], []
    for i in pick:
        name = data.names[i]
        c = renderer.codes_for_frame(name)
        img, intr = _at_width(data.images[i], data.intrinsics[i], width)
        gt = img.astype(np.float64) / 255.0
        P = renderer.refined_c2w(name)
        vals.append(psnr_np(renderer.render(P, intr, c, with_transient=True).rgb[0], gt))
        vals_static.append(psnr_np(renderer.render(P, intr, c).rgb[0], gt))
    return {"frames": [data.names[i] for i in pick], "psnr": vals, "psnr_mean": float(np.mean(vals)),
            "psnr_static_mean": float(np.mean(vals_static))}


def test_view_psnr(renderer: NerfRenderer, data: TrainingData, max_views: int, pose_steps: int = 0,
                   read=None, width: int = 0) -> dict | None:
    """PSNR of test views rendered at their ground-truth poses mapped into the label frame by
    ONE Sim(3) (Umeyama, ground-truth centres -> refined centres of the TRAINING frames whose
    labels were not interpolated);
    appearance from the test image's histogram, time code of the nearest training frame; with
    ``pose_steps`` > 0 also after a test-time pose optimisation."""
    if data.gt_c2w is None or not data.test:
        return None
    refined = renderer.refined_c2w()
    fit = alignment_mask(data.fit_frames())
    s, R, t = umeyama(data.gt_c2w[fit, :3, 3], refined[fit, :3, 3], with_scale=True)
    views = data.test
    if 0 < max_views < len(views):
        views = [views[i] for i in np.unique(np.linspace(0, len(views) - 1, max_views).round().astype(int))]
    out = {"views": [], "psnr": [], "psnr_optimised": []}
    for v in views:
        img = v.image if v.image is not None else read(v)
        intr = v.intrinsics
        if (intr.width, intr.height) != (img.shape[1], img.shape[0]):
            intr = intr.scaled(img.shape[1], img.shape[0])
        img, intr = _at_width(img, intr, width)
        P = align_poses_sim3(v.gt_c2w[None], s, R, t)[0]
        codes = renderer.codes_from_histogram(v.histogram, like_frame=renderer.nearest_frame(P))
        gt = img.astype(np.float64) / 255.0
        out["views"].append(v.name)
        out["psnr"].append(psnr_np(renderer.render(P, intr, codes).rgb[0], gt))
        if pose_steps > 0:
            P2 = renderer.optimise_pose(P, img, intr, codes, pose_steps)
            out["psnr_optimised"].append(psnr_np(renderer.render(P2, intr, codes).rgb[0], gt))
    out["psnr_mean"] = float(np.mean(out["psnr"]))
    if out["psnr_optimised"]:
        out["psnr_optimised_mean"] = float(np.mean(out["psnr_optimised"]))
    return out


def trainer_renderer(tr: Trainer) -> NerfRenderer:
    return NerfRenderer(tr.model, tr.poses, tr.norm, tr.cfg, tr.data.names, tr.device, tr.data.sequences,
                        tr.data.time_indices, freeze=False)


def read_test_image(run: RunDir, view: TestView) -> np.ndarray:
    frames = {f.name: f for f in run.frames("test")}
    return read_image(run.image_path(frames[view.name]))
