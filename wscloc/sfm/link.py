"""Posing frames COLMAP left out (or the pose check dropped) from relative poses to the
registered frames of a model (see ``SfmOptions.link_leftovers``).

A frame's rotation is the essential matrix's, fitted to its verified matches with the
registered frame it matches best (`_rotation`); its position the point where the ray towards
it from that frame meets a ray from a second registered frame (`_second_rays`,
`_where_rays_meet`), that direction fitted under the known rotation to matches of a denser SIFT
pass.  `add_posed_images` then puts the posed frames into the model for COLMAP to triangulate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from .._pycolmap import import_pycolmap
from ..features import Keypoints, SiftConfig, create_sift, extract_sift, match_descriptors
from ..geometry.camera import Intrinsics, pixels_to_normalised
from ..geometry.twoview import (
    closest_point_to_rays,
    closest_point_uncertainty,
    direction_rotation_sensitivity,
    parallax_deg,
    translation_given_rotation,
)
from ..io import read_image
from .database import COLMAP_PIXEL_OFFSET, cam_from_world_from_c2w, intrinsics_from_colmap
from .mapping import c2w_by_image_name
from .options import SfmImage, SfmOptions

pycolmap = import_pycolmap()


@dataclass
class _Frames:
    """What posing a frame reads of the model and the database, by COLMAP image name."""

    by_image: dict[str, SfmImage]
    c2w: dict[str, np.ndarray]  # registered frames -> (4, 4) c2w in the model
    intrinsics: dict[str, Intrinsics]  # registered frames -> the model's intrinsics
    colmap_xy: dict[str, np.ndarray]  # registered and missing frames -> (N, 2) COLMAP keypoints, our pixels
    keypoints: Callable[[str], Keypoints]  # the denser SIFT pass, cached
    show: Callable[[str], str]  # the name a message uses


@dataclass
class _Rotation:
    """A frame n's relative pose to the registered frame ``partner``: x_partner = R x_n + t."""

    partner: str
    inliers: int  # matches the relative pose rests on
    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,) unit
    std: float  # t's direction uncertainty, radians, the rotation's own error included


def _frames(db_path: Path, image_dir: Path, rec, images: list[SfmImage], missing: list[str], opt: SfmOptions,
            dense: dict, display: dict[str, str] | None) -> _Frames:
    by_image = {im.image: im for im in images}
    reg = c2w_by_image_name(rec)
    cams = {img.name: intrinsics_from_colmap(img.camera, by_image[img.name].intrinsics)
            for img in rec.images.values() if img.has_pose and img.name in by_image}
    # Plain OpenCV upscaling: the precise variant found about 40 % fewer of these matches here.
    detector = create_sift(SiftConfig(max_keypoints=0, contrast_threshold=opt.link_contrast_threshold,
                                      precise_upscale=False))

    def keypoints(name: str) -> Keypoints:
        if name not in dense:
            dense[name] = extract_sift(read_image(image_dir / name), detector=detector)
        return dense[name]

    db = pycolmap.Database.open(str(db_path))
    try:
        colmap_xy = {}
        for n in set(missing) | set(reg):
            img = db.read_image_with_name(n)
            colmap_xy[n] = np.asarray(db.read_keypoints(img.image_id), np.float64)[:, :2] - COLMAP_PIXEL_OFFSET
    finally:
        db.close()
    return _Frames(by_image, reg, cams, colmap_xy, keypoints, lambda n: (display or {}).get(n, n))


def _relative_rotation(frames: _Frames, n: str, m: str, pair: np.ndarray, opt: SfmOptions) -> _Rotation | str:
    """Frame n's relative pose to registered frame m from their verified matches ``pair`` (M, 2),
    or why it gives none."""
    K_n, K_m = frames.by_image[n].intrinsics, frames.intrinsics[m]
    y_n = pixels_to_normalised(frames.colmap_xy[n][pair[:, 0]], K_n.K, K_n.dist)
    y_m = pixels_to_normalised(frames.colmap_xy[m][pair[:, 1]], K_m.K, K_m.dist)
    focal = float(np.mean([K_n.fx, K_n.fy, K_m.fx, K_m.fy]))
    cv2.setRNGSeed(int(opt.seed))
    # USAC with local optimisation: plain RANSAC's rotations were 2-5 deg off here (0.3 deg).
    E, mask = cv2.findEssentialMat(y_n, y_m, np.eye(3), method=cv2.USAC_ACCURATE, prob=0.999,
                                   threshold=opt.link_max_px / focal)
    if E is None or E.shape[0] < 3:
        return f"{frames.show(m)}: no essential matrix from {len(pair)} matches"
    # No distance cut in the cheirality test: with a short baseline most points are more than
    # recoverPose's default 50 baselines away, and it would pick the decomposition from a few.
    k, R_rel, t_rel, good, _ = cv2.recoverPose(E[:3], y_n, y_m, np.eye(3), distanceThresh=1e12, mask=mask)
    par = parallax_deg(R_rel, y_n[good.ravel() > 0], y_m[good.ravel() > 0])
    if k < opt.link_rotation_min_inliers:
        return f"{frames.show(m)}: the relative pose rests on {k} of {len(pair)} matches"
    if par < opt.link_min_parallax:
        return f"{frames.show(m)}: median parallax {par:.1f} deg (need {opt.link_min_parallax:g})"
    t0, inl0, std0 = translation_given_rotation(R_rel, y_n, y_m, opt.link_max_px / focal, seed=opt.seed)
    if t0 is None or float(np.dot(t0, t_rel.ravel())) < 0.99:
        return f"{frames.show(m)}: its translation is not determined"
    std0 = math.hypot(std0, direction_rotation_sensitivity(R_rel, y_n[inl0], y_m[inl0], t0, opt.link_rotation_std))
    return _Rotation(m, k, R_rel, t0, std0)


def _rotation(frames: _Frames, n: str, verified: dict[tuple[str, str], np.ndarray],
              opt: SfmOptions) -> _Rotation | str:
    """Frame n's rotation from the best-matched of its three best-matched registered frames
    whose matches have parallax (with almost none an essential matrix fixes the rotation poorly
    and the translation not at all), or why none gives it."""
    partners = sorted(((len(verified[(n, m)]), m) for m in frames.c2w if (n, m) in verified), reverse=True)
    partners = [(c, m) for c, m in partners if c >= opt.link_rotation_min_inliers]
    if not partners:
        return (f"no registered frame to take its rotation from (none has {opt.link_rotation_min_inliers} "
                f"verified matches with it)")
    tried = []
    for _, m in partners[:3]:
        rot = _relative_rotation(frames, n, m, verified[(n, m)], opt)
        if isinstance(rot, _Rotation):
            return rot
        tried.append(rot)
    return "no registered frame gives its rotation: " + "; ".join(tried)


def _second_rays(frames: _Frames, n: str, rot: _Rotation, R_n: np.ndarray,
                 opt: SfmOptions) -> tuple[list[tuple[int, str, np.ndarray, float]], list[tuple[int, str]]]:
    """Rays towards frame n (world rotation R_n) from the registered frames other than the
    rotation's partner: each direction fitted under the known rotation to denser SIFT matches.
    Returns (usable: (inliers, frame, world direction (3,), its std in radians), most inliers
    first; too weak: (inliers, frame))."""
    K_n = frames.by_image[n].intrinsics
    kp_n = frames.keypoints(n)
    links, weak = [], []
    for m, c2w_m in frames.c2w.items():
        if m == rot.partner:
            continue
        kp_m = frames.keypoints(m)
        put = match_descriptors(kp_n.descriptors, kp_m.descriptors, opt.link_ratio, mutual=True)
        if len(put) < opt.link_min_inliers:
            continue
        K_m = frames.intrinsics[m]
        R_nm = c2w_m[:3, :3].T @ R_n
        y_n = pixels_to_normalised(kp_n.xy[put[:, 0]], K_n.K, K_n.dist)
        y_m = pixels_to_normalised(kp_m.xy[put[:, 1]], K_m.K, K_m.dist)
        t, inl, std = translation_given_rotation(
            R_nm, y_n, y_m, opt.link_max_px / float(np.mean([K_n.fx, K_n.fy, K_m.fx, K_m.fy])), seed=opt.seed)
        if t is None:
            continue
        k = int(inl.sum())
        if k >= opt.link_min_inliers and parallax_deg(R_nm, y_n[inl], y_m[inl]) >= opt.link_min_parallax:
            std = math.hypot(std, direction_rotation_sensitivity(R_nm, y_n[inl], y_m[inl], t, opt.link_rotation_std))
            links.append((k, m, c2w_m[:3, :3] @ t, std))
        else:
            weak.append((k, m))
    links.sort(key=lambda x: (-x[0], x[1]))
    return links, weak


def _where_rays_meet(frames: _Frames, rot: _Rotation, R_n: np.ndarray,
                     links: list[tuple[int, str, np.ndarray, float]],
                     opt: SfmOptions) -> tuple[tuple[np.ndarray, str] | None, list[str]]:
    """Frame n's c2w at the point where the ray from the rotation's partner meets the first of
    ``links`` that fixes it: in front of both frames, the rays close enough, the point certain
    enough given the rays' directions (nearly parallel rays, cameras on one line, leave it free
    along them).  Returns ((c2w, how) or None, why each ray pair was refused)."""
    show, c2w = frames.show, frames.c2w
    m0 = rot.partner
    ray0 = c2w[m0][:3, :3] @ rot.t  # x_m0 = R x_n + t: n's centre lies along t
    refused = []
    for k, m, ray, std in links:
        x, along, gap = closest_point_to_rays(np.stack([c2w[m0][:3, 3], c2w[m][:3, 3]]), np.stack([ray0, ray]))
        angle = math.degrees(math.acos(np.clip(np.dot(ray0, ray) / np.linalg.norm(ray0) / np.linalg.norm(ray),
                                               -1.0, 1.0)))
        uncertainty = closest_point_uncertainty((ray0, ray), along, (rot.std, std))
        if along.min() <= 0:
            refused.append(f"{show(m)} ({k}): the rays meet behind a camera")
        elif gap.max() > opt.link_max_gap * along.min():
            refused.append(f"{show(m)} ({k}): the rays miss each other by {gap.max() / along.min():.2f} of "
                           f"their length")
        elif uncertainty > opt.link_max_uncertainty * along[0]:
            refused.append(f"{show(m)} ({k}): rays {angle:.0f} deg apart fix the position to "
                           f"{uncertainty / along[0]:.2f} of its distance from {show(m0)} (need "
                           f"{opt.link_max_uncertainty:g})")
        else:
            pose = np.eye(4)
            pose[:3, :3], pose[:3, 3] = R_n, x
            return (pose, f"rotation from {show(m0)} ({rot.inliers} matches), position where the rays from "
                          f"{show(m0)} and {show(m)} ({k} denser SIFT matches) meet, {angle:.0f} deg apart, "
                          f"to about {uncertainty / along[0]:.2f} of its distance from {show(m0)}"), refused
    return None, refused


def link_poses(db_path: Path, image_dir: Path, rec, images: list[SfmImage], missing: list[str],
               verified: dict[tuple[str, str], np.ndarray], opt: SfmOptions, dense: dict,
               display: dict[str, str] | None = None
               ) -> tuple[dict[str, tuple[np.ndarray, str]], dict[str, str], dict[str, tuple[np.ndarray, str]]]:
    """Poses for frames ``missing`` from ``rec`` (left out by COLMAP, or dropped by the pose
    check), from relative poses to its registered frames (the module docstring says how).

    ``verified``: (image name a, image name b) -> (M, 2) verified keypoint pairs; ``dense``
    caches the denser SIFT pass's keypoints per image name; ``display`` maps image names to the
    names used in messages.  Returns ({image name: (c2w, how)}, {image name: why not}, {image
    name: (camera-to-world rotation, how)} of the frames it found a rotation but no position for)."""
    frames = _frames(db_path, image_dir, rec, images, missing, opt, dense, display)
    show = frames.show
    linked: dict[str, tuple[np.ndarray, str]] = {}
    why: dict[str, str] = {}
    rotated: dict[str, tuple[np.ndarray, str]] = {}
    for n in missing:
        rot = _rotation(frames, n, verified, opt)
        if not isinstance(rot, _Rotation):
            why[n] = rot
            continue
        R_n = frames.c2w[rot.partner][:3, :3] @ rot.R  # camera-to-world rotation of n
        links, weak = _second_rays(frames, n, rot, R_n, opt)
        start = f"rotation from {show(rot.partner)} ({rot.inliers} matches), but"
        rotated[n] = (R_n, f"the relative pose to {show(rot.partner)} ({rot.inliers} verified matches)")
        if not links:
            best = max(weak, default=None)
            best = f"{best[0]} with {show(best[1])}" if best else "none"
            why[n] = (f"{start} no second registered frame fixes its position (denser SIFT matches fitting the "
                      f"known rotation with parallax: best {best}, need {opt.link_min_inliers})")
            continue
        pose, refused = _where_rays_meet(frames, rot, R_n, links, opt)
        if pose is not None:
            linked[n] = pose
            rotated.pop(n)
        else:
            why[n] = f"{start} no ray pair fixes its position: " + "; ".join(refused)
    return linked, why, rotated


def add_posed_images(rec, db_path: Path, poses: dict[str, np.ndarray]) -> None:
    """Register database images in ``rec`` at the given c2w poses (no 3D points yet)."""
    db = pycolmap.Database.open(str(db_path))
    try:
        for name, c2w in poses.items():
            img_db = db.read_image_with_name(name)
            pose = cam_from_world_from_c2w(c2w)
            if rec.exists_image(img_db.image_id):  # in the model but not registered (dropped)
                img = rec.image(img_db.image_id)
                rec.frame(img.frame_id).set_cam_from_world(img.camera_id, pose)
                rec.register_frame(img.frame_id)
                continue
            if not rec.exists_camera(img_db.camera_id):
                rec.add_camera_with_trivial_rig(db.read_camera(img_db.camera_id))
            kp = np.asarray(db.read_keypoints(img_db.image_id), np.float64)[:, :2]
            image = pycolmap.Image(name=name, keypoints=kp, camera_id=img_db.camera_id, image_id=img_db.image_id)
            rec.add_image_with_trivial_frame(image, pose)
    finally:
        db.close()
