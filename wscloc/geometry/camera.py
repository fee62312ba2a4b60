"""Pinhole cameras in the OpenCV convention: x right, y down, z forward; pixel (0, 0) is the
centre of the top-left pixel, so pixel u covers [u - 0.5, u + 0.5).

Poses are camera-to-world 4x4 matrices (c2w).  Functions take numpy arrays or torch tensors
and return the same kind.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from . import _backend as B


@dataclass(frozen=True)
class Intrinsics:
    """A pinhole camera of ``width`` x ``height`` pixels.  ``dist`` holds OpenCV distortion
    coefficients (k1, k2, p1, p2[, k3]) or is empty for an ideal pinhole."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        vals = (self.fx, self.fy, self.cx, self.cy)
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width} x {self.height}")
        if not all(np.isfinite(vals)) or self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"focal lengths must be finite and positive, got fx={self.fx} fy={self.fy}")

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, width: int, height: int) -> "Intrinsics":
        """The same camera resampled to ``width`` x ``height`` (pixel-centre convention)."""
        sx, sy = width / self.width, height / self.height
        return replace(
            self,
            width=int(width),
            height=int(height),
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
        )

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in ("width", "height", "fx", "fy", "cx", "cy")}
        d["dist"] = list(self.dist)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Intrinsics":
        return cls(
            int(d["width"]), int(d["height"]), float(d["fx"]), float(d["fy"]),
            float(d["cx"]), float(d["cy"]), tuple(float(x) for x in d.get("dist", ())),
        )


def pixel_to_ray(uv, K, c2w=None):
    """Back-project pixels to rays.

    uv: (..., 2) pixel coordinates; K: (3, 3); c2w: optional (4, 4) or (..., 4, 4).
    Returns (origins, directions), each (..., 3).  Directions have unit z in the camera
    (so ``origin + depth * direction`` is the point at z-depth ``depth``), rotated into the
    world frame when c2w is given; they are not normalised.
    """
    xp = B.xp_of(uv)
    x = (uv[..., 0] - K[0, 2]) / K[0, 0]
    y = (uv[..., 1] - K[1, 2]) / K[1, 1]
    d_cam = xp.stack([x, y, xp.ones_like(x)], -1)
    if c2w is None:
        return xp.zeros_like(d_cam), d_cam
    R, t = c2w[..., :3, :3], c2w[..., :3, 3]
    d_world = (R @ d_cam[..., None])[..., 0]
    origins = xp.zeros_like(d_world) + t
    return origins, d_world


def pixels_to_normalised(uv, K, dist=()) -> np.ndarray:
    """Pixels (..., 2) -> undistorted normalised camera coordinates (M, 2) float64 (numpy).

    K: (3, 3); dist: OpenCV distortion coefficients (k1, k2, p1, p2[, k3]); none or all zero:
    the pinhole ((u - cx) / fx, (v - cy) / fy)."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    K = np.asarray(K, dtype=np.float64)
    if dist is None or not any(abs(c) > 0 for c in dist):
        return np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1]], -1)
    import cv2  # only distorted cameras need OpenCV: the geometry stays importable without it

    pts = cv2.undistortPoints(uv.reshape(-1, 1, 2), K, np.asarray(dist, dtype=np.float64))
    return pts.reshape(-1, 2).astype(np.float64)


def project(points_world, K, c2w):
    """Project world points (..., 3) into a camera with c2w (4, 4).

    Returns (uv (..., 2), z (...)): pixel coordinates and camera-frame depth.  Points behind
    the camera get z <= 0; callers decide what to do with them.
    """
    R, t = c2w[..., :3, :3], c2w[..., :3, 3]
    Rt = R.transpose(-1, -2) if B.xp_of(points_world) is not np else np.swapaxes(R, -1, -2)
    p_cam = (Rt @ (points_world - t)[..., None])[..., 0]
    z = p_cam[..., 2]
    u = K[0, 0] * p_cam[..., 0] / z + K[0, 2]
    v = K[1, 1] * p_cam[..., 1] / z + K[1, 2]
    xp = B.xp_of(points_world)
    return xp.stack([u, v], -1), z


def pixel_grid(width: int, height: int) -> np.ndarray:
    """(H, W, 2) float64 array of pixel centres (u, v)."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    return np.stack([u, v], -1)


def rotation_looking(forward, up) -> np.ndarray:
    """Camera-to-world rotations (..., 3, 3) in the OpenCV convention (x right, y down, z
    forward) for viewing directions ``forward`` (..., 3) with the image's "up" towards ``up``
    (3,) (no roll).  ``forward`` must not be parallel to ``up``."""
    f = np.asarray(forward, dtype=np.float64)
    f = f / np.linalg.norm(f, axis=-1, keepdims=True)
    right = np.cross(f, np.asarray(up, dtype=np.float64))
    right = right / np.linalg.norm(right, axis=-1, keepdims=True)
    return np.stack([right, np.cross(f, right), f], -1)


def look_at(centre, target, up) -> np.ndarray:
    """Camera-to-world (4, 4) at ``centre`` looking at ``target``, image up towards ``up``."""
    c2w = np.eye(4)
    c2w[:3, :3] = rotation_looking(np.asarray(target, dtype=np.float64) - centre, up)
    c2w[:3, 3] = centre
    return c2w
