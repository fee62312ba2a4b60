"""Exact ray casting of the synthetic scene (numpy, vectorised).

Rays are intersected analytically with every box (slab method in the box's frame): the room
is seen from inside (the exit distance), the other boxes from outside (the entry distance).
The nearest hit gives the face; its texture is looked up with trilinear mip-mapping (the mip
level follows the pixel's footprint on the surface, so distant or grazing surfaces do not
alias), then shaded by a view-independent light.

``render`` is the ground-truth renderer other stages' tests can call::

    rgb, depth = render(scene, intrinsics, c2w)   # (H, W, 3) float32 in [0, 1], (H, W) metres

Depth is z-depth in the camera (OpenCV z), NaN where a ray hits nothing (never inside the room;
the sky of an open scene).
"""

from __future__ import annotations

import numpy as np

from ..geometry.camera import Intrinsics, pixel_grid, pixel_to_ray
from .scene import SynthScene

_T_MIN = 1e-6


def _hit_box(box, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Slab-method intersection of rays (n, 3) with one box.

    Returns (t (n,), inf on a miss; face (n,) = 2 axis + (1 on the + side)).  An object box
    is hit where the ray enters it (the slab entered last); the room, seen from inside, where
    the ray leaves it (the slab left first)."""
    o = (origins - box.centre) @ box.rotation  # (n, 3) in the box frame
    d = dirs @ box.rotation
    d[np.abs(d) < 1e-12] = 1e-12  # no exact zeros: slabs become +-inf cleanly
    inv = np.reciprocal(d)
    lo, hi = [], []
    for k in range(3):
        a = (-box.half[k] - o[:, k]) * inv[:, k]
        b = (box.half[k] - o[:, k]) * inv[:, k]
        lo.append(np.minimum(a, b))
        hi.append(np.maximum(a, b))
    near = np.maximum(np.maximum(lo[0], lo[1]), lo[2])
    far = np.minimum(np.minimum(hi[0], hi[1]), hi[2])
    if box.inside:
        t = far
        axis = np.where(hi[0] == far, 0, np.where(hi[1] == far, 1, 2))
    else:
        t = near
        axis = np.where(lo[0] == near, 0, np.where(lo[1] == near, 1, 2))
    d_axis = np.where(axis == 0, d[:, 0], np.where(axis == 1, d[:, 1], d[:, 2]))
    # Leaving the room through its + face when moving along +axis; entering a box through
    # its + face when moving along -axis.
    plus = d_axis > 0 if box.inside else d_axis < 0
    t = np.where((near <= far) & (t > _T_MIN), t, np.inf)
    return t, 2 * axis + plus


def trace(scene: SynthScene, origins: np.ndarray, dirs: np.ndarray,
          windows: list[tuple[int, np.ndarray | None]] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit of rays ``origins + t * dirs`` (each (N, 3)).

    ``windows``: (box index, ray indices) for the objects that may be hit (from
    ``object_windows``, or None for all rays); all objects against all rays when None.  The room
    (in an enclosed scene) is always traced against every ray.

    Returns (t (N,) float64, inf where nothing is hit; face (N,) int64, -1 where nothing is
    hit).  With directions of unit camera z (``pixel_to_ray``), t is the z-depth.
    """
    origins = np.ascontiguousarray(origins, dtype=np.float64)
    dirs = np.ascontiguousarray(dirs, dtype=np.float64)
    if scene.enclosed:
        t, face = _hit_box(scene.room, origins, dirs)
        face = np.where(np.isfinite(t), face, -1)
    else:
        t = np.full(len(origins), np.inf)
        face = np.full(len(origins), -1, np.int64)
    if windows is None:
        windows = [(b, None) for b in scene.object_indices]
    for b, rays in windows:
        if rays is None:
            tb, fb = _hit_box(scene.boxes[b], origins, dirs)
            closer = tb < t
            t = np.where(closer, tb, t)
            face = np.where(closer, 6 * b + fb, face)
        elif len(rays):
            tb, fb = _hit_box(scene.boxes[b], np.take(origins, rays, axis=0), np.take(dirs, rays, axis=0))
            closer = tb < np.take(t, rays)
            idx = rays[closer]
            t[idx] = tb[closer]
            face[idx] = 6 * b + fb[closer]
    return t, face


_BOX_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
_BOX_EDGES = np.array([(i, j) for i in range(8) for j in range(i + 1, 8)
                       if np.sum(_BOX_SIGNS[i] != _BOX_SIGNS[j]) == 1])  # (12, 2) corner pairs


def object_windows(scene: SynthScene, intrinsics: Intrinsics, c2w: np.ndarray,
                   margin_px: float = 1.5) -> list[tuple[int, np.ndarray]]:
    """For each object that may appear in the image, its index and the pixel indices (into
    the H*W raster, row-major) of its projected bounding rectangle, grown by ``margin_px``.

    ``c2w`` is (4, 4) or (H, 4, 4) (one pose per row): the rectangle covers the box under
    every pose, so it is conservative for rolling shutter too.  Box edges are clipped at a
    near plane first, so a box reaching behind the camera still gets a tight rectangle.
    """
    K = intrinsics
    W, H = K.width, K.height
    indices = scene.object_indices
    objects = [scene.boxes[b] for b in indices]
    if not objects:
        return []
    poses = np.asarray(c2w, dtype=np.float64).reshape(-1, 4, 4)
    if len(poses) > 33:
        # Row poses change smoothly: every k-th row and the last one, with one more pixel of
        # margin, bound the box's image under all of them.
        step = -(-len(poses) // 32)
        poses = np.concatenate([poses[::step], poses[-1:]])
        margin_px += 1.0
    R, tr = poses[:, :3, :3], poses[:, :3, 3]
    corners = np.stack([b.centre + (_BOX_SIGNS * b.half) @ b.rotation.T for b in objects])  # (B, 8, 3)
    B = len(objects)
    cam = ((corners.reshape(1, -1, 3) - tr[:, None]) @ R).reshape(-1, B, 8, 3)  # (P, B, 8, 3)
    a, c = cam[:, :, _BOX_EDGES[:, 0]], cam[:, :, _BOX_EDGES[:, 1]]  # (P, B, 12, 3) edge ends
    z_near = 1e-3
    za, zc = a[..., 2:], c[..., 2:]
    # Move an end behind the near plane to where its edge crosses the plane.
    with np.errstate(divide="ignore", invalid="ignore"):
        s_cross = np.clip((z_near - za) / (zc - za), 0.0, 1.0)
    cross = a + s_cross * (c - a)
    a = np.where(za < z_near, cross, a)
    c = np.where(zc < z_near, cross, c)
    pts = np.concatenate([a, c], 2).transpose(1, 0, 2, 3).reshape(B, -1, 3)  # (B, P * 24, 3)
    front = pts[..., 2] >= z_near * 0.999  # ends left behind: edges wholly behind the plane
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K.fx * pts[..., 0] / pts[..., 2] + K.cx
        v = K.fy * pts[..., 1] / pts[..., 2] + K.cy
    out = []
    for i in range(B):
        if not front[i].any():
            continue
        ui, vi = u[i][front[i]], v[i][front[i]]
        u0 = max(int(np.floor(ui.min() - margin_px)), 0)
        u1 = min(int(np.ceil(ui.max() + margin_px)), W - 1)
        v0 = max(int(np.floor(vi.min() - margin_px)), 0)
        v1 = min(int(np.ceil(vi.max() + margin_px)), H - 1)
        if u0 > u1 or v0 > v1:
            continue
        rows = np.arange(v0, v1 + 1)
        cols = np.arange(u0, u1 + 1)
        out.append((indices[i], (rows[:, None] * W + cols[None, :]).reshape(-1)))
    return out


def _bilinear(atlas, face, level, s, t) -> np.ndarray:
    """Bilinear lookup in one mip level per sample.  s, t: (N,) metres along the face's u, v."""
    L = atlas.offset.shape[1]
    flat = face * L + level
    texel = np.take(atlas.texel_m, face) * np.exp2(level)
    w = np.take(atlas.width, flat)
    h = np.take(atlas.height, flat)
    x = s / texel - 0.5
    y = t / texel - 0.5
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = (x - x0)[:, None].astype(np.float32)
    fy = (y - y0)[:, None].astype(np.float32)
    x0 = x0.astype(np.int64)
    y0 = y0.astype(np.int64)
    xa = np.clip(x0, 0, w - 1)
    xb = np.clip(x0 + 1, 0, w - 1)
    ya = np.clip(y0, 0, h - 1)
    yb = np.clip(y0 + 1, 0, h - 1)
    base = np.take(atlas.offset, flat)
    tx = atlas.texels
    row_a = base + ya * w
    row_b = base + yb * w
    top = np.take(tx, row_a + xa, axis=0)
    top += (np.take(tx, row_a + xb, axis=0) - top) * fx
    bottom = np.take(tx, row_b + xa, axis=0)
    bottom += (np.take(tx, row_b + xb, axis=0) - bottom) * fx
    top += (bottom - top) * fy
    return top


def shade(scene: SynthScene, origins: np.ndarray, dirs: np.ndarray, t: np.ndarray, face: np.ndarray,
          pixel_angle: float, lod_bias: float = -0.5) -> np.ndarray:
    """Colour (N, 3) float32 of the hits ``(t, face)`` of rays (origins, dirs), the
    ``background`` where nothing is hit.  ``pixel_angle`` is 1 / focal (radians per pixel at the centre); it sets
    the texture footprint: a pixel covers t / (f sqrt|n . d|) metres of surface (for d with
    unit camera z).  ``lod_bias`` < 0 picks a sharper mip level (the caller averages several
    sub-pixel samples)."""
    ok = face >= 0
    all_ok = bool(ok.all())
    if not all_ok:
        out = background(scene, dirs)
        if not ok.any():
            return out
        origins, dirs, t, face = origins[ok], dirs[ok], t[ok], face[ok]
    p = origins + t[:, None] * dirs
    ft = np.take(scene.shading_table, face, axis=0)
    u, v, n = ft[:, 0:3], ft[:, 3:6], ft[:, 6:9]
    s_m = np.einsum("nj,nj->n", p, u) - ft[:, 9]  # metres along the face's u and v
    v_m = np.einsum("nj,nj->n", p, v) - ft[:, 10]
    cos_view = np.abs(np.einsum("nj,nj->n", n, dirs))
    footprint = t * pixel_angle / np.sqrt(np.maximum(cos_view, 1e-6))
    atlas = scene.atlas
    top_level = np.take(atlas.n_levels, face) - 1
    lod = np.log2(np.maximum(footprint / np.take(atlas.texel_m, face), 1e-12)) + lod_bias
    lod = np.clip(lod, 0.0, top_level.astype(np.float64))
    l0 = np.floor(lod).astype(np.int64)
    l1 = np.minimum(l0 + 1, top_level)
    frac = (lod - l0)[:, None].astype(np.float32)
    albedo = _bilinear(atlas, face, l0, s_m, v_m)
    albedo += (_bilinear(atlas, face, l1, s_m, v_m) - albedo) * frac

    to_light = scene.light_position - p
    dist = np.sqrt(np.einsum("nj,nj->n", to_light, to_light))
    lambert = np.maximum(np.einsum("nj,nj->n", n, to_light) / np.maximum(dist, 1e-9), 0.0)
    light = scene.ambient + scene.light_gain * lambert / (1.0 + (dist / scene.light_falloff_m) ** 2)
    albedo *= light[:, None].astype(np.float32)
    np.clip(albedo, 0.0, 1.0, out=albedo)
    if all_ok:
        return albedo
    out[ok] = albedo
    return out


def background(scene: SynthScene, dirs: np.ndarray) -> np.ndarray:
    """Colour (N, 3) float32 of rays (N, 3) that hit nothing: black, or the scene's sky, a
    gradient from its horizon colour to its zenith colour with the ray's elevation (at
    infinity, so the same in every view)."""
    if scene.sky is None:
        return np.zeros((len(dirs), 3), np.float32)
    horizon, zenith = (np.asarray(c, dtype=np.float32) for c in scene.sky)
    up = dirs[:, 2] / np.linalg.norm(dirs, axis=1)
    w = np.sqrt(np.clip(up, 0.0, 1.0)).astype(np.float32)[:, None]
    return horizon + (zenith - horizon) * w


def _rays(intrinsics: Intrinsics, c2w: np.ndarray, offset=(0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """World rays (H*W, 3) through pixel centres shifted by ``offset`` (du, dv).  ``c2w`` is
    (4, 4), or (H, 4, 4) for one pose per image row (rolling shutter)."""
    H, W = intrinsics.height, intrinsics.width
    uv = pixel_grid(W, H) + np.asarray(offset, dtype=np.float64)
    c2w = np.asarray(c2w, dtype=np.float64)
    if c2w.shape == (4, 4):
        o, d = pixel_to_ray(uv, intrinsics.K, c2w)
    elif c2w.shape == (H, 4, 4):
        o, d = pixel_to_ray(uv, intrinsics.K, c2w[:, None])
    else:
        raise ValueError(f"c2w must be (4, 4) or ({H}, 4, 4), got {c2w.shape}")
    o = np.broadcast_to(o, d.shape)
    return o.reshape(-1, 3), d.reshape(-1, 3)


def render(scene: SynthScene, intrinsics: Intrinsics, c2w: np.ndarray, *,
           offsets=((0.0, 0.0),), with_rgb: bool = True, with_depth: bool = True,
           lod_bias: float | None = None) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Render colour and depth at camera-to-world pose ``c2w`` (4, 4), or (H, 4, 4) with one
    pose per image row (rolling shutter).

    Returns (rgb (H, W, 3) float32 in [0, 1], depth (H, W) float64 z-depth in metres, NaN
    where nothing is hit); either is None when not asked for.  Colour is the mean over the
    sub-pixel ``offsets`` (anti-aliasing samples, in pixels, each in (-0.5, 0.5)); depth is
    at the pixel centres.  ``lod_bias`` shifts the texture mip level (negative: sharper; by
    default -0.5 with 4 or more offsets, 0 otherwise).  Pinhole only: ``intrinsics.dist`` must be empty or all zero.
    """
    if intrinsics.dist and any(intrinsics.dist):
        raise ValueError("the synthetic renderer models an ideal pinhole (no distortion)")
    H, W = intrinsics.height, intrinsics.width
    offsets = [tuple(float(x) for x in off) for off in offsets]
    if not offsets:
        raise ValueError("render needs at least one sub-pixel offset")
    spread = max(abs(x) for off in offsets for x in off)
    windows = object_windows(scene, intrinsics, c2w, margin_px=1.5 + spread)
    cache = {}

    def traced(off):
        if off not in cache:
            rays = _rays(intrinsics, c2w, off)
            cache[off] = (rays, trace(scene, *rays, windows))
        return cache[off]

    depth = None
    if with_depth:
        t = traced((0.0, 0.0))[1][0]
        depth = np.where(np.isfinite(t), t, np.nan).reshape(H, W)
    rgb = None
    if with_rgb:
        pixel_angle = 1.0 / np.sqrt(intrinsics.fx * intrinsics.fy)
        if lod_bias is None:
            lod_bias = -0.5 if len(offsets) >= 4 else 0.0  # several samples average out aliasing
        acc = np.zeros((H * W, 3), np.float32)
        for off in offsets:
            rays, hit = traced(off)
            acc += shade(scene, *rays, *hit, pixel_angle, lod_bias)
            if off != (0.0, 0.0):
                cache.pop(off)
        rgb = (acc / len(offsets)).reshape(H, W, 3)
    return rgb, depth
