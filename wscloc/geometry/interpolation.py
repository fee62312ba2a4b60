"""Poses between poses: along the geodesic, and for frames of a sequence by their time."""

from __future__ import annotations

import numpy as np

from .lie import so3_exp, so3_log


def interpolate_pose(c2w_a: np.ndarray, c2w_b: np.ndarray, u: float) -> np.ndarray:
    """Pose at fraction u in [0, 1] from a to b: centre linear, rotation slerp (geodesic)."""
    Ra, Rb = c2w_a[:3, :3], c2w_b[:3, :3]
    out = np.eye(4)
    out[:3, :3] = Ra @ np.asarray(so3_exp(u * np.asarray(so3_log(Ra.T @ Rb))))
    out[:3, 3] = (1 - u) * c2w_a[:3, 3] + u * c2w_b[:3, 3]
    return out


def interpolate_in_time(frames, poses: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Poses for the frames without one, from the posed frames of the same sequence.

    frames: anything with ``name``, ``sequence`` and ``time_index`` (a run's frames); poses:
    name -> c2w (4, 4) of the posed ones.

    Between two posed frames: `interpolate_pose` at the time-index fraction.  Before the first
    or after the last posed frame of a sequence: the nearest posed frame's pose (constant
    extrapolation; extrapolating motion over a gap of sparse frames overshoots).  A sequence
    with no posed frame gives nothing (those frames stay without a pose)."""
    out: dict[str, np.ndarray] = {}
    by_seq: dict[str, list] = {}
    for f in frames:
        by_seq.setdefault(f.sequence, []).append(f)
    for seq in by_seq.values():
        seq.sort(key=lambda f: f.time_index)
        posed = [f for f in seq if f.name in poses]
        if not posed:
            continue
        times = np.array([f.time_index for f in posed])
        for f in seq:
            if f.name in poses:
                continue
            k = int(np.searchsorted(times, f.time_index))
            if k == 0:
                out[f.name] = np.array(poses[posed[0].name], dtype=np.float64)
            elif k == len(posed):
                out[f.name] = np.array(poses[posed[-1].name], dtype=np.float64)
            else:
                a, b = posed[k - 1], posed[k]
                u = (f.time_index - a.time_index) / (b.time_index - a.time_index)
                out[f.name] = interpolate_pose(poses[a.name], poses[b.name], u)
    return out
