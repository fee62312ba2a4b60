"""Bundle adjustment of given labels: the data's own poses, noisy ones, a user's.

Given labels come with no 3-D points, so nothing has checked them against the images.  Their
verified matches (prepare's, every pair) do that: chained into tracks, triangulated with the
labels, and adjusted jointly with the poses by COLMAP's bundle adjuster (Ceres, through
pycolmap), they place the cameras as well as SfM would.  Two things differ from SfM:

* the gauge.  Each camera centre keeps a prior at its label, with a standard deviation of half
  the median distance between consecutive frames (Cauchy-robust).  The priors fix the
  similarity of every part of the scene the matches hold together, and hold a frame that the
  matches leave free (the direction of travel along a street, a stretch seen by one sequence
  only) near its label, where plain bundle adjustment would let it drift;
* the start.  The first triangulation accepts reprojection errors of three times the median
  error that the labels' own triangulation leaves (at least 4 px, at most what 10 deg of the
  view spans at the camera's focal length: labels several degrees off leave tens of pixels at
  7-Scenes' focal and hundreds at a long lens's), with a robust loss of a quarter of that
  scale; each later round triangulates again with the adjusted poses at a threshold 2.5 times
  smaller, down to 4 px, and a last round at 1 px moves the frames placed at 4 px once more
  (the matches' 1-4 px tail pulled the street's two walks apart).

Every frame moves; a frame counts as placed (and the NeRF's anchor then holds it) when it keeps
30 observations at 4 px.  Guards keep a wrong answer out:

* a frame whose matches cover a narrow part of its view (under a fifth of its horizontal field
  of view: 12 deg of 7-Scenes' 57) is held at its label.  The share, not an absolute angle as in
  the two-view rotations of `wscloc.geometry.rotation_averaging`, because a long lens sees all
  of its scene in a few degrees (the dino ring: 11), and its tracks, seen by several cameras,
  still fix its rotations to a degree (docs/BENCHMARKS.md);
* the frames that shared points tie together form groups, and a group's similarity (its gauge)
  is free in its reprojections; its centre priors fix it only where its centres span it (a
  short arc of a ring leaves the turn about its chord free: 33 deg on the dino).  Each group no
  held frame fixes takes the similarity its labels' centres and rotations agree on best; a group
  of two frames is two-view geometry and keeps its labels unless its matches cover 12 deg; a
  frame tied to no other is not placed;
* a part of the scene can still settle wrong as a whole.  A frame whose correction is more than
  3 times the median one (and over 15 deg, or 3 prior deviations) is left out, and the last
  rounds run again without it.

Measured on the scene suite before any NeRF (docs/BENCHMARKS.md, "Noisy labels, bundle-adjusted
first").
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .._pycolmap import import_pycolmap
from ..geometry.align import align_poses_sim3
from ..geometry.camera import Intrinsics, pixels_to_normalised
from ..geometry.rotation_averaging import view_span_deg
from ..geometry.rotations import project_to_so3, rotation_distance
from .database import c2w_from_cam_from_world, cam_from_world_from_c2w

pycolmap = import_pycolmap()


@dataclass
class AdjustOptions:
    # triangulation threshold of the first round: this many times the median reprojection error
    # of the labels' own triangulation, at least final_px and at most the pixels that max_start_deg
    # of the view span at the camera's focal length (a label's turn moves its points by an angle,
    # so a long lens needs as many more pixels: 10 deg is 50 px at 7-Scenes' 320-px focal, 290 px
    # at the dino ring's); each later round divides it by `shrink`, down to final_px (pixels: the
    # matches' own noise), which the last two rounds use
    start_factor: float = 3.0
    max_start_deg: float = 10.0
    final_px: float = 4.0
    shrink: float = 2.5
    min_angle_deg: float = 1.5  # least triangulation angle of a point
    prior_stride: float = 0.5  # centre prior's standard deviation, in median consecutive-frame distances
    loss_px: float = 1.0  # Cauchy scale of the reprojection error (pixels)
    # a frame's matches must cover this share of its horizontal field of view (0.2: 12 deg of a
    # 7-Scenes camera's 57; an absolute angle would hold every frame of a long lens, whose whole
    # view is narrower: the dino ring's is 11 deg)
    min_span_share: float = 0.2
    min_observations: int = 30  # a frame must keep this many observations to be adjusted
    # two frames are tied when this many adjusted points are seen by both; frames tied together
    # form a group whose gauge (a similarity of its cameras and points) the images leave free,
    # and a frame tied to no other is not placed (its points, a few with each of several frames,
    # leave it loose: the dino ring at 50 %, 13 + 5 + 4 points, settled 34 deg off)
    min_link_points: int = 15
    # a group of two frames is two-view geometry, where a turn trades against a shift unless the
    # matches cover this much of the view (the rotation averaging's guard, in degrees)
    min_pair_span_deg: float = 12.0
    max_iterations: int = 300
    # a frame whose correction exceeds this many times the median one (and outlier_turn_deg of
    # turn, or this many prior deviations of shift) is left out as a wrong local optimum
    outlier_factor: float = 3.0
    # (15 deg: measured after each group takes its labels' gauge, when a frame's turn is its own
    # correction; at 10 the phone orbit from 15 deg lost 3 frames whose rotation averaging was
    # 10-15 deg off, and the room's 30-deg stretch is caught by the gauge instead)
    outlier_turn_deg: float = 15.0
    # one more round at this threshold, moving only the frames placed at final_px (their status
    # kept): observations 1-4 px off are the matches' tail (6 % of the street's, where the
    # medians are 0.1-0.3 px) and pulled the street's two walks 6 cm apart; 0 = off
    polish_px: float = 1.0


@dataclass
class AdjustResult:
    c2w: np.ndarray  # (F, 4, 4) adjusted poses (held frames as given)
    adjusted: np.ndarray  # (F,) bool: the free frames the matches placed
    info: dict = field(default_factory=dict)


def _tracks(n_frames: int, pairs) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Chain pairwise matches (i, j, pixels in i, pixels in j) into tracks.  A keypoint is
    identified by its frame and its exact pixel coordinates (the pairs' pixels are copies of
    prepare's keypoints).  Returns per keypoint node its frame (N,) and pixel (N, 2), and the
    tracks (two or more nodes, each frame at most once) as arrays of node indices."""
    ids: list[dict] = [dict() for _ in range(n_frames)]
    frame_of: list[int] = []
    pixel_of: list[np.ndarray] = []

    def node(f: int, uv: np.ndarray) -> int:
        key = (float(uv[0]), float(uv[1]))
        k = ids[f].get(key)
        if k is None:
            k = ids[f][key] = len(frame_of)
            frame_of.append(f)
            pixel_of.append(np.asarray(uv, dtype=np.float64))
        return k

    edges = []
    for i, j, u, v in pairs:
        for a, b in zip(u, v):
            edges.append((node(i, a), node(j, b)))
    parent = list(range(len(frame_of)))
    seen_in = [1 << f for f in frame_of]  # per root: the frames its track visits (a bit mask)

    def find(a: int) -> int:
        root = a
        while parent[root] != root:
            root = parent[root]
        while parent[a] != root:
            parent[a], a = root, parent[a]
        return root

    # a match that would put two keypoints of one frame into a track (repeated texture, a wrong
    # match) is left out, not the whole track
    for a, b in edges:
        ra, rb = find(a), find(b)
        if ra != rb and not seen_in[ra] & seen_in[rb]:
            parent[ra] = rb
            seen_in[rb] |= seen_in[ra]
    frames = np.asarray(frame_of, dtype=np.int64)
    roots = np.array([find(a) for a in range(len(frame_of))], dtype=np.int64)
    order = np.argsort(roots, kind="stable")
    cuts = np.flatnonzero(np.diff(roots[order])) + 1
    tracks = [t for t in np.split(order, cuts) if len(t) >= 2]
    return frames, np.asarray(pixel_of).reshape(-1, 2), tracks


def _dlt(P: np.ndarray, frames: np.ndarray, xn: np.ndarray, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """DLT points (T, 3) of T tracks of L observations each (obs (T, L) node indices), and their
    camera-frame coordinates (T, L, 3) in every observing camera (P (F, 3, 4) world-to-camera)."""
    f = frames[obs]
    A = np.concatenate([xn[obs, 0, None] * P[f, 2] - P[f, 0], xn[obs, 1, None] * P[f, 2] - P[f, 1]], axis=1)
    h = np.linalg.svd(A)[2][:, -1]  # (T, 4)
    w = np.where(np.abs(h[:, 3]) < 1e-12, np.nan, h[:, 3])
    X = h[:, :3] / w[:, None]
    cam = np.einsum("tlij,tj->tli", P[f, :, :3], X) + P[f, :, 3]
    return X, cam


def _triangulate(c2w: np.ndarray, frames: np.ndarray, xn: np.ndarray, tracks: list[np.ndarray], max_px: float,
                 focal: np.ndarray, min_angle_deg: float, residuals: bool = False):
    """Linear (DLT) triangulation of each track with the poses ``c2w``; observations more than
    ``max_px`` off are dropped and the point triangulated again from the rest (once).  Returns
    the kept tracks (observation nodes) and their points (T, 3): every observation within
    ``max_px``, in front of its camera, the rays at least ``min_angle_deg`` apart.
    ``residuals``: also the first triangulation's reprojection errors (pixels) of every
    observation in front of its camera."""
    R_w2c = np.transpose(c2w[:, :3, :3], (0, 2, 1))
    t_w2c = -np.einsum("fij,fj->fi", R_w2c, c2w[:, :3, 3])
    P = np.concatenate([R_w2c, t_w2c[..., None]], -1)  # (F, 3, 4)
    kept, points, first = [], [], []
    pending = list(tracks)
    for attempt in range(2):
        retry = []
        by_length: dict[int, list[np.ndarray]] = {}
        for t in pending:
            by_length.setdefault(len(t), []).append(t)
        for length, group in by_length.items():
            obs = np.stack(group)  # (T, L)
            X, cam = _dlt(P, frames, xn, obs)
            z = cam[..., 2]
            front = np.isfinite(z) & (z > 1e-9)
            uv = cam[..., :2] / np.where(front, z, 1.0)[..., None]
            err = np.where(front, np.linalg.norm(uv - xn[obs], axis=-1) * focal[frames[obs]], np.inf)
            if residuals and attempt == 0:
                first.append(err[front])
            good = err <= max_px
            for k in np.flatnonzero(~good.all(1)):
                if attempt == 0 and good[k].sum() >= 2:
                    retry.append(obs[k][good[k]])
            ok = good.all(1)
            if not ok.any():
                continue
            # triangulation angle: the widest pair of rays of the track
            rays = X[ok, None, :] - c2w[frames[obs[ok]], :3, 3]
            rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
            cos = np.einsum("tai,tbi->tab", rays, rays).min(axis=(1, 2))
            wide = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))) >= min_angle_deg
            kept += [o for o in obs[ok][wide]]
            points.append(X[ok][wide])
        pending = retry
    points = np.concatenate(points) if points else np.zeros((0, 3))
    if residuals:
        return kept, points, np.concatenate(first) if first else np.zeros(0)
    return kept, points


def _solve(c2w: np.ndarray, K: list[np.ndarray], frames: np.ndarray, xn: np.ndarray, tracks: list[np.ndarray],
           points: np.ndarray, free: np.ndarray, trusted: np.ndarray, prior: np.ndarray, sigma: float, loss_px: float,
           opt: AdjustOptions) -> np.ndarray:
    """One robust bundle adjustment (pycolmap / Ceres) of the frames the ``tracks`` observe: the
    poses of ``free`` frames and every point move, with priors on the free frames' centres at
    ``prior`` (F, 3), std ``sigma``; the ``trusted`` frames are held and keep the gauge."""
    rec = pycolmap.Reconstruction()
    used = sorted({int(f) for t in tracks for f in frames[t]})
    local: dict[int, dict[int, int]] = {f: {} for f in used}
    uv: dict[int, list[np.ndarray]] = {f: [] for f in used}
    for t in tracks:
        for o in t:
            f = int(frames[o])
            local[f][int(o)] = len(uv[f])
            k = K[f]
            uv[f].append(np.array([xn[o, 0] * k[0, 0] + k[0, 2], xn[o, 1] * k[1, 1] + k[1, 2]]))
    for f in used:
        k = K[f]
        cam = pycolmap.Camera(model="PINHOLE", width=int(2 * k[0, 2] + 2), height=int(2 * k[1, 2] + 2),
                              params=[k[0, 0], k[1, 1], k[0, 2], k[1, 2]], camera_id=f + 1)
        rec.add_camera_with_trivial_rig(cam)
        image = pycolmap.Image(name=str(f), keypoints=np.asarray(uv[f]).reshape(-1, 2), camera_id=f + 1,
                               image_id=f + 1)
        rec.add_image_with_trivial_frame(image, cam_from_world_from_c2w(c2w[f]))
    for t, X in zip(tracks, points):
        track = pycolmap.Track()
        for o in t:
            track.add_element(int(frames[o]) + 1, local[int(frames[o])][int(o)])
        rec.add_point3D(X, track, np.zeros(3, dtype=np.uint8))
    config = pycolmap.BundleAdjustmentConfig()
    priors = []
    for f in used:
        config.add_image(f + 1)
        if not free[f]:
            config.set_constant_rig_from_world_pose(rec.image(f + 1).frame_id)
            continue
        p = pycolmap.PosePrior()
        p.corr_data_id = pycolmap.data_t(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, f + 1), f + 1)
        p.position = prior[f]
        p.position_covariance = np.eye(3) * sigma ** 2
        p.coordinate_system = pycolmap.PosePriorCoordinateSystem.CARTESIAN
        priors.append(p)
    for pid in rec.point3D_ids():
        config.add_variable_point(pid)
    ba = pycolmap.BundleAdjustmentOptions()
    ba.refine_focal_length = ba.refine_principal_point = ba.refine_extra_params = False
    ba.print_summary = False
    ba.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    ba.ceres.loss_function_scale = loss_px
    ba.ceres.solver_options.max_num_iterations = opt.max_iterations
    ba.ceres.solver_options.num_threads = 1  # small problems; one thread keeps the result repeatable
    po = pycolmap.PosePriorBundleAdjustmentOptions()
    po.ceres.prior_position_loss_function_type = pycolmap.LossFunctionType.CAUCHY
    po.alignment_ransac.random_seed = 0  # its first move onto the priors is a RANSAC: repeatable
    pycolmap.create_pose_prior_bundle_adjuster(ba, po, config, priors, rec).solve()
    out = c2w.copy()
    for f in used:
        out[f] = c2w_from_cam_from_world(rec.image(f + 1).cam_from_world())
    # The adjuster first moves the whole model onto the priors by a Sim(3), the held frames
    # with it; they keep their relative poses, so the inverse of that Sim(3) follows from two
    # of them and puts them back exactly.
    held = [f for f in used if trusted[f]]
    if len(held) >= 2:
        a = held[0]
        b = max(held[1:], key=lambda f: np.linalg.norm(c2w[f, :3, 3] - c2w[a, :3, 3]))
        R = c2w[a, :3, :3] @ out[a, :3, :3].T
        span = np.linalg.norm(out[b, :3, 3] - out[a, :3, 3])
        scale = np.linalg.norm(c2w[b, :3, 3] - c2w[a, :3, 3]) / span if span > 0 else 1.0
        t = c2w[a, :3, 3] - scale * R @ out[a, :3, 3]
        out[used] = align_poses_sim3(out[used], scale, R, t)
        out[held] = c2w[held]
    return out


def _groups(frames: np.ndarray, tracks: list[np.ndarray], members: np.ndarray, min_points: int) -> list[np.ndarray]:
    """The groups of ``members`` (F,) bool frames that the tracks tie together: two frames are
    tied when ``min_points`` tracks observe both.  Returns the groups as arrays of frames."""
    n = len(members)
    shared = np.zeros((n, n), np.int64)
    for t in tracks:
        f = np.unique(frames[t])
        f = f[members[f]]
        shared[np.ix_(f, f)] += 1
    parent = list(range(n))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for a, b in zip(*np.nonzero(np.triu(shared >= min_points, 1))):
        parent[find(int(a))] = find(int(b))
    roots = np.array([find(a) for a in range(n)])
    return [np.flatnonzero(members & (roots == r)) for r in np.unique(roots[members])]


def _label_gauge(adjusted: np.ndarray, labels: np.ndarray, sigma: float, iterations: int = 5):
    """The similarity (s, R, t) that best maps a group's adjusted poses (n, 4, 4) onto its labels:
    the centres weighted by the centre priors' std ``sigma``, the rotations by the labels' own
    scatter about the fit (at least 1 deg).  A group's gauge is free in its reprojections, and
    its centres alone can leave it loose: a short arc of a ring fixes no turn about its chord
    (the dino ring at 50 %: a 4-frame group settled 33 deg turned, its own geometry right to 3
    deg).  Negative log-likelihood: |y - s R x|^2 / (2 sigma^2) per centre, and per rotation
    about |R_label - R R_adjusted|_F^2 / (4 sigma_r^2) (the chordal distance, 2 theta^2 for a
    small angle theta), so R maximises tr(R^T M) with M below (a weighted Procrustes)."""
    D = labels[:, :3, :3] @ np.transpose(adjusted[:, :3, :3], (0, 2, 1))  # label rotation = D_i adjusted
    x, y = adjusted[:, :3, 3], labels[:, :3, 3]
    X, Y = x - x.mean(0), y - y.mean(0)
    R = project_to_so3(D.sum(0))
    s = 1.0
    for _ in range(iterations):
        s = max(float(np.einsum("ni,ni->", Y, X @ R.T) / max(np.sum(X * X), 1e-300)), 1e-6) if np.sum(X * X) > 0 else 1.0
        sigma_r = max(float(np.sqrt(np.mean(rotation_distance(D, R[None]) ** 2))), np.radians(1.0))
        M = (s / sigma ** 2) * Y.T @ X + D.sum(0) / (2.0 * sigma_r ** 2)
        R = project_to_so3(M)
    return s, R, y.mean(0) - s * R @ x.mean(0)


def _median_stride(c2w: np.ndarray, sequences: list[str], time_indices: list[int]) -> float:
    """Median distance between consecutive frames of a sequence."""
    order = sorted(range(len(c2w)), key=lambda k: (sequences[k], time_indices[k]))
    d = [np.linalg.norm(c2w[b, :3, 3] - c2w[a, :3, 3]) for a, b in zip(order, order[1:])
         if sequences[a] == sequences[b]]
    d = [x for x in d if x > 0]
    return float(np.median(d)) if d else 0.0


def adjust_given_poses(c2w: np.ndarray, intrinsics: list[Intrinsics], pairs, free: np.ndarray,
                       active: np.ndarray, sequences: list[str], time_indices: list[int],
                       options: AdjustOptions | None = None) -> AdjustResult:
    """Bundle-adjust the ``free`` frames' poses (F, 4, 4) on the verified ``pairs`` (i, j, pixels
    in i (M, 2), pixels in j (M, 2)) among ``active`` frames; the other active frames (SfM's)
    are held and fix the gauge with the free ones' centre priors (module doc); ``sequences``
    and ``time_indices`` give the capture order.  With nothing to adjust, the poses come back
    unchanged and ``info["skipped"]`` says why."""
    opt = options or AdjustOptions()
    c2w = np.asarray(c2w, dtype=np.float64)
    n = len(c2w)
    free = np.asarray(free, bool) & np.asarray(active, bool)
    none = AdjustResult(c2w.copy(), np.zeros(n, bool))
    pairs = [p for p in (pairs or []) if active[p[0]] and active[p[1]] and len(p[2])]
    if not free.any() or not pairs:
        none.info["skipped"] = "no given label in a verified pair"
        return none
    sigma = opt.prior_stride * _median_stride(c2w, sequences, time_indices)
    if not sigma > 0:
        none.info["skipped"] = "the given camera centres do not move"
        return none
    K = [np.asarray(k.K, dtype=np.float64) for k in intrinsics]
    focal = np.array([np.sqrt(k.fx * k.fy) for k in intrinsics])
    frames, pixels, tracks = _tracks(n, pairs)
    xn = np.zeros_like(pixels)
    for f in np.unique(frames):
        sel = frames == f
        xn[sel] = pixels_to_normalised(pixels[sel], K[f], intrinsics[f].dist)
    # the view-span guard: a frame whose matches cover a narrow view is held at its label
    span = np.array([view_span_deg(xn[frames == f]) for f in range(n)])
    fov = np.array([np.degrees(2.0 * np.arctan(k.width / (2.0 * k.fx))) for k in intrinsics])
    narrow = free & (span < opt.min_span_share * fov)
    held = active & ~free
    if int(held.sum()) == 1:  # one held frame cannot restore the gauge (`_solve`): adjust it too
        free = free | held
    start, cur = c2w.copy(), c2w.copy()
    prior = c2w[:, :3, 3].copy()
    trusted = active & ~free  # SfM's frames: held, and they fix the gauge
    info: dict = {"tracks": len(tracks), "held_narrow": int(narrow.sum())}
    _, _, residual = _triangulate(cur, frames, xn, tracks, np.inf, focal, opt.min_angle_deg, residuals=True)
    limit_px = float(np.median(focal)) * np.tan(np.radians(opt.max_start_deg))
    max_px = float(np.clip(opt.start_factor * np.median(residual), opt.final_px, max(limit_px, opt.final_px))) \
        if len(residual) else opt.final_px
    info["start_px"] = max_px
    schedule = []
    while max_px > opt.final_px:
        schedule.append(max_px)
        max_px /= opt.shrink
    schedule += [opt.final_px, opt.final_px]
    def triangulate(among: np.ndarray, max_px: float):
        # the tracks' observations in the ``among`` frames, triangulated with the current poses
        sub = [t[among[frames[t]]] for t in tracks]
        return _triangulate(cur, frames, xn, [t for t in sub if len(t) >= 2], max_px, focal, opt.min_angle_deg)

    candidates = free & ~narrow
    rejected = np.zeros(n, bool)
    while True:
        for max_px in schedule:
            kept, points = triangulate(candidates | trusted, max_px)
            seen = np.bincount(frames[np.concatenate(kept)] if kept else np.zeros(0, np.int64), minlength=n)
            # every candidate moves (its centre prior holds it where its matches say little);
            # only those with enough observations count as placed
            move = candidates & (seen > 0)
            placed = candidates & (seen >= opt.min_observations)
            if int(placed.sum()) < 2 or not kept:
                none.info["skipped"] = (f"{int(placed.sum())} given label(s) with {opt.min_observations} observations "
                                        f"over {opt.min_span_share:.0%} of the view")
                return none
            # the robust loss's scale follows the round's threshold: a 1 px scale would ignore
            # the large residuals that the first rounds must reduce
            cur = _solve(cur, K, frames, xn, kept, points, move, trusted, prior, sigma, max(opt.loss_px, max_px / 4),
                         opt)
            info.update(points=len(kept), observations=int(seen.sum()))
        # Each group of placed frames that the points tie together (and no held frame fixes) takes
        # the gauge its labels' centres and rotations agree on best (`_label_gauge`); a group of
        # two is two-view geometry and must pass the two-view guard; a frame tied to none is
        # not placed.
        pairs_held = 0
        regauged = []  # the groups that took their labels' gauge (the last round keeps them)
        for g in _groups(frames, kept, placed | trusted, opt.min_link_points):
            if trusted[g].any():
                continue
            if len(g) == 1:  # counted with the frames of too few matches
                placed[g] = False
                continue
            if len(g) == 2:
                if span[g].min() < opt.min_pair_span_deg:
                    placed[g] = False
                    pairs_held += 2
                continue
            cur[g] = align_poses_sim3(cur[g], *_label_gauge(cur[g], start[g], sigma))
            regauged.append(g)
        if not placed.any():
            none.info["skipped"] = "no group of frames that the matches tie together"
            return none
        # A part of the scene that few matches tie to the rest can settle turned as a whole (the
        # room's seq-04 stretch, 80 deg, from labels 15 deg off): a frame that turned or moved
        # far more than the others is left out, and the last rounds run again without it (once).
        moved = np.linalg.norm(cur[:, :3, 3] - start[:, :3, 3], axis=1)
        turned = rotation_distance(cur[:, :3, :3], start[:, :3, :3], degrees=True)
        far = placed & ((turned > max(opt.outlier_factor * np.median(turned[placed]), opt.outlier_turn_deg))
                        | (moved > max(opt.outlier_factor * np.median(moved[placed]), opt.outlier_factor * sigma)))
        schedule = [opt.final_px, opt.final_px]
        if not far.any() or rejected.any():
            break
        rejected |= far
        candidates &= ~far
        cur = np.where(rejected[:, None, None], start, cur)
    if opt.polish_px > 0:  # the last round (AdjustOptions.polish_px)
        kept, points = triangulate(placed | trusted, opt.polish_px)
        if kept:
            cur = _solve(cur, K, frames, xn, kept, points, placed, trusted, prior, sigma, opt.loss_px, opt)
            for g in regauged:
                cur[g] = align_poses_sim3(cur[g], *_label_gauge(cur[g], start[g], sigma))
    cur[~placed] = start[~placed]  # what the last round could not place keeps its label
    moved = np.linalg.norm(cur[:, :3, 3] - start[:, :3, 3], axis=1)[placed]
    turned = rotation_distance(cur[placed, :3, :3], start[placed, :3, :3], degrees=True)
    info.update(adjusted=int(placed.sum()), held_pair=pairs_held,
                held_few=int((free & ~narrow & ~placed & ~rejected).sum() - pairs_held),
                rejected=int(rejected.sum()), median_shift=float(np.median(moved)),
                median_turn_deg=float(np.median(turned)), prior_sigma=sigma)
    return AdjustResult(cur, placed, info)
