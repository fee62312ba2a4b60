"""Scene normalisation and training ray batches.

Scene normalisation
-------------------
The field works in *normalised scene coordinates*: x_n = (x - centre) / scale, chosen from the
data so that the initial camera centres and the scene points lie inside [-1, 1]^3 (no
per-scene constants).  The scene points are the SfM points of the initial labels
(points3D.txt) when there are enough of them, else points triangulated from prepare's
adjacent-frame SIFT matches with the initial poses, else only the cameras (then the extent is
a guess, and near / far are conservative).  near / far are z-depths in normalised units taken
from the depths of those points in the cameras that see them (robust percentiles); both can be
overridden.

Ray batches
-----------
Each step draws rays from a set of training frames: a fraction at the frame's SIFT keypoints
that are matched to an adjacent kept frame (paper III-A: "SIFT feature extraction ... to
identify and match feature points between adjacent frames"), the rest uniformly over the
image.  Keypoint rays use the sub-pixel keypoint position and bilinearly interpolated colour.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
import torch

from ..errors import WsclocError
from ..geometry.camera import pixels_to_normalised


@dataclass
class SceneNormalization:
    """x_n = (x - centre) / scale; near / far: z-depths along a camera's optical axis in
    normalised units (for a camera with unit sim(3) scale)."""

    centre: np.ndarray  # (3,) world (label-frame) units
    scale: float  # world units per normalised unit
    near: float
    far: float
    source: str = ""  # what the extent was derived from

    def to_dict(self) -> dict:
        return {"centre": [float(v) for v in self.centre], "scale": float(self.scale), "near": float(self.near),
                "far": float(self.far), "source": self.source}

    @classmethod
    def from_dict(cls, d: dict) -> "SceneNormalization":
        return cls(np.asarray(d["centre"], dtype=np.float64), float(d["scale"]), float(d["near"]), float(d["far"]),
                   d.get("source", ""))

    def c2w_to_normalised(self, c2w: np.ndarray) -> np.ndarray:
        """(..., 4, 4) world c2w (rotation block may carry a scale) -> normalised c2w with the
        same rotation block and the centre mapped."""
        out = np.array(c2w, dtype=np.float64, copy=True)
        out[..., :3, 3] = (out[..., :3, 3] - self.centre) / self.scale
        return out

    def c2w_from_normalised(self, c2w_n):
        """Inverse of :meth:`c2w_to_normalised` (numpy or torch, (..., 4, 4))."""
        if isinstance(c2w_n, torch.Tensor):
            out = c2w_n.clone()
            centre = torch.as_tensor(self.centre, dtype=c2w_n.dtype, device=c2w_n.device)
            out[..., :3, 3] = c2w_n[..., :3, 3] * self.scale + centre
            return out
        out = np.array(c2w_n, dtype=np.float64, copy=True)
        out[..., :3, 3] = out[..., :3, 3] * self.scale + self.centre
        return out

    def points_to_normalised(self, p: np.ndarray) -> np.ndarray:
        return (np.asarray(p, dtype=np.float64) - self.centre) / self.scale


def triangulate_matches(
    c2w: list[np.ndarray], K: list[np.ndarray], keypoints: list[np.ndarray], pairs: np.ndarray,
    matches: list[np.ndarray], min_angle_deg: float = 2.0, max_reproj_px: float = 4.0,
) -> np.ndarray:
    """Midpoint triangulation of matched keypoints with given poses.  Returns (M, 3) points
    that lie in front of both cameras, with a triangulation angle of at least
    ``min_angle_deg`` and reprojection error at most ``max_reproj_px`` in both images.
    Used only for scene bounds, so an approximate (undistorted-free) model is enough."""
    out = []
    for (i, j), m in zip(pairs, matches):
        if len(m) == 0:
            continue
        xy1, xy2 = keypoints[i][m[:, 0]].astype(np.float64), keypoints[j][m[:, 1]].astype(np.float64)
        d1 = _dirs_world(xy1, K[i], c2w[i])
        d2 = _dirs_world(xy2, K[j], c2w[j])
        o1, o2 = c2w[i][:3, 3], c2w[j][:3, 3]
        # closest points o1 + a d1, o2 + b d2
        w = o1 - o2
        a11, a12, a22 = (d1 * d1).sum(1), -(d1 * d2).sum(1), (d2 * d2).sum(1)
        b1, b2 = -(d1 * w).sum(1), (d2 * w).sum(1)
        det = a11 * a22 - a12 * a12
        ok = np.abs(det) > 1e-12
        det = np.where(ok, det, 1.0)
        a = (b1 * a22 - a12 * b2) / det
        b = (a11 * b2 - a12 * b1) / det
        p = 0.5 * ((o1 + a[:, None] * d1) + (o2 + b[:, None] * d2))
        cosang = (d1 * d2).sum(1) / np.linalg.norm(d1, axis=1) / np.linalg.norm(d2, axis=1)
        ok &= (a > 0) & (b > 0) & (cosang < math.cos(math.radians(min_angle_deg)))
        for xy, Kk, P in ((xy1, K[i], c2w[i]), (xy2, K[j], c2w[j])):
            uv, z = _project(p, Kk, P)
            ok &= (z > 0) & (np.linalg.norm(uv - xy, axis=1) <= max_reproj_px)
        out.append(p[ok])
    return np.concatenate(out, 0) if out else np.zeros((0, 3))


def _dirs_world(xy, K, c2w):
    d = np.stack([(xy[:, 0] - K[0, 2]) / K[0, 0], (xy[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(xy))], -1)
    return d @ c2w[:3, :3].T


def _project(p, K, c2w):
    R, t = c2w[:3, :3], c2w[:3, 3]
    pc = (p - t) @ R
    z = pc[:, 2]
    zs = np.where(np.abs(z) > 1e-12, z, 1e-12)
    return np.stack([K[0, 0] * pc[:, 0] / zs + K[0, 2], K[1, 1] * pc[:, 1] / zs + K[1, 2]], -1), z


def _in_view(pts: np.ndarray, K: np.ndarray, c2w: np.ndarray, size: tuple[int, int]):
    """(mask of the points in front of the camera and inside its image, their z-depths)."""
    w, h = size
    uv, z = _project(pts, K, c2w)
    return (z > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] <= w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] <= h - 0.5), z


def robust_scene_points(points: np.ndarray, c2w: np.ndarray, max_spread: float = 6.0) -> np.ndarray:
    """The points (M, 3) that may shape the scene frame: finite, in front of at least one
    camera, and not far outliers of the distance to the nearest camera.

    A point is a far outlier when that distance exceeds the median by more than ``max_spread``
    robust standard deviations (1.4826 MAD), and is never kept beyond ten times the median:
    points triangulated from wrong labels at almost no parallax land arbitrarily far away, and
    a few of them would otherwise make the volume many times too large."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    c2w = np.asarray(c2w, dtype=np.float64)
    if len(pts) == 0:
        return pts
    # z-depth of every point in every camera: (M, F)
    z = np.einsum("mfk,fk->mf", pts[:, None, :] - c2w[None, :, :3, 3], c2w[:, :3, 2])
    pts = pts[(z > 0).any(axis=1)]
    if len(pts) == 0:
        return pts
    centres = np.asarray(c2w, dtype=np.float64)[:, :3, 3]
    dist = np.full(len(pts), np.inf)
    for c in centres:  # nearest camera, without an (M, F, 3) array
        np.minimum(dist, np.linalg.norm(pts - c, axis=1), out=dist)
    med = float(np.median(dist))
    mad = 1.4826 * float(np.median(np.abs(dist - med)))
    cap = min(med + max_spread * mad, 10.0 * med) if med > 0 else np.inf
    return pts[dist <= max(cap, med)]


def compute_normalization(
    c2w: np.ndarray, K: list[np.ndarray], sizes: list[tuple[int, int]], points: np.ndarray | None = None,
    source: str = "points", margin: float = 1.05, near: float | None = None, far: float | None = None,
) -> SceneNormalization:
    """Normalisation from the cameras (F, 4, 4) and scene points (M, 3) (or None).

    centre / scale: the axis-aligned box of the camera centres and the 2-98 % percentile box
    of the `robust_scene_points`, grown by ``margin``, mapped to [-1, 1]^3.  near / far: 1st
    and 99th percentile of the z-depths of those points seen by each camera (inside its
    image), times 0.5 and 1.2; far is capped at the largest distance from a camera to a corner
    of the cube.
    """
    centres = np.asarray(c2w, dtype=np.float64)[:, :3, 3]
    if not np.all(np.isfinite(centres)):
        raise WsclocError("initial labels contain non-finite camera positions")
    pts = None
    if points is not None and len(points) >= 20:
        pts = robust_scene_points(points, c2w)
        if len(pts) < 20:
            warnings.warn(f"only {len(pts)} of {len(points)} scene points are in front of a camera and near one: "
                          "scene extent guessed from the camera spread", stacklevel=2)
            pts = None
    if pts is not None:
        lo_p, hi_p = np.percentile(pts, 2, axis=0), np.percentile(pts, 98, axis=0)
        lo, hi = np.minimum(lo_p, centres.min(0)), np.maximum(hi_p, centres.max(0))
    else:
        # Cameras only: assume the scene extends about as far again around the cameras.
        spread = float(np.max(centres.max(0) - centres.min(0))) if len(centres) > 1 else 0.0
        if spread <= 1e-9:
            raise WsclocError(
                "cannot derive scene bounds: no SfM points, no triangulable matches, and all initial camera "
                "centres coincide; pass --scene-scale / --near / --far explicitly")
        mid = 0.5 * (centres.max(0) + centres.min(0))
        lo, hi = mid - spread, mid + spread
        source = "cameras"
        if points is None or len(points) < 20:
            warnings.warn("no scene points for normalisation: scene extent guessed from the camera spread", stacklevel=2)
    centre = 0.5 * (lo + hi)
    scale = 0.5 * float(np.max(hi - lo)) * margin
    if scale <= 0 or not math.isfinite(scale):
        raise WsclocError(f"degenerate scene extent {lo} .. {hi}")
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    cn = (centres - centre) / scale
    far_cap = float(np.max(np.linalg.norm(cn[:, None] - corners[None], axis=-1)))
    if pts is not None:
        depths = []
        for P, Kk, size in zip(c2w, K, sizes):
            ok, z = _in_view(pts, Kk, P, size)
            depths.append(z[ok] / scale)
        d = np.concatenate(depths) if depths else np.zeros(0)
    else:
        d = np.zeros(0)
    if len(d) >= 20:
        near_auto = max(0.5 * float(np.percentile(d, 1)), 1e-3)
        far_auto = min(1.2 * float(np.percentile(d, 99)), far_cap)
    else:
        near_auto, far_auto = 0.02, far_cap
    near = near_auto if near is None else float(near)
    far = far_auto if far is None else float(far)
    if not (0 <= near < far):
        raise WsclocError(f"near / far must satisfy 0 <= near < far, got near={near:g}, far={far:g} (normalised units)")
    return SceneNormalization(centre=centre, scale=scale, near=near, far=far, source=source)


def frame_depths(c2w: np.ndarray, K: list[np.ndarray], sizes: list[tuple[int, int]], points: np.ndarray | None,
                 norm: SceneNormalization, min_points: int = 10) -> np.ndarray:
    """(F,) each camera's median z-depth of the `robust_scene_points` inside its image, in
    normalised units; a camera that sees fewer than ``min_points`` gets the median of the
    others, or the middle of near / far when none sees enough."""
    fallback = 0.5 * (norm.near + norm.far)
    pts = robust_scene_points(points, c2w) if points is not None and len(points) >= min_points else None
    out = np.full(len(c2w), np.nan)
    if pts is not None and len(pts) >= min_points:
        for i, (P, Kk, size) in enumerate(zip(c2w, K, sizes)):
            ok, z = _in_view(pts, Kk, P, size)
            if int(ok.sum()) >= min_points:
                out[i] = float(np.median(z[ok])) / norm.scale
    seen = np.isfinite(out)
    return np.where(seen, out, float(np.median(out[seen])) if seen.any() else fallback)


# -- ray batches --------------------------------------------------------------------------------


@dataclass
class RayBatch:
    frame: torch.Tensor  # (R,) long, index into the training frames
    xy: torch.Tensor  # (R, 2) float64 normalised camera coordinates ((u - cx) / fx, (v - cy) / fy)
    rgb: torch.Tensor  # (R, 3) float32 target colour in [0, 1]
    is_keypoint: torch.Tensor  # (R,) bool
    partner: torch.Tensor | None = None  # (R,) long: frame of the keypoint's match, -1 if none
    partner_xy: torch.Tensor | None = None  # (R, 2) float64 normalised camera coordinates there


class TrainingRays:
    """The training images, their keypoints and the sampler of ray batches.

    images: list of (H, W, 3) uint8; K: list of (3, 3); dist: list of OpenCV distortion tuples;
    keypoints: list of (Ni, 2) float pixel positions (may be empty).  Everything lives on CPU;
    batches move to the device in the trainer.
    """

    def __init__(self, images: list[np.ndarray], K: list[np.ndarray], dist: list[tuple] | None = None,
                 keypoints: list[np.ndarray] | None = None, partners: list[tuple[np.ndarray, np.ndarray]] | None = None):
        self.n = len(images)
        self.images = [torch.from_numpy(np.ascontiguousarray(im)).float().div_(255.0) for im in images]
        self.K = [np.asarray(k, dtype=np.float64) for k in K]
        self.dist = dist or [()] * self.n
        kps = keypoints or [np.zeros((0, 2))] * self.n
        kp_uv = [torch.from_numpy(np.asarray(k, dtype=np.float64).reshape(-1, 2)) for k in kps]
        # partners[i] = (frame (Ni,), pixel (Ni, 2)): where keypoint row k of frame i is matched
        partner = [torch.full((len(k),), -1, dtype=torch.long) for k in kp_uv]
        partner_xy = [torch.zeros(len(k), 2, dtype=torch.float64) for k in kp_uv]
        for i, pr in enumerate(partners or []):
            if pr is None or len(pr[0]) == 0:
                continue
            fr, uv = np.asarray(pr[0]).reshape(-1), np.asarray(pr[1], dtype=np.float64).reshape(-1, 2)
            if len(fr) != len(kp_uv[i]):
                raise ValueError(f"frame {i}: {len(fr)} partners for {len(kp_uv[i])} keypoints")
            partner[i] = torch.from_numpy(fr.astype(np.int64))
            xy = np.zeros_like(uv)
            for j in np.unique(fr):
                sel = fr == j
                xy[sel] = self.undistort(int(j), uv[sel])
            partner_xy[i] = torch.from_numpy(xy)
        # Flat tables over all frames, so that a batch is drawn with a few indexing ops rather
        # than a dozen per frame: pixels (each frame's rows at an offset), the undistorted
        # coordinates of distorted frames' pixels, and per keypoint its colour, undistorted
        # coordinates and partner (keypoints do not move, so these are computed once).
        sizes = [im.shape[:2] for im in self.images]
        self._hw = hw = torch.tensor([h * w for h, w in sizes], dtype=torch.long)
        self._width = torch.tensor([w for _, w in sizes], dtype=torch.long)
        self._pix_off = torch.cumsum(hw, 0) - hw
        self._pixels = torch.cat([im.reshape(-1, im.shape[-1]) for im in self.images]) if self.n else torch.zeros(0, 3)
        self.images = [self._pixels[o:o + n].view(h, w, -1) for o, n, (h, w) in zip(self._pix_off.tolist(), hw.tolist(), sizes)]
        self._K = torch.from_numpy(np.stack(self.K)) if self.n else torch.zeros(0, 3, 3, dtype=torch.float64)
        distorted = [i for i in range(self.n) if any(abs(c) > 0 for c in self.dist[i])]
        self._xy_off = torch.full((self.n,), -1, dtype=torch.long)
        maps, at = [], 0
        for i in distorted:
            h, w = sizes[i]
            grid = np.stack(np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64)), -1)
            maps.append(torch.from_numpy(self.undistort(i, grid.reshape(-1, 2))))
            self._xy_off[i] = at
            at += h * w
        self._xy_maps = torch.cat(maps) if maps else torch.zeros(0, 2, dtype=torch.float64)
        self._kp_count = counts = torch.tensor([len(k) for k in kp_uv], dtype=torch.long)
        self._kp_off = torch.cumsum(counts, 0) - counts
        self._kp_rgb = torch.cat([bilinear(im, k) if len(k) else im.new_zeros(0, im.shape[-1])
                                  for im, k in zip(self.images, kp_uv)]) if self.n else torch.zeros(0, 3)
        self._kp_xy = torch.cat([torch.from_numpy(self.undistort(i, k.numpy())) if len(k) else torch.zeros(0, 2, dtype=torch.float64)
                                 for i, k in enumerate(kp_uv)]) if self.n else torch.zeros(0, 2, dtype=torch.float64)
        self._kp_partner = torch.cat(partner) if self.n else torch.zeros(0, dtype=torch.long)
        self._kp_partner_xy = torch.cat(partner_xy) if self.n else torch.zeros(0, 2, dtype=torch.float64)

    def undistort(self, i: int, uv: np.ndarray) -> np.ndarray:
        """Pixels (M, 2) of frame i -> normalised camera coordinates (M, 2) (undistorted)."""
        return pixels_to_normalised(uv, self.K[i], self.dist[i])

    def size(self, i: int) -> tuple[int, int]:
        h, w = self.images[i].shape[:2]
        return w, h

    def sample(self, generator: torch.Generator, frames: torch.Tensor, rays_per_frame: int,
               keypoint_fraction: float) -> RayBatch:
        """``rays_per_frame`` rays from each frame in ``frames`` (long (B,)); a
        ``keypoint_fraction`` of them at keypoints (when the frame has any).  Rays come
        grouped by frame, in the order of ``frames``: the uniform ones, then the keypoints."""
        frames = torch.as_tensor(frames, dtype=torch.long).reshape(-1)
        n_kp = torch.where(self._kp_count[frames] > 0, int(round(rays_per_frame * keypoint_fraction)), 0)
        fr = frames.repeat_interleave(rays_per_frame)
        slot = torch.arange(rays_per_frame).repeat(len(frames))
        is_kp = slot >= (rays_per_frame - n_kp).repeat_interleave(rays_per_frame)
        r = torch.rand(len(fr), generator=generator, dtype=torch.float64)
        rgb = torch.empty(len(fr), self._pixels.shape[-1], dtype=self._pixels.dtype)
        xy = torch.empty(len(fr), 2, dtype=torch.float64)
        partner = torch.full((len(fr),), -1, dtype=torch.long)
        partner_xy = torch.zeros(len(fr), 2, dtype=torch.float64)
        uni = torch.nonzero(~is_kp).squeeze(1)
        if len(uni):
            f = fr[uni]
            idx = (r[uni] * self._hw[f]).long().clamp_(max=self._hw[f] - 1)  # pixel index in its frame
            rgb[uni] = self._pixels[self._pix_off[f] + idx]
            w = self._width[f]
            u, v = (idx % w).double(), (idx // w).double()
            K = self._K[f]
            xy[uni] = torch.stack([(u - K[:, 0, 2]) / K[:, 0, 0], (v - K[:, 1, 2]) / K[:, 1, 1]], -1)
            mapped = self._xy_off[f] >= 0
            if bool(mapped.any()):
                xy[uni[mapped]] = self._xy_maps[self._xy_off[f[mapped]] + idx[mapped]]
        kp = torch.nonzero(is_kp).squeeze(1)
        if len(kp):
            f = fr[kp]
            k = self._kp_off[f] + (r[kp] * self._kp_count[f]).long().clamp_(max=self._kp_count[f] - 1)
            rgb[kp], xy[kp] = self._kp_rgb[k], self._kp_xy[k]
            partner[kp], partner_xy[kp] = self._kp_partner[k], self._kp_partner_xy[k]
        return RayBatch(frame=fr, xy=xy, rgb=rgb, is_keypoint=is_kp, partner=partner, partner_xy=partner_xy)


def bilinear(img: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Colour of (H, W, C) ``img`` at float pixel positions (M, 2) (pixel centres at integers,
    clamped to the image)."""
    h, w = img.shape[:2]
    u = uv[:, 0].clamp(0, w - 1).float()
    v = uv[:, 1].clamp(0, h - 1).float()
    u0, v0 = u.floor().long().clamp(max=w - 2 if w > 1 else 0), v.floor().long().clamp(max=h - 2 if h > 1 else 0)
    u1, v1 = (u0 + 1).clamp(max=w - 1), (v0 + 1).clamp(max=h - 1)
    a, b = (u - u0.float())[:, None], (v - v0.float())[:, None]
    return (img[v0, u0] * (1 - a) * (1 - b) + img[v0, u1] * a * (1 - b) + img[v1, u0] * (1 - a) * b + img[v1, u1] * a * b)


def match_table(n_frames: int, pairs: list[tuple[int, int, np.ndarray, np.ndarray]]):
    """Keypoint rows of each of ``n_frames`` training frames from verified pairs (as
    `match_pairs` gives them), one row per match and direction.  Returns (keypoints: list of
    (Ni, 2) pixels, partners: list of (frame index (Ni,), partner pixel (Ni, 2)))."""
    kp_rows: list[list] = [[] for _ in range(n_frames)]
    pr_rows: list[list] = [[] for _ in range(n_frames)]
    pu_rows: list[list] = [[] for _ in range(n_frames)]
    for ia, ib, ka, kb in pairs:
        for i, j, ki, kj in ((ia, ib, ka, kb), (ib, ia, kb, ka)):
            kp_rows[i].append(ki)
            pr_rows[i].append(np.full(len(ki), j))
            pu_rows[i].append(kj)
    keypoints, partners = [], []
    for i in range(n_frames):
        if kp_rows[i]:
            keypoints.append(np.concatenate(kp_rows[i]))
            partners.append((np.concatenate(pr_rows[i]), np.concatenate(pu_rows[i])))
        else:
            keypoints.append(np.zeros((0, 2)))
            partners.append((np.zeros(0, np.int64), np.zeros((0, 2))))
    return keypoints, partners


def match_pairs(names: list[str], features: dict, matches: dict,
                adjacent_only: bool = False) -> list[tuple[int, int, np.ndarray, np.ndarray]]:
    """The verified pairs prepare wrote (only those of adjacent kept frames with
    ``adjacent_only``) whose frames are both training frames here, as (i, j, pixels in i
    (M, 2), pixels in j (M, 2)) with i, j indices into ``names``."""
    idx = {n: i for i, n in enumerate(names)}
    fnames = features["names"]
    out = []
    for (a, b), m, adjacent in zip(matches["pairs"], matches["matches"], matches["adjacent"]):
        ia, ib = idx.get(fnames[a]), idx.get(fnames[b])
        if ia is None or ib is None or len(m) == 0 or (adjacent_only and not adjacent):
            continue
        out.append((ia, ib, np.asarray(features["keypoints"][a], dtype=np.float64)[m[:, 0]],
                    np.asarray(features["keypoints"][b], dtype=np.float64)[m[:, 1]]))
    return out
