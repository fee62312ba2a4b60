"""COLMAP's incremental mapping (pycolmap) for our settings, and reading its reconstructions:
registered frames, their poses, the 3D points their keypoints observe."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .._pycolmap import import_pycolmap
from .database import c2w_from_cam_from_world
from .options import SfmOptions

pycolmap = import_pycolmap()


def pipeline_options(opt: SfmOptions, leftovers: bool = False, relaxed_init: bool = True):
    """COLMAP's incremental-mapping options for our settings.  ``relaxed_init`` False keeps
    COLMAP's initial-pair thresholds (a wide, well-matched first pair gives a better model;
    the relaxed ones are the fallback when that finds no pair or a small model)."""
    po = pycolmap.IncrementalPipelineOptions()
    po.num_threads = opt.num_threads
    po.random_seed = opt.seed
    po.mapper.random_seed = opt.seed
    po.triangulation.random_seed = opt.seed
    po.extract_colors = True
    refine = opt.refine_intrinsics
    po.ba_refine_focal_length = refine
    po.ba_refine_principal_point = False
    po.ba_refine_extra_params = refine
    po.mapper.abs_pose_refine_focal_length = refine
    po.mapper.abs_pose_refine_extra_params = refine
    po.triangulation.ignore_two_view_tracks = not opt.two_view_tracks
    if leftovers:
        po.multiple_models = False
        po.mapper.max_reg_trials = 10
    if not opt.relaxed:
        return po
    po.min_num_matches = min(po.min_num_matches, opt.two_view_min_inliers)
    po.min_model_size = opt.min_model_size
    if relaxed_init:
        po.mapper.init_min_num_inliers = opt.init_min_num_inliers
        po.mapper.init_min_tri_angle = opt.init_min_tri_angle
        po.mapper.init_max_forward_motion = 0.99  # walking sequences move mostly forward
        po.mapper.init_max_reg_trials = 4
    po.mapper.abs_pose_min_num_inliers = opt.abs_pose_min_num_inliers
    po.mapper.abs_pose_min_inlier_ratio = opt.abs_pose_min_inlier_ratio
    po.mapper.max_reg_trials = 10 if leftovers else 5
    if leftovers:
        po.mapper.abs_pose_min_num_inliers = opt.leftover_abs_pose_min_num_inliers
        po.mapper.abs_pose_min_inlier_ratio = opt.leftover_abs_pose_min_inlier_ratio
    return po


def map_images(db_path: Path, image_dir: Path, out: Path, po, input_path: Path | None = None) -> list:
    """Run incremental mapping; models sorted by registered images, largest first."""
    out.mkdir(parents=True, exist_ok=True)
    recs = pycolmap.incremental_mapping(
        str(db_path), str(image_dir), str(out), options=po,
        input_path=str(input_path) if input_path is not None else "",
    )
    return sorted(recs.values(), key=lambda r: r.num_reg_images(), reverse=True)


def registered_names(rec) -> set[str]:
    return {img.name for img in rec.images.values() if img.has_pose}


def c2w_by_image_name(rec) -> dict[str, np.ndarray]:
    return {img.name: c2w_from_cam_from_world(img.cam_from_world()) for img in rec.images.values() if img.has_pose}


def point_lookup(rec) -> dict[str, dict[int, tuple[int, np.ndarray]]]:
    """image name -> {keypoint index: (point3D id, xyz)} for the registered images of rec."""
    pts = rec.points3D
    out: dict[str, dict[int, tuple[int, np.ndarray]]] = {}
    for img in rec.images.values():
        if not img.has_pose:
            continue
        table = {}
        for k, p2 in enumerate(img.points2D):
            if p2.has_point3D():
                table[k] = (int(p2.point3D_id), np.asarray(pts[p2.point3D_id].xyz, dtype=np.float64))
        out[img.name] = table
    return out
