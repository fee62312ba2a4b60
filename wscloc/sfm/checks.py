"""Checks of registered poses against the verified matches (a wrong registration contradicts
its own matches), and why a frame has no pose, as far as COLMAP's database and model show it."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._pycolmap import import_pycolmap
from ..geometry.twoview import fundamental_from_poses, sampson_distances
from .database import verification_options, verified_matches
from .mapping import pipeline_options
from .options import SfmOptions

pycolmap = import_pycolmap()


def epipolar_agreement(cam_a, c2w_a, xy_a, cam_b, c2w_b, xy_b, max_px: float) -> float:
    """Fraction of matches (xy_a[i], xy_b[i]) (COLMAP pixels) within ``max_px`` Sampson
    distance of the epipolar geometry of the two poses."""
    F = fundamental_from_poses(np.asarray(cam_a.calibration_matrix()), c2w_a,
                               np.asarray(cam_b.calibration_matrix()), c2w_b)
    return float(np.mean(sampson_distances(F, xy_a, xy_b) < max_px)) if len(xy_a) else 0.0


def contradicted_poses(db_path: Path, poses: dict[str, np.ndarray], rec, opt: SfmOptions) -> dict[str, str]:
    """Registered poses that their own verified matches contradict (a wrong registration).

    For each pair of posed frames with verified matches, the fraction of matches within
    ``loop_max_epipolar_px`` (Sampson) of the two poses' epipolar geometry; for each frame,
    the match-weighted mean of that over its pairs.  A frame below ``pose_min_agreement`` is
    contradicted.  The worst frame is removed first and the others re-scored without it, so
    a good frame is not condemned by its pairs with a wrong one.  Returns {image name: reason}."""
    db = pycolmap.Database.open(str(db_path))
    try:
        cams = {c.camera_id: c for c in db.read_all_cameras()}
        cams.update({cid: cam for cid, cam in rec.cameras.items()})  # refined, if refined
        info = {}
        for n in poses:
            img = db.read_image_with_name(n)
            info[n] = (cams[img.camera_id], db.read_keypoints(img.image_id)[:, :2].astype(np.float64))
    finally:
        db.close()
    verdict: dict[tuple[str, str], tuple[float, int]] = {}  # (agreeing matches, matches)
    for (a, b), m in verified_matches(db_path).items():
        if a < b and a in poses and b in poses:
            (cam_a, kp_a), (cam_b, kp_b) = info[a], info[b]
            frac = epipolar_agreement(cam_a, poses[a], kp_a[m[:, 0]], cam_b, poses[b], kp_b[m[:, 1]],
                                      opt.loop_max_epipolar_px)
            verdict[(a, b)] = verdict[(b, a)] = (frac * len(m), len(m))
    alive = set(poses)
    out: dict[str, str] = {}
    # A camera far outside the others (a degenerate absolute pose) can fit epipolar lines by
    # accident: drop centres more than `pose_max_spread` median spreads from the median.
    names = sorted(poses)
    centres = np.array([poses[n][:3, 3] for n in names])
    dist = np.linalg.norm(centres - np.median(centres, 0), axis=1)
    spread = float(np.median(dist))
    for n, d in zip(names, dist):
        if spread > 0 and d > opt.pose_max_spread * spread:
            alive.discard(n)
            out[n] = (f"COLMAP registered it {d / spread:.0f} times farther from the other cameras than they are "
                      f"from each other: dropped as a wrong registration")
    while True:
        score: dict[str, tuple[float, int, int]] = {}
        for n in alive:
            votes = [v for (a, b), v in verdict.items() if a == n and b in alive]
            if votes:
                total = sum(v[1] for v in votes)
                score[n] = (sum(v[0] for v in votes) / total, total, len(votes))
        bad = {n: v for n, v in score.items() if v[0] < opt.pose_min_agreement}
        if not bad:
            return out
        worst = min(bad, key=lambda n: (bad[n][0], n))
        alive.discard(worst)
        frac, total, npairs = bad[worst]
        out[worst] = (f"COLMAP registered it, but only {100 * frac:.0f} % of its {total} verified matches with "
                      f"{npairs} registered frames fit the pose (epipolar check): dropped as a wrong registration")


@dataclass
class _MatchEvidence:
    """What the database and the model show of one frame's matches."""

    keypoints: int
    best_raw: int  # raw matches of its best pair
    verified: int  # pairs with verified matches
    best_inliers: int
    to_model: int  # verified matches with registered frames
    to_merged: int  # verified matches with frames posed by a merge (no 3D points in the model)
    corr_3d: int  # own keypoints whose match in a registered frame has a 3D point


def _match_evidence(iid: int, keypoints: int, raw_count: dict, pair_ids: list, geoms: list, registered: dict,
                    merged_ids: set) -> _MatchEvidence:
    best_raw = max((c for pid, c in raw_count.items() if iid in pycolmap.pair_id_to_image_pair(pid)), default=0)
    verified = best_inliers = to_model = to_merged = 0
    corr_3d = set()
    for pid, g in zip(pair_ids, geoms):
        a, b = pycolmap.pair_id_to_image_pair(pid)
        if iid not in (a, b):
            continue
        inl = np.asarray(g.inlier_matches).reshape(-1, 2)
        if len(inl) == 0:
            continue
        verified += 1
        best_inliers = max(best_inliers, len(inl))
        other = b if a == iid else a
        mine, theirs = (inl[:, 0], inl[:, 1]) if a == iid else (inl[:, 1], inl[:, 0])
        if other in merged_ids:
            to_merged += len(inl)
        if other in registered:
            to_model += len(inl)
            img = registered[other]
            for k_mine, k_theirs in zip(mine, theirs):
                if img.points2D[int(k_theirs)].has_point3D():
                    corr_3d.add(int(k_mine))
    return _MatchEvidence(keypoints, best_raw, verified, best_inliers, to_model, to_merged, len(corr_3d))


def _reason(ev: _MatchEvidence, min_two_view: int, abs_min: int, abs_min_ratio: float) -> str:
    """The first step of COLMAP's registration that the evidence says the frame failed."""
    if ev.keypoints < min_two_view:
        return f"too few features ({ev.keypoints} keypoints): textureless, dark or blurred image"
    if ev.verified == 0:
        return (f"no geometrically verified match with any other kept frame (best pair: {ev.best_raw} "
                f"raw matches, fewer than {min_two_view} inliers); frames too far apart or too degraded")
    if ev.to_model == 0 and ev.to_merged:
        return (f"verified matches ({ev.verified} pairs, best {ev.best_inliers} inliers) only with frames "
                f"outside the reconstructed model or posed by merging a smaller model (no 3D points "
                f"of the main model to register against)")
    if ev.to_model == 0:
        return (f"verified matches ({ev.verified} pairs, best {ev.best_inliers} inliers) only with frames "
                f"outside the reconstructed model")
    if ev.corr_3d < abs_min:
        return f"only {ev.corr_3d} 2D-3D correspondences with the model (registration needs {abs_min} inliers)"
    return (f"absolute pose rejected: {ev.corr_3d} 2D-3D correspondences but too few "
            f"consistent inliers (min {abs_min}, min ratio {abs_min_ratio})")


def explain_unregistered(db_path: Path, rec, names: list[str], opt: SfmOptions,
                         merged: list[str] | tuple[str, ...] = ()) -> dict[str, str]:
    """For COLMAP image names not in ``rec``: the reason, from the database and the model.
    ``merged``: frames posed by merging a smaller model (they have a pose but no 3D points
    in ``rec``)."""
    po = pipeline_options(opt, leftovers=opt.register_leftovers)
    min_two_view = verification_options(opt).min_num_inliers
    registered = {img.image_id: img for img in rec.images.values() if img.has_pose}
    reasons: dict[str, str] = {}
    db = pycolmap.Database.open(str(db_path))
    try:
        id_of = {n: db.read_image_with_name(n).image_id for n in names}
        merged_ids = {db.read_image_with_name(n).image_id for n in merged}
        pair_ids, geoms = db.read_two_view_geometries()
        raw_ids, raw = db.read_all_matches()
        raw_count = dict(zip(raw_ids, (len(m) for m in raw)))
        for n in names:
            iid = id_of[n]
            ev = _match_evidence(iid, db.num_keypoints_for_image(iid), raw_count, pair_ids, geoms, registered,
                                 merged_ids)
            reasons[n] = _reason(ev, min_two_view, po.mapper.abs_pose_min_num_inliers,
                                 po.mapper.abs_pose_min_inlier_ratio)
    finally:
        db.close()
    return reasons
