"""Rotation averaging: camera rotations from the relative rotations of matched frame pairs.

Given labels that are off by several degrees (noisy ground truth, a user's own poses) are a
bad start for the joint field-and-pose optimisation on some scenes: along a street, where the
cameras move on a line and most points are far, the epipolar and photometric terms trade a
rotation error for a translation error, and the translations drift (docs/BENCHMARKS.md).  The
relative rotation of two frames, though, is fixed by their verified matches alone (the
essential matrix), and the rotations of many overlapping pairs over-determine every camera's.
So the labels' rotations are replaced by the robust average of the pairs' (an L1-like
iteratively reweighted chordal mean, as in Hartley et al., "Rotation averaging", IJCV 2013),
which does not depend on how far off they were; the camera centres are kept.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .camera import Intrinsics, pixels_to_normalised
from .rotations import project_to_so3, rotation_distance
from .twoview import essential_from_motion, homogeneous, sampson_distances


@dataclass
class RelativeRotation:
    i: int
    j: int
    R: np.ndarray  # (3, 3) R_j^T R_i of the c2w rotations: camera i's axes in camera j's frame
    inliers: int


def _support(R: np.ndarray, t: np.ndarray, xi: np.ndarray, xj: np.ndarray, threshold: float) -> int:
    """Matches (normalised points) that the motion x_j ~ R x_i + t explains within ``threshold``:
    the Sampson distance to its essential matrix, or with no translation the transfer x_j ~ R x_i."""
    n = np.linalg.norm(t)
    if n < 1e-9:
        p = homogeneous(xi) @ R.T
        return int(np.sum(np.linalg.norm(p[:, :2] / p[:, 2:3] - xj, axis=1) < threshold))
    return int(np.sum(sampson_distances(essential_from_motion(R, t / n), xi, xj) < threshold))


def view_span_deg(x: np.ndarray) -> float:
    """How much of the view normalised points (M, 2) cover: twice the angle of their 90th
    percentile distance from their median (deg)."""
    if len(x) == 0:
        return 0.0
    dev = np.linalg.norm(x - np.median(x, 0), axis=1)
    return float(np.degrees(2.0 * np.arctan(np.percentile(dev, 90))))


def relative_rotations(pairs, intrinsics: list[Intrinsics], prior: np.ndarray | None = None, min_inliers: int = 15,
                       threshold_px: float = 1.0, min_span_deg: float = 12.0, seed: int = 0) -> list[RelativeRotation]:
    """The relative rotation of each matched pair (i, j, pixels in i (M, 2), pixels in j (M, 2)):
    the motions of its essential matrix (RANSAC at ``threshold_px``, then the cheirality check)
    and of its homography's decompositions are candidates, and those the matches support
    about as well as the best (95 % of its inliers) are equally good.  Matches on one plane (a
    facade, a wall) fit several motions exactly; among them, the one nearest the relative
    rotation of ``prior`` (F, 3, 3), the labels' c2w rotations, is taken.  Pairs with fewer than
    ``min_inliers`` supporting matches give none, and so do pairs whose matches cover less than
    ``min_span_deg`` of the view: there a turn of the camera trades against a shift (on the dino
    ring's 7-9 deg, pairs that ground truth fits to 0.2 px came out 13-15 deg off; the synthetic
    scenes' pairs cover 14-60 deg)."""
    cv2.setRNGSeed(seed)
    out = []
    for i, j, pi, pj in pairs:
        if i == j or len(pi) < max(min_inliers, 5):
            continue
        Ki, Kj = intrinsics[i], intrinsics[j]
        xi = pixels_to_normalised(np.asarray(pi, np.float64), Ki.K, Ki.dist)
        xj = pixels_to_normalised(np.asarray(pj, np.float64), Kj.K, Kj.dist)
        if min(view_span_deg(xi), view_span_deg(xj)) < min_span_deg:
            continue
        thr = threshold_px / (0.5 * (np.sqrt(Ki.fx * Ki.fy) + np.sqrt(Kj.fx * Kj.fy)))
        candidates = []
        E, mask = cv2.findEssentialMat(xi, xj, np.eye(3), method=cv2.RANSAC, prob=0.999, threshold=thr)
        if E is not None and E.shape == (3, 3):
            _, R, t, _ = cv2.recoverPose(E, xi, xj, np.eye(3), mask=mask)
            candidates.append((R, t.ravel()))
        H, _ = cv2.findHomography(xi, xj, cv2.RANSAC, thr)
        if H is not None:
            _, Rs, ts, _ = cv2.decomposeHomographyMat(H, np.eye(3))
            candidates += [(R, t.ravel()) for R, t in zip(Rs, ts)]
        if not candidates:
            continue
        support = [_support(R, t, xi, xj, thr) for R, t in candidates]
        good = [k for k, n in enumerate(support) if n >= 0.95 * max(support)]
        if prior is not None:
            want = prior[j].T @ prior[i]
            good.sort(key=lambda k: float(rotation_distance(want, candidates[k][0], degrees=True)))
        k = good[0]
        if support[k] >= min_inliers:
            out.append(RelativeRotation(int(i), int(j), candidates[k][0], support[k]))
    return out


def average_rotations(init: np.ndarray, relative: list[RelativeRotation], fixed: np.ndarray | None = None,
                      max_residual_deg: float = 20.0, floor_deg: float = 0.5, iterations: int = 100,
                      warmup: int = 10, tol_deg: float = 1e-4) -> tuple[np.ndarray, dict]:
    """Camera rotations (F, 3, 3) (c2w) that fit the pairs' relative rotations, from ``init``.

    Each sweep sets every free frame's rotation to the weighted chordal mean of what its pairs
    say it is, given the other frames' current rotations; a pair's weight is 1 / its residual
    (at least ``floor_deg``), which makes the mean L1-like, and after the first ``warmup``
    sweeps a pair off by more than ``max_residual_deg`` counts for nothing (from the start it
    would cut every pair of a frame that starts that far off).  ``fixed`` frames (bool (F,))
    keep their rotation; with none fixed, the result is turned as a whole onto ``init`` (the average fixes the
    rotations up to one global rotation).  Frames in no pair keep theirs.  Returns the rotations
    and a summary (pairs used, median residual, median change)."""
    R = np.array(init, dtype=np.float64, copy=True)
    F = len(R)
    fixed = np.zeros(F, bool) if fixed is None else np.asarray(fixed, bool)
    edges: list[list[tuple[int, np.ndarray]]] = [[] for _ in range(F)]  # frame -> (other, R_i = R_other @ M)
    for r in relative:
        edges[r.i].append((r.j, r.R))
        edges[r.j].append((r.i, r.R.T))
    free = [i for i in range(F) if edges[i] and not fixed[i]]
    for sweep in range(iterations):
        cutoff = max_residual_deg if sweep >= warmup else 180.0
        change = 0.0
        for i in free:
            estimates = np.stack([R[k] @ M for k, M in edges[i]])
            residual = np.asarray(rotation_distance(R[i], estimates, degrees=True))
            w = np.where(residual <= cutoff, 1.0 / np.maximum(residual, floor_deg), 0.0)
            if w.sum() == 0:
                continue
            new = project_to_so3(np.einsum("k,kab->ab", w, estimates))
            change = max(change, float(rotation_distance(R[i], new, degrees=True)))
            R[i] = new
        if change < tol_deg and sweep >= warmup:
            break
    if not fixed.any() and free:
        G = project_to_so3(sum(init[i] @ R[i].T for i in free))  # the global turn back onto init
        R[free] = G @ R[free]
    residuals = [float(rotation_distance(R[r.j].T @ R[r.i], r.R, degrees=True)) for r in relative]
    changes = [float(rotation_distance(init[i], R[i], degrees=True)) for i in free]
    return R, {"pairs": len(relative), "frames": len(free),
               "median_residual_deg": float(np.median(residuals)) if residuals else 0.0,
               "median_change_deg": float(np.median(changes)) if changes else 0.0}
