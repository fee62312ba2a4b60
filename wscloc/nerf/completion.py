"""Completing the labels SfM left out, with the radiance field being trained.

A kept frame SfM did not register has an interpolated initial label, often tens of degrees
off; it trains nothing (`Trainer.active`).  At the fractions of training in
``NerfConfig.complete_at``, each such frame is placed in one of two ways, the first that
gives a sound pose:

* against the real images of placed frames: prepare's verified SIFT matches between the
  frame and placed frames are lifted to 3D by the field's depth at the placed frames'
  refined poses, then PnP.  Real-to-real matches survive where a mid-training render is too
  blurred for SIFT, and the depth is rendered only at the matched keypoints;
* by `wscloc.render_match`: render the field at the frame's best guess, match SIFT between
  the real image and the render, lift the matches by the rendered depth, solve PnP.  The guesses are the frame's time interpolation
between the refined poses of the placed frames of its sequence, then the nearest placed
frame in time.  An accepted pose becomes the frame's label and the frame joins training, so
a later round can place frames further out along the sequence from it.
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import TYPE_CHECKING

import numpy as np
import torch

from ..geometry.camera import pixels_to_normalised
from ..geometry.interpolation import interpolate_in_time
from ..metrics import ROTATION_ONLY_STATUSES
from ..render_match import (MatchedPose, RenderedView, RenderMatchConfig, lift_pixels, matching_size,
                            pose_from_points, pose_spread, render_and_match, window_depth)
from .api import NerfRenderer

if TYPE_CHECKING:  # the trainer imports this module
    from .trainer import Trainer


def _starts(tr: "Trainer", i: int, refined: np.ndarray) -> list[np.ndarray]:
    """Starting poses for frame i: time interpolation between placed frames, then the placed
    frame of its sequence nearest in time (each start costs renders of the field).  A frame
    whose label is a known rotation (`ROTATION_ONLY_STATUSES`) starts with that rotation at
    the first start's centre first."""
    d = tr.data
    placed = {d.names[j]: refined[j] for j in range(len(d.names)) if tr.active[j]}
    frames = [SimpleNamespace(name=n, sequence=s, time_index=t) for n, s, t in zip(d.names, d.sequences, d.time_indices)]
    out = []
    guess = interpolate_in_time([f for f in frames if f.name in placed or f.name == d.names[i]], placed)
    if d.names[i] in guess:
        out.append(guess[d.names[i]])
    same = [j for j in range(len(d.names)) if tr.active[j] and d.sequences[j] == d.sequences[i]]
    same.sort(key=lambda j: abs(d.time_indices[j] - d.time_indices[i]))
    out.extend(refined[j] for j in same[:1])
    if out and d.flags.get(d.names[i]) in ROTATION_ONLY_STATUSES:
        oriented = out[0].copy()
        oriented[:3, :3] = d.init_c2w[i][:3, :3]
        out.insert(0, oriented)
    # at a sequence's end the interpolation is the nearest placed frame itself: render it once
    unique: list[np.ndarray] = []
    for P in out:
        if not any(np.allclose(P, Q, rtol=0.0, atol=1e-9) for Q in unique):
            unique.append(P)
    return unique


# A placement must fix the pose, not only fit its points: at most this standard deviation of
# the camera centre, as a share of the median depth of the points, and of the rotation.
MAX_CENTRE_SPREAD = 0.005
MAX_ROTATION_SPREAD_DEG = 0.5


def partner_points(tr: "Trainer", renderer: NerfRenderer, i: int, refined: np.ndarray, max_depth_jump: float,
                   lifted: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Frame i's verified matches with placed frames as PnP correspondences: the placed
    frames' keypoints lifted to label-frame points (M, 3) by the field's depth at their refined
    poses, and frame i's keypoints as normalised image points (M, 2).  ``lifted`` keeps each
    match pair's correspondences across calls (a placed frame's pose does not change within a
    completion round, so neither do they)."""
    d = tr.data
    X, xy = [], []
    for p, (a, b, pa, pb) in enumerate(d.match_pairs or []):
        if i not in (a, b) or a == b:
            continue
        j, pj, pi = (b, pb, pa) if a == i else (a, pa, pb)
        if not tr.active[j] or len(pj) == 0:
            continue
        if lifted is not None and p in lifted:
            X.append(lifted[p][0])
            xy.append(lifted[p][1])
            continue
        c2w, Kj, codes = torch.as_tensor(refined[j], dtype=torch.float64), d.intrinsics[j], renderer.codes_for_frame(d.names[j])

        def depth_at(pix: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                z = renderer.depth_at(c2w, torch.as_tensor(pix), Kj, codes, coarse_only=False)
            return z[0].double().cpu().numpy()

        Xj, ok = lift_pixels(window_depth(depth_at, pj, Kj), Kj, refined[j], pj, max_depth_jump)
        X.append(Xj[ok])
        xy.append(pixels_to_normalised(pi[ok], d.intrinsics[i].K, d.intrinsics[i].dist))
        if lifted is not None:
            lifted[p] = (X[-1], xy[-1])
    if not X:
        return np.zeros((0, 3)), np.zeros((0, 2))
    return np.concatenate(X), np.concatenate(xy)


def _check_determined(res: MatchedPose, intrinsics, cfg: RenderMatchConfig) -> MatchedPose:
    """``res`` refused when its inliers leave the pose loose (`pose_spread`)."""
    if not res.accepted or res.inlier_points is None:
        return res
    X, xy = res.inlier_points
    K = matching_size(intrinsics, cfg.width)
    centre, rotation = pose_spread(X, xy, res.c2w, res.reprojection_px / float(np.sqrt(K.fx * K.fy)))
    depth = float(np.median((X - res.c2w[:3, 3]) @ res.c2w[:3, 2]))
    if centre > MAX_CENTRE_SPREAD * depth or rotation > MAX_ROTATION_SPREAD_DEG:
        res.accepted = False
        res.reason = (f"{res.inliers} PnP inliers leave the pose loose: centre +-{centre:.3g} "
                      f"({100 * centre / depth:.1f} % of the depth), rotation +-{rotation:.2f} deg")
    return res


def _accept(tr: "Trainer", i: int, best: MatchedPose, how: str, refined: np.ndarray) -> None:
    tr.place_frame(i, best.c2w, {"step": tr.step, "method": how, **best.to_dict()})
    refined[i] = best.c2w  # a placed frame is a partner for the frames after it
    tr.log(f"nerf: placed {tr.data.names[i]} {how} at step {tr.step} "
           f"({best.inliers} inliers of {best.matches}, {best.reprojection_px:.2f} px)")


def complete_frames(tr: "Trainer") -> dict[str, MatchedPose]:
    """One completion round over the frames not in training; places those whose pose is
    sound (`Trainer.place_frame`).  Matching to placed frames goes first, again and again
    while it places frames (each placed frame can anchor its neighbours, outward along the
    sequence); render-and-match then tries the rest once.  Returns each tried frame's best
    outcome."""
    d = tr.data
    renderer = NerfRenderer(tr.model, tr.poses, tr.norm, tr.cfg, d.names, tr.device, d.sequences, d.time_indices,
                            freeze=False)
    renderer.progress = tr.progress()
    cfg = RenderMatchConfig(width=tr.cfg.complete_width, min_inliers=tr.cfg.complete_min_inliers)
    refined = tr.refined_c2w()
    results: dict[str, MatchedPose] = {}
    was_training = tr.model.training
    tr.model.eval()
    try:
        lifted: dict = {}  # match pair -> its lifted correspondences, kept across the passes
        placed_any = True
        while placed_any:
            placed_any = False
            for i in [j for j in range(len(d.names)) if not tr.active[j]]:
                X, xy = partner_points(tr, renderer, i, refined, cfg.max_depth_jump, lifted)
                if len(X) == 0:
                    continue
                res = _check_determined(pose_from_points(X, xy, d.intrinsics[i], cfg), d.intrinsics[i], cfg)
                results[d.names[i]] = res
                if res.accepted:
                    _accept(tr, i, res, "against placed frames", refined)
                    placed_any = True
        for i in [j for j in range(len(d.names)) if not tr.active[j]]:
            codes = renderer.codes_from_histogram(d.histograms[i], tau=float(tr.model.tau[i]))

            def draw(c2w, K):
                out = renderer.render(c2w, K, codes)
                return RenderedView(out.rgb[0], out.depth[0])

            best = results.get(d.names[i])
            for start in _starts(tr, i, refined):
                res = render_and_match(d.images[i], d.intrinsics[i], start, draw, cfg)
                if best is None or (res.accepted, res.inliers) > (best.accepted, best.inliers):
                    best = res
                if res.accepted:
                    break
            if best is None:
                continue
            results[d.names[i]] = best
            if best.accepted:
                _accept(tr, i, best, "by render-and-match", refined)
            else:
                tr.failed_placements[d.names[i]] = {"step": tr.step, **best.to_dict()}
                tr.log(f"nerf: {d.names[i]} not placed at step {tr.step}: {best.reason}")
    finally:
        tr.model.train(was_training)
    return results
