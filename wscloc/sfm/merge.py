"""Merging the smaller models of the first mapping pass into the largest: one Sim(3) from
3D-3D correspondences, or a merge anchored on one shared frame with the scale from a 1-D
search; either way the moved frames must fit their verified matches with the main model's."""

from __future__ import annotations

import math

import numpy as np

from .._pycolmap import import_pycolmap
from ..geometry import project_to_so3, rotation_distance
from ..geometry.align import align_poses_sim3
from ..geometry.twoview import fundamental_from_poses, sampson_distances
from .checks import epipolar_agreement
from .mapping import c2w_by_image_name, point_lookup
from .options import SfmOptions

pycolmap = import_pycolmap()


def _correspondences_3d(source: dict, target: dict,
                        verified: dict[tuple[str, str], np.ndarray]) -> dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]:
    """3D-3D correspondences between two models (`point_lookup` tables): the same keypoint of a
    frame both registered, or a verified match between a frame of one and a frame of the other,
    each with a 3D point in its model.  {(source point id, target point id): (xyz, xyz)}."""
    pairs: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
    for name_src, table_src in source.items():
        for name_tgt, table_tgt in target.items():
            if name_src == name_tgt:
                kk = [(k, k) for k in table_src if k in table_tgt]
            else:
                m = verified.get((name_src, name_tgt))
                if m is None:
                    continue
                kk = [(int(a), int(b)) for a, b in m if int(a) in table_src and int(b) in table_tgt]
            for ks, kt in kk:
                ps, pt = table_src[ks], table_tgt[kt]
                pairs[(ps[0], pt[0])] = (ps[1], pt[1])
    return pairs


def _sim3_from_points(pairs: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]], max_error: float,
                      opt: SfmOptions) -> tuple[tuple[float, np.ndarray, np.ndarray] | None, str, str]:
    """One Sim(3) (s, R, t) from 3D-3D correspondences, LO-RANSAC with inliers within
    ``max_error``, accepted with at least ``merge_min_inliers`` inliers and 30 % of them.
    Returns (the Sim(3) or None, what was done, why it was not accepted)."""
    why = f"{len(pairs)} 3D-3D correspondence(s), need {opt.merge_min_inliers}"
    if len(pairs) < opt.merge_min_inliers:
        return None, "", why
    src = np.array([v[0] for v in pairs.values()])
    tgt = np.array([v[1] for v in pairs.values()])
    ro = pycolmap.RANSACOptions()
    ro.max_error = max_error
    ro.random_seed = opt.seed
    found = pycolmap.estimate_sim3d_robust(src, tgt, ro)
    if found is None:
        return None, "", why
    M = np.asarray(found["tgt_from_src"].matrix(), dtype=np.float64)  # (3, 4) = [sR | t]
    resid = np.linalg.norm(src @ M[:, :3].T + M[:, 3] - tgt, axis=1)
    inliers = int((resid < max_error).sum())
    why = f"{inliers} of {len(src)} 3D-3D correspondences fit one Sim(3), need {opt.merge_min_inliers}"
    if inliers < opt.merge_min_inliers or inliers < 0.3 * len(src):
        return None, "", why
    scale = float(np.cbrt(np.linalg.det(M[:, :3])))
    return (scale, M[:, :3] / scale, M[:, 3]), f"3D-3D Sim(3), {inliers} inliers", why


def merge_models(main_rec, others: list, verified: dict[tuple[str, str], np.ndarray], opt: SfmOptions,
                 display: dict[str, str] | None = None
                 ) -> tuple[dict[str, np.ndarray], np.ndarray, list[str], dict[str, str], dict[str, tuple[np.ndarray, str]]]:
    """Bring smaller models into the main model's frame and take their extra poses.

    First one Sim(3) from 3D-3D correspondences (`_correspondences_3d`, `_sim3_from_points`).
    Where the models share too few 3D points, a merge anchored on a frame both registered
    (`_merge_anchored`).  Either way the moved frames must then fit their verified matches
    with the main model's frames.
    Returns (image name -> c2w in the main frame, points (Q, 3), one note per smaller model
    with new frames, {image name: why its model was not merged}, {image name: (camera-to-world
    rotation in the main frame, how)} of the new frames of models that were not merged but share
    frames with the main model (`shared_frame_rotations`)); ``display`` maps image names to the
    names used in those messages."""
    target = point_lookup(main_rec)
    main_xyz = np.array([p.xyz for p in main_rec.points3D.values()], dtype=np.float64).reshape(-1, 3)
    if len(main_xyz) < 4:
        return {}, np.zeros((0, 3)), [], {}, {}
    # Inlier threshold relative to the scene's size in the main model's units.
    spread = float(np.median(np.linalg.norm(main_xyz - np.median(main_xyz, 0), axis=1)))
    known = set(target)
    added: dict[str, np.ndarray] = {}
    merged_pts: list[np.ndarray] = []
    notes: list[str] = []
    not_merged: dict[str, str] = {}
    oriented: dict[str, tuple[np.ndarray, str]] = {}
    main_c2w = c2w_by_image_name(main_rec)
    for rec in others:
        source = point_lookup(rec)
        new = sorted(set(source) - known)
        if not new:
            continue
        sim, how, why = _sim3_from_points(_correspondences_3d(source, target, verified),
                                          opt.merge_max_error * spread, opt)
        src_c2w = c2w_by_image_name(rec)
        if sim is not None:
            moved = {n: sim3_pose(c2w, *sim) for n, c2w in src_c2w.items()}
            # Repeated texture can make a consistent but wrong set of 3D-3D correspondences: the
            # moved frames must also agree epipolarly with the main model's frames they match.
            if not _merge_agrees(rec, moved, new, main_rec, verified, opt):
                sim, why = None, why + ", but its moved frames contradict their verified matches"
        if sim is None and opt.merge_anchored:
            sim, how, why_anchor = _merge_anchored(rec, new, main_rec, verified, opt, spread, display)
            if sim is not None:
                moved = {n: sim3_pose(c2w, *sim) for n, c2w in src_c2w.items()}
                if not _merge_agrees(rec, moved, new, main_rec, verified, opt):
                    sim, why_anchor = None, how + ", but its moved frames contradict their verified matches"
            why += f"; anchored merge: {why_anchor}"
        if sim is None:
            notes.append(f"a model of {len(src_c2w)} frames not merged ({why})")
            for n in new:
                not_merged.setdefault(n, f"it is in {notes[-1]}")
            if opt.orient_unplaced:
                for n, rot in shared_frame_rotations(src_c2w, main_c2w, new, opt, display).items():
                    oriented.setdefault(n, rot)
            continue
        notes.append(f"a model of {len(src_c2w)} frames merged ({how}): {len(new)} poses")
        added.update({n: moved[n] for n in new})
        for n in new:
            not_merged.pop(n, None)
        known |= set(new)
        s_, R_, t_ = sim
        xyz = np.array([p.xyz for p in rec.points3D.values()], dtype=np.float64).reshape(-1, 3)
        merged_pts.append(s_ * xyz @ R_.T + t_)
    for n in added:
        oriented.pop(n, None)
    return added, (np.concatenate(merged_pts) if merged_pts else np.zeros((0, 3))), notes, not_merged, oriented


def shared_frame_rotations(src_c2w: dict[str, np.ndarray], main_c2w: dict[str, np.ndarray], new: list[str],
                           opt: SfmOptions, display: dict[str, str] | None = None) -> dict[str, tuple[np.ndarray, str]]:
    """Rotations in the main frame of the ``new`` frames of a model whose scale (and so their
    positions) nothing fixes, from the frames it shares with the main model: rotations do not
    depend on the scale, so each shared frame a maps frame n to R_main(a) R_src(a)^T R_src(n).
    With several shared frames their estimates must agree within
    ``opt.orient_max_disagreement_deg`` (else the models disagree and no frame gets one); the
    result is their chordal mean.  Returns {image name: (rotation (3, 3), how)}."""
    shared = sorted(set(src_c2w) & set(main_c2w))
    if not shared:
        return {}
    turns = [main_c2w[a][:3, :3] @ src_c2w[a][:3, :3].T for a in shared]  # src frame -> main frame
    mean = project_to_so3(np.sum(turns, axis=0))
    spread = max(rotation_distance(T, mean, degrees=True) for T in turns)
    if spread > opt.orient_max_disagreement_deg:
        return {}
    listed = ", ".join((display or {}).get(a, a) for a in shared)
    how = f"a model of {len(src_c2w)} frames sharing {listed} with the main model (its scale, so its positions, unfixed)"
    return {n: (mean @ src_c2w[n][:3, :3], how) for n in new if n in src_c2w}


def sim3_pose(c2w: np.ndarray, s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """A c2w pose moved through the similarity x -> s R x + t (numpy, float64)."""
    return np.asarray(align_poses_sim3(np.asarray(c2w, np.float64), np.float64(s), np.asarray(R, np.float64),
                                       np.asarray(t, np.float64)), dtype=np.float64)


def anchored_sim3(src_anchor: np.ndarray, main_anchor: np.ndarray, s: float) -> tuple[float, np.ndarray, np.ndarray]:
    """The similarity x_main = s R x_src + t that puts a frame registered in both models (its
    c2w ``src_anchor`` in the source model, ``main_anchor`` in the main one) exactly onto its
    main pose, for the scale s: the shared frame fixes rotation and translation, not scale."""
    R = main_anchor[:3, :3] @ src_anchor[:3, :3].T
    return float(s), R, main_anchor[:3, 3] - s * R @ src_anchor[:3, 3]


def anchored_scale(src_anchor: np.ndarray, main_anchor: np.ndarray, evidence: list, max_px: float, s0: float = 1.0,
                   span: float = 100.0, band: float = 1.25) -> tuple[float, int, int]:
    """1-D search for the scale of a merge anchored on one shared frame.

    evidence: (K_src, c2w_src, xy_src, K_main, c2w_main, xy_main) per verified pair between a
    frame of the source model (its c2w in that model) and a main-model frame that is not the
    anchor (a pair with the anchor itself fits at every scale), xy (M, 2) matched pixels.
    For each scale on a log grid over [s0 / span, s0 * span] the source frame is moved with
    `anchored_sim3` and its matches are scored against the epipolar geometry of the two poses
    (Sampson distance below ``max_px``); the best scale is refined on a finer grid.
    Returns (scale, support: matches that fit at it, rival: the most that fit at any scale
    more than a factor ``band`` away).  Support well above rival is what fixes the scale;
    a flat profile (scale unobservable) or a second peak (repeated texture) does not."""
    ev = [e for e in evidence if len(e[2])]

    def profile(scales: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        count = np.zeros(len(scales))
        score = np.zeros(len(scales))
        for i, s in enumerate(scales):
            sim = anchored_sim3(src_anchor, main_anchor, s)
            for K_s, c2w_s, xy_s, K_m, c2w_m, xy_m in ev:
                d = sampson_distances(fundamental_from_poses(K_s, sim3_pose(c2w_s, *sim), K_m, c2w_m), xy_s, xy_m)
                count[i] += np.sum(d < max_px)
                score[i] += np.sum(np.clip(1.0 - (d / max_px) ** 2, 0.0, None))  # peaks where residuals are least
        return count, score

    step = math.log(1.02)
    coarse = s0 * np.exp(np.arange(-math.log(span), math.log(span) + step, step))
    count, score = profile(coarse)
    if not ev or count.max() == 0:
        return float(s0), 0, 0
    k = int(np.argmax(score))
    fine = coarse[k] * np.exp(np.linspace(-step, step, 21))
    f_count, f_score = profile(fine)
    j = int(np.argmax(f_score))
    best = float(fine[j])
    far = np.abs(np.log(coarse / best)) > math.log(band)
    rival = int(count[far].max()) if far.any() else 0
    return best, int(f_count[j]), rival


def _merge_anchored(rec, new: list[str], main_rec, verified: dict, opt: SfmOptions, spread: float,
                    display: dict[str, str] | None = None):
    """Merge ``rec`` on a frame registered in both models (`anchored_sim3`), the scale from
    `anchored_scale` over the verified matches of its new frames with the other main frames.

    Accepted only if the scale is supported by at least ``merge_min_inliers`` matches more
    than any scale a factor ``merge_scale_band`` away, and every other shared frame lands
    within ``merge_max_error`` (relative to the scene's spread) of its main pose.  Returns
    (s, R, t) or None, what was done, and why not (empty when accepted)."""
    def show(n: str) -> str:
        return (display or {}).get(n, n)

    main_imgs = {img.name: img for img in main_rec.images.values() if img.has_pose}
    src_imgs = {img.name: img for img in rec.images.values() if img.has_pose}
    main_c2w, src_c2w = c2w_by_image_name(main_rec), c2w_by_image_name(rec)
    shared = sorted(set(src_c2w) & set(main_c2w))
    if not shared:
        return None, "", "it shares no frame with the main model"
    src_xyz = np.array([p.xyz for p in rec.points3D.values()], dtype=np.float64).reshape(-1, 3)
    src_spread = float(np.median(np.linalg.norm(src_xyz - np.median(src_xyz, 0), axis=1))) if len(src_xyz) else 0.0
    s0 = spread / src_spread if src_spread > 0 else 1.0  # a starting guess; the search spans 1e4 around it
    best = None
    for anchor in shared:
        evidence = []
        for n in new + [x for x in shared if x != anchor]:
            for m_name, m_img in main_imgs.items():
                m = verified.get((n, m_name))
                if m_name == anchor or m is None or (n == m_name):
                    continue
                s_img = src_imgs[n]
                xy_s = np.array([s_img.points2D[int(k)].xy for k in m[:, 0]], dtype=np.float64).reshape(-1, 2)
                xy_m = np.array([m_img.points2D[int(k)].xy for k in m[:, 1]], dtype=np.float64).reshape(-1, 2)
                evidence.append((np.asarray(s_img.camera.calibration_matrix()), src_c2w[n], xy_s,
                                 np.asarray(m_img.camera.calibration_matrix()), main_c2w[m_name], xy_m))
        s, support, rival = anchored_scale(src_c2w[anchor], main_c2w[anchor], evidence, opt.loop_max_epipolar_px,
                                           s0=s0, band=opt.merge_scale_band)
        n_matches = sum(len(e[2]) for e in evidence)
        if best is None or support - rival > best[2] - best[3]:
            best = (anchor, s, support, rival, n_matches, len(evidence))
    anchor, s, support, rival, n_matches, n_pairs = best
    what = f"anchored on shared frame {show(anchor)}, scale fixed by {support} of {n_matches} matches"
    if support - rival < opt.merge_min_inliers:
        listed = ", ".join(show(n) for n in shared)
        if n_pairs == 0:
            why = (f"it shares {listed} with the main model, but none of its frames has a verified match with "
                   f"another main-model frame, so nothing fixes its scale")
        else:
            why = (f"it shares {listed} with the main model, but its scale is not fixed: the best scale fits "
                   f"{support} of the {n_matches} verified matches with other main-model frames, a scale "
                   f"{opt.merge_scale_band:g}x away or more {rival} (need a margin of {opt.merge_min_inliers})")
        return None, what, why
    sim = anchored_sim3(src_c2w[anchor], main_c2w[anchor], s)
    for n in shared:
        off = float(np.linalg.norm(sim3_pose(src_c2w[n], *sim)[:3, 3] - main_c2w[n][:3, 3]))
        if off > opt.merge_max_error * spread:
            return None, what, (f"anchored on {show(anchor)}, shared frame {show(n)} lands {off / spread:.2f} "
                                f"scene spreads from its main pose")
    return sim, what, ""


def _merge_agrees(rec, moved: dict, new: list[str], main_rec, verified: dict, opt: SfmOptions) -> bool:
    """True if the moved frames ``new`` of ``rec`` fit the main model: over their verified
    pairs with main frames (at least two), the match-weighted fraction of matches within
    ``loop_max_epipolar_px`` of the epipolar geometry of the poses is ``pose_min_agreement``
    or more."""
    main_imgs = {img.name: img for img in main_rec.images.values() if img.has_pose}
    main_c2w = c2w_by_image_name(main_rec)
    src_imgs = {img.name: img for img in rec.images.values() if img.has_pose}
    agreeing = total = pairs = 0
    for n in new:
        for m_name, m_img in main_imgs.items():
            m = verified.get((n, m_name))
            if m is None or len(m) == 0:
                continue
            s_img = src_imgs[n]
            xy_s = np.array([s_img.points2D[int(k)].xy for k in m[:, 0]], dtype=np.float64)
            xy_m = np.array([m_img.points2D[int(k)].xy for k in m[:, 1]], dtype=np.float64)
            frac = epipolar_agreement(s_img.camera, moved[n], xy_s, m_img.camera, main_c2w[m_name], xy_m,
                                      opt.loop_max_epipolar_px)
            agreeing += frac * len(m)
            total += len(m)
            pairs += 1
    return pairs >= 2 and agreeing >= opt.pose_min_agreement * total
