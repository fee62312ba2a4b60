"""Completing the labels SfM left out, with the radiance field being trained.

A kept frame SfM did not register has an interpolated initial label, often tens of degrees
off; it trains nothing (`Trainer.active`).  At the fractions of training in
``NerfConfig.complete_at``, each such frame is placed by `wscloc.render_match`: render the
field at the frame's best guess, match SIFT between the real image and the render, lift the
matches by the rendered depth, solve PnP.  The guesses are the frame's time interpolation
between the refined poses of the placed frames of its sequence, then the nearest placed
frame in time.  An accepted pose becomes the frame's label and the frame joins training, so
a later round can place frames further out along the sequence from it.
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import TYPE_CHECKING

import numpy as np

from ..geometry.interpolation import interpolate_in_time
from ..render_match import MatchedPose, RenderedView, RenderMatchConfig, render_and_match
from .api import NerfRenderer

if TYPE_CHECKING:  # the trainer imports this module
    from .trainer import Trainer


def _starts(tr: "Trainer", i: int, refined: np.ndarray) -> list[np.ndarray]:
    """Starting poses for frame i: time interpolation between placed frames, then the placed
    frame of its sequence nearest in time (each start costs renders of the field)."""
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
    return out


def complete_frames(tr: "Trainer") -> dict[str, MatchedPose]:
    """One completion round over the frames not in training; places those render-and-match
    accepts (`Trainer.place_frame`).  Returns each tried frame's best outcome."""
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
        for i in [j for j in range(len(d.names)) if not tr.active[j]]:
            codes = renderer.codes_from_histogram(d.histograms[i], tau=float(tr.model.tau[i]))

            def draw(c2w, K):
                out = renderer.render(c2w, K, codes)
                return RenderedView(out.rgb[0], out.depth[0])

            best = None
            for start in _starts(tr, i, refined):
                res = render_and_match(d.images[i], d.intrinsics[i], start, draw, cfg)
                if best is None or (res.accepted, res.inliers) > (best.accepted, best.inliers):
                    best = res
                if res.accepted:
                    break
            if best is None:
                continue
            results[d.names[i]] = best
            outcome = {"step": tr.step, **best.to_dict()}
            if best.accepted:
                tr.place_frame(i, best.c2w, outcome)
                tr.log(f"nerf: placed {d.names[i]} by render-and-match at step {tr.step} "
                       f"({best.inliers} inliers of {best.matches}, {best.reprojection_px:.2f} px)")
            else:
                tr.failed_placements[d.names[i]] = outcome
                tr.log(f"nerf: {d.names[i]} not placed at step {tr.step}: {best.reason}")
    finally:
        tr.model.train(was_training)
    return results
