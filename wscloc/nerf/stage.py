"""Stage 3 on a run directory: read the prepared frames and the initial labels, train, write
RUN/nerf/ and the refined labels, evaluate.

RUN/nerf/ holds config.json (the :class:`NerfConfig`), checkpoints/step_*.safetensors (the
last ``keep_checkpoints``; resumed automatically), tb/ (TensorBoard), history.json (the
logged training records) and metrics.json (final training / test PSNR, label quality, time,
memory).  RUN/labels/refined/ is a COLMAP text model of the refined labels in the frame of
the initial ones, with wscloc.json (per-frame sim(3) scales), labels.json (per-frame status, as
in the initial labels) and, when ground truth is known, quality.json
(``wscloc.metrics.label_quality``).
"""

from __future__ import annotations

import shutil
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from .._pycolmap import import_pycolmap
from ..errors import WsclocError
from ..io import atomic_write_json, read_image
from ..metrics import alignment_mask, format_quality, label_quality, label_status
from ..run_dir import RunDir
from .api import NerfRenderer, psnr_np
from .sampling import match_pairs, match_table, triangulate_matches
from .train import NerfConfig, TestView, Trainer, TrainingData, pick_device


def load_training_data(run: RunDir, log=print) -> TrainingData:
    """TrainingData from a prepared and labelled run (initial labels in the label frame)."""
    from ..formats.colmap import find_model, read_colmap_poses

    frames = run.frames()
    train = [f for f in frames if f.split == "train"]
    labels_dir = run.labels_dir("initial")
    if not labels_dir.is_dir() or find_model(labels_dir) is None:
        raise WsclocError(f"{run.path}: no initial labels in {labels_dir}; run `wscloc label {run.path}` first")
    poses = read_colmap_poses(labels_dir)
    status = label_status(labels_dir)
    kept = [f for f in train if f.name in poses]
    missing = [f.name for f in train if f.name not in poses]
    if missing:
        log(f"nerf: {len(missing)} kept frame(s) have no initial label and are left out (e.g. {missing[0]})")
    unknown = sorted(set(poses) - {f.name for f in train})
    if unknown:
        raise WsclocError(f"{labels_dir}: labels for images that are not kept training frames of the run: "
                          f"{', '.join(unknown[:3])}; rerun `wscloc label {run.path}`")
    if len(kept) < 2:
        raise WsclocError(f"{labels_dir}: only {len(kept)} kept frame(s) have labels; WFT-NeRF needs at least 2")
    images, intr = [], []
    for f in kept:
        im = read_image(run.image_path(f))
        li = poses[f.name][0]
        k = li if (li.width, li.height) == (im.shape[1], im.shape[0]) else li.scaled(im.shape[1], im.shape[0])
        images.append(im)
        intr.append(k)
    init = np.stack([poses[f.name][1] for f in kept])
    names = [f.name for f in kept]
    # scene points: the SfM points of the labels, else matches triangulated with the labels
    points, source = _label_points(find_model(labels_dir)), "SfM points of the initial labels"
    keypoints = partners = pairs = None
    feats = matches = None
    if run.features_npz.is_file() and run.matches_npz.is_file():
        from ..features import load_features, load_matches

        feats = load_features(run)
        matches = load_matches(run, feats)
        # keypoint rays and the reprojection loss: adjacent pairs; the epipolar loss: all pairs
        keypoints, partners = match_table(len(names), match_pairs(names, feats, matches, adjacent_only=True))
        pairs = match_pairs(names, feats, matches)
    else:
        log("nerf: no prepare/features.npz or matches.npz: uniform rays only")
    if (points is None or len(points) < 20) and feats is not None:
        idx = {n: i for i, n in enumerate(names)}
        fi = [idx.get(n) for n in feats["names"]]
        ok_pairs, ok_matches = [], []
        for (a, b), m in zip(matches["pairs"], matches["matches"]):
            if fi[a] is not None and fi[b] is not None:
                ok_pairs.append((fi[a], fi[b]))
                ok_matches.append(m)
        kp = [np.asarray(feats["keypoints"][feats["index"][n]]) if n in feats["index"] else np.zeros((0, 2)) for n in names]
        points = triangulate_matches(list(init), [k.K for k in intr], kp, np.asarray(ok_pairs).reshape(-1, 2), ok_matches)
        source = "SIFT matches triangulated with the initial labels"
    gt = np.stack([f.gt_c2w for f in kept]) if all(f.gt_c2w is not None for f in kept) else None
    tests = []
    for f in frames:
        if f.split == "test" and f.gt_c2w is not None:
            tests.append(TestView(f.name, None, f.intrinsics, f.gt_c2w, np.asarray(f.histogram)))
    data = TrainingData(
        names=names, images=images, intrinsics=intr, init_c2w=init, histograms=np.stack([f.histogram for f in kept]),
        sequences=[f.sequence for f in kept], time_indices=[f.time_index for f in kept], keypoints=keypoints, partners=partners,
        match_pairs=pairs, points=points, points_source=source, gt_c2w=gt, flags={n: status.get(n, "given") for n in names}, test=tests)
    return data


def _label_points(model_dir: Path | None) -> np.ndarray | None:
    if model_dir is None:
        return None
    try:
        pycolmap = import_pycolmap()

        rec = pycolmap.Reconstruction(str(model_dir))
    except Exception as e:  # pycolmap raises plain exceptions for unreadable models
        raise WsclocError(f"{model_dir}: cannot read the COLMAP model's points ({e})") from None
    pts = [np.asarray(p.xyz, dtype=np.float64) for p in rec.points3D.values()]
    return np.stack(pts) if pts else None


# -- evaluation -------------------------------------------------------------------------------


def _at_width(img: np.ndarray, intr, width: int):
    """(image, intrinsics) area-downsampled to ``width`` when it is smaller than the image's."""
    if not 0 < width < img.shape[1]:
        return img, intr
    import cv2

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
    from ..geometry import align_poses_sim3, umeyama

    if data.gt_c2w is None or not data.test:
        return None
    refined = renderer.refined_c2w()
    fit = alignment_mask(data.not_interpolated())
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


# -- the stage -----------------------------------------------------------------------------------


def run_nerf(run_path, cfg: NerfConfig, restart: bool = False, progress_bar: bool = True, log=print,
             max_test_views: int = 20) -> dict:
    """Train (or resume) WFT-NeRF on a run; write RUN/nerf/ and RUN/labels/refined/."""
    run = RunDir(run_path)
    run.check()
    data = load_training_data(run, log=log)
    out_dir = run.stage_dir("nerf")
    if restart and out_dir.exists():
        for sub in ("checkpoints", "tb"):
            shutil.rmtree(out_dir / sub, ignore_errors=True)
    device = pick_device(cfg.device)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        tr = Trainer(data, cfg, out_dir=out_dir, device=device, log=log)
    resumed = tr.resume()
    atomic_write_json(out_dir / "config.json", cfg.to_dict())
    n = tr.norm
    log(f"nerf: {len(data.names)} frames, backend {cfg.backend}, preset {cfg.preset}, device {device}; "
        f"scene centre {np.round(n.centre, 3).tolist()}, scale {n.scale:.4g}, near {n.near:.3g}, far {n.far:.3g} "
        f"(normalised; from {n.source})")
    if tr.epipolar_matches:
        pairs = data.match_pairs or []
        cross = sum(1 for i, j, _, _ in pairs if data.sequences[i] != data.sequences[j])
        log(f"nerf: epipolar loss on {tr.epipolar_matches} verified matches of {len(pairs)} frame pairs "
            f"({cross} across sequences)")
    if tr.step >= cfg.steps:
        log(f"nerf: already trained ({tr.step} steps); re-evaluating")
    t0 = time.perf_counter()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    try:
        tr.train(progress_bar=progress_bar)
    finally:
        tr.close()
        atomic_write_json(out_dir / "history.json", tr.history)
    seconds = time.perf_counter() - t0
    metrics = {"steps": tr.step, "resumed": resumed, "train_seconds": seconds, "device": str(device),
               "normalization": tr.norm.to_dict(), "poses": tr.poses.update_size()}
    metrics["peak_memory_mb"] = _peak_memory_mb(device)
    write_refined_labels(run, tr, metrics, log)
    r = trainer_renderer(tr)
    tv = training_view_psnr(r, data, cfg.eval_max_frames, cfg.eval_width)
    metrics["train_views"] = tv
    log(f"nerf: training-view PSNR {tv['psnr_mean']:.2f} dB (static only {tv['psnr_static_mean']:.2f} dB) "
        f"on {len(tv['frames'])} frames")
    tests = test_view_psnr(r, data, max_test_views, cfg.test_pose_steps, read=lambda v: _read_test(run, v),
                           width=cfg.eval_width)
    if tests is not None:
        metrics["test_views"] = tests
        msg = f"nerf: test-view PSNR {tests['psnr_mean']:.2f} dB on {len(tests['views'])} views at aligned GT poses"
        if "psnr_optimised_mean" in tests:
            msg += f", {tests['psnr_optimised_mean']:.2f} dB after {cfg.test_pose_steps} pose steps"
        log(msg)
    atomic_write_json(out_dir / "metrics.json", metrics)
    return metrics


def _read_test(run: RunDir, view: TestView) -> np.ndarray:
    frames = {f.name: f for f in run.frames("test")}
    return read_image(run.image_path(frames[view.name]))


def _peak_memory_mb(device: torch.device) -> float:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2 ** 20
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kB


def write_refined_labels(run: RunDir, tr: Trainer, metrics: dict, log=print) -> None:
    """RUN/labels/refined: COLMAP text model + wscloc.json + labels.json (+ quality.json)."""
    from ..formats.colmap import write_colmap_text
    from ..io import atomic_directory

    data = tr.data
    refined = tr.refined_c2w()
    scales = tr.refined_scales()
    with atomic_directory(run.labels_dir("refined"), overwrite=True) as tmp:
        write_colmap_text(tmp, list(zip(data.names, data.intrinsics, refined)), None,
                          sidecar={"init": "nerf", "refined_from": "initial",
                                   "sim3_scale": {n: float(s) for n, s in zip(data.names, scales)}})
        atomic_write_json(tmp / "labels.json", {
            "init": "nerf", "refined_from": "initial", "steps": tr.step,
            "frames": [{"name": n, "sequence": s, "time_index": int(t), "status": data.flags.get(n, "given"),
                        "sim3_scale": float(sc)}
                       for n, s, t, sc in zip(data.names, data.sequences, data.time_indices, scales)]})
        if data.gt_c2w is not None:
            gt = dict(zip(data.names, data.gt_c2w))
            q = label_quality(dict(zip(data.names, refined)), gt, status=data.flags)
            q0 = label_quality(dict(zip(data.names, data.init_c2w)), gt, status=data.flags)
            q["init"] = "nerf"
            q["initial"] = q0.get("errors")
            atomic_write_json(tmp / "quality.json", q)
            metrics["label_quality"] = {"initial": q0.get("errors"), "refined": q.get("errors")}
            log(format_quality(q, units="GT units").replace("label error", "refined label error"))
            if q0.get("errors"):
                e = q0["errors"]
                log(f"  (initial labels: median {e['trans_median']:.4f} / {e['rot_median_deg']:.3f} deg)")
