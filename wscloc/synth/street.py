"""The ``street`` scene: an outdoor walk at the scale of Cambridge Landmarks.

World frame: metres, z up, the street along x with its facade lines at y = +-width / 2, the
ground at z = 0.  Buildings are boxes: a continuous row on the left (y > 0), a row on the right
with an open square in it whose far side stands 40-70 m back, and a building closing each end
of the street some 40 m past its last facade, so that depths run from about 2 m (the nearest
facade) to about 100 m (the end of the street).  Facades carry floors of windows, shop fronts
made of photograph pieces and a tinted material under them; the ground is paved.

Rays that hit nothing see the sky (no depth).  Sunlight with shadows is baked into the
textures once: the sun is fixed and every box but the transients is static, so a surface point
keeps its colour in every view, as in the room.  Transients (pedestrians and carts) belong to
one walk each, are on stage for a stretch of its frames and move along the street
(``SynthScene.at_time``); they cast no shadow.

Each walk goes along the street on a lane of its own (lateral offset, camera height and
heading), so the test walk revisits the places the training walks saw from other positions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import WsclocError
from .renderer import _hit_box
from .scene import (
    PHOTOS, Box, Mover, SynthScene, _box_faces, _image, _material_texture, _paste_posters, _photo_pieces,
    _random_tint, _resize, _yaw_rotation, assemble_scene, register_layout, unseen_face,
)
from .trajectories import Trajectory, _noise_spline

SKY = ((0.78, 0.84, 0.90), (0.36, 0.55, 0.84))  # horizon, zenith
SUN_AMBIENT = 0.5  # light from the sky, on every surface
SUN_GAIN = 0.7  # direct sunlight on a surface facing the sun


@dataclass(frozen=True)
class StreetPreset:
    """Geometry and texture settings of the street.  Metres; frame times in frames."""

    length_m: tuple[float, float]  # length of the facade rows
    width_m: tuple[float, float]  # between the two facade lines
    texel_m: float  # street facades
    ground_texel_m: float  # the paving of the street
    far_texel_m: float  # the far buildings and the square
    pedestrians: int  # transients per walk
    carts: int
    transient_frames: float  # transients come and go within frame times 0 .. this
    walks: int  # walks the lanes and the transients are made for (later walks reuse them)


# The walks' lanes: lateral position as a fraction of the half width (negative: the right
# side), camera height, and the heading's mean turn to the left of the street's direction.
# The lanes lie 1.5-3 m apart and every walk looks ahead and somewhat right, at the right-hand
# facades (the first walk from a couple of metres), so that the walks see the same places
# from nearby: SfM can join them into one model and the test walk goes between them.
LANES = ((-0.6, 1.60, -16.0), (-0.15, 1.75, -12.0), (-0.38, 1.50, -14.0), (0.1, 1.65, -10.0))
WINDOW_GRID = 12  # each photograph gives 12 x 12 window views
LANE_CLEARANCE_M = 1.8  # transients and street furniture stay this far from a lane's centre


def _slab(x0, x1, y0, y1, top, name) -> Box:
    """A ground slab 1 m thick whose top is at ``top``."""
    return Box(np.array([(x0 + x1) / 2, (y0 + y1) / 2, top - 0.5]), np.eye(3),
               np.array([(x1 - x0) / 2, (y1 - y0) / 2, 0.5]), False, name)


def _building(x0, x1, y_front, depth, height, side, name) -> Box:
    """A building whose front face lies on y = ``y_front``, extending away from the street
    (``side`` = +1: towards +y)."""
    return Box(np.array([(x0 + x1) / 2, y_front + side * depth / 2, height / 2]), np.eye(3),
               np.array([(x1 - x0) / 2, depth / 2, height / 2]), False, name)


def _row(rng, x0, x1, y_line, side, heights, name) -> list[Box]:
    """Buildings side by side from x0 to x1 along the facade line, each set back a little."""
    out, x = [], x0
    while x < x1 - 1.0:
        w = min(rng.uniform(6.0, 14.0), x1 - x)
        if x1 - x - w < 4.0:  # no sliver at the end
            w = x1 - x
        front = y_line + side * rng.uniform(0.0, 0.8)
        out.append(_building(x, x + w, front, rng.uniform(9.0, 14.0), rng.uniform(*heights), side, name))
        x += w
    return out


def _street_geometry(rng, spec: StreetPreset):
    """(box, front face or -1 for none, texel size of the front) of every static box, then
    the street's half width and half length and the lanes' y."""
    L, W = rng.uniform(*spec.length_m), rng.uniform(*spec.width_m)
    hl, hw = L / 2, W / 2
    square = sorted(rng.uniform(-0.3, 0.3, 1) * hl + np.array([-0.2, 0.2]) * L)  # the square's x extent
    far_y = -hw - rng.uniform(40.0, 70.0)
    end_x = hl + rng.uniform(35.0, 45.0)
    boxes: list[tuple[Box, int, float]] = []  # (box, front face, texel of the front)
    boxes += [(b, 2, spec.texel_m) for b in _row(rng, -hl, hl, hw, 1.0, (7.0, 18.0), "facade")]
    for x0, x1 in ((-hl, square[0]), (square[1], hl)):
        boxes += [(b, 3, spec.texel_m) for b in _row(rng, x0, x1, -hw, -1.0, (7.0, 18.0), "facade")]
    boxes += [(b, 3, spec.far_texel_m) for b in _row(rng, square[0] - 10, square[1] + 10, far_y, -1.0,
                                                      (14.0, 26.0), "far facade")]
    for side in (-1.0, 1.0):  # the buildings closing the two ends of the street
        box = Box(np.array([side * (end_x + 6.0), 0.0, 10.0]), np.eye(3), np.array([6.0, hw + 20.0, 10.0]),
                  False, "end building")
        boxes.append((box, 0 if side > 0 else 1, spec.far_texel_m))
    ground = [
        (_slab(-end_x, end_x, -hw - 1.0, hw + 1.0, 0.0, "street"), 5, spec.ground_texel_m),
        (_slab(square[0], square[1], far_y, -hw - 1.0, 0.0, "square"), 5, 2 * spec.ground_texel_m),
        (_slab(-200.0, 200.0, -200.0, 200.0, -0.02, "land"), 5, 5 * spec.far_texel_m),
    ]
    lanes = [hw * lane[0] for lane in LANES]
    furniture = []
    for _ in range(int(rng.integers(6, 10))):  # kiosks, benches and planters along the sidewalks
        for _attempt in range(50):
            size = rng.uniform([0.5, 0.4, 0.45], [2.4, 1.4, 2.6])
            x = rng.uniform(-hl + 2, hl - 2)
            y = rng.choice([-1.0, 1.0]) * (hw - size[1] / 2 - rng.uniform(0.6, 1.6))
            if all(abs(y - lane) > LANE_CLEARANCE_M + size[1] / 2 for lane in lanes):
                furniture.append((Box(np.array([x, y, size[2] / 2]), _yaw_rotation(rng.uniform(-0.2, 0.2)),
                                      size / 2, False, "street furniture"), -1, spec.texel_m))
                break
    return ground + boxes + furniture, hw, hl, lanes


def _movers(rng, spec: StreetPreset, first_box: int, hw: float, hl: float, lanes: list[float]):
    """Transient boxes (where they enter) and their tracks, ``spec.walks`` sets of them."""
    boxes, movers = [], []
    for walk in range(spec.walks):
        lane = lanes[walk % len(lanes)]
        for k in range(spec.pedestrians + spec.carts):
            cart = k >= spec.pedestrians
            lo, hi = ([1.6, 1.0, 1.2], [2.4, 1.4, 1.7]) if cart else ([0.35, 0.3, 1.55], [0.6, 0.45, 1.9])
            size = rng.uniform(lo, hi)
            for _attempt in range(100):
                y = rng.uniform(-hw + 0.5 + size[1] / 2, hw - 0.5 - size[1] / 2)
                if abs(y - lane) > LANE_CLEARANCE_M + size[1] / 2:
                    break
            speed = rng.uniform(0.03, 0.07) if cart else rng.uniform(0.08, 0.15)
            duration = rng.uniform(0.3, 0.6) * spec.transient_frames
            start = rng.uniform(-0.2 * spec.transient_frames, spec.transient_frames - 0.5 * duration)
            x = rng.uniform(-0.8 * hl, 0.8 * hl)
            boxes.append(Box(np.array([x, y, size[2] / 2]), np.eye(3), size / 2, False,
                             "cart" if cart else "pedestrian"))
            movers.append(Mover(first_box + len(movers), walk, float(start), float(start + duration),
                                np.array([rng.choice([-1.0, 1.0]) * speed, 0.0])))
    return boxes, tuple(movers)


def _facade_texture(rng, width_m: float, height_m: float, texel_m: float, pieces, views, shops: bool):
    """A facade: a material, floors of windows (showing cells consumed from ``views``) and,
    with ``shops``, shop fronts and signs of photograph pieces (consumed from ``pieces``).
    Row 0 is the top of the facade."""
    w, h = max(2, int(np.ceil(width_m / texel_m))), max(2, int(np.ceil(height_m / texel_m)))
    tex, material = _material_texture(rng, w, h, texel_m)
    px = lambda m: int(round(m / texel_m))  # noqa: E731
    ground_floor = rng.uniform(3.6, 4.5)
    floor = rng.uniform(2.8, 3.4)
    spacing = rng.uniform(2.4, 3.6)
    win_w, win_h = rng.uniform(0.9, 1.5), rng.uniform(1.3, 1.8)
    frame_colour = _random_tint(rng, (0.0, 0.2)) * rng.uniform(0.6, 1.0)
    z = ground_floor
    while z + win_h + 1.2 < height_m:
        top = h - px(z + 0.9 + win_h)
        for x in np.arange(rng.uniform(0.4, 1.0) * spacing, width_m - win_w, spacing):
            y0, x0 = max(top, 0), px(x)
            y1, x1 = y0 + px(win_h), x0 + px(win_w)
            tex[y0:y1, x0:x1] = frame_colour
            b = max(1, px(0.07))
            gh, gw = tex[y0 + b:y1 - b, x0 + b:x1 - b].shape[:2]
            if gh < 2 or gw < 2:
                continue
            # Behind the glass, a dimmed piece of a photograph: every window differs from the
            # next, as the rooms behind real windows do.  Plain glass once the pieces run out.
            inside = np.full((gh, gw, 3), rng.uniform(0.1, 0.5), np.float32)
            if views:
                inside = _resize(views.pop(), gw, gh)
                inside = inside[..., None] * _random_tint(rng, (0.0, 0.3)) if inside.ndim == 2 else inside
            dim = rng.uniform(0.25, 0.6) * np.array([0.85, 0.92, 1.0])
            tex[y0 + b:y1 - b, x0 + b:x1 - b] = inside * dim + rng.uniform(0.0, 0.12)
            if rng.uniform() < 0.5:  # a curtain drawn part way down
                drop = int(rng.uniform(0.15, 0.6) * (y1 - y0 - 2 * b))
                tex[y0 + b:y0 + b + drop, x0 + b:x1 - b] = _random_tint(rng, (0.1, 0.5)) * rng.uniform(0.5, 0.9)
        z += floor
    used = []
    if shops:
        band = tex[h - px(ground_floor - 0.3):h - px(0.3)]  # a view: the posters land in ``tex``
        used = _paste_posters(rng, band, texel_m, int(np.ceil(width_m / 3.0)), pieces, (1.4, 3.5))
        upper = tex[:h - px(ground_floor)]  # signs and hoardings between the windows
        used += _paste_posters(rng, upper, texel_m, int(np.ceil(width_m / 6.0)), pieces, (0.8, 2.0))
    return tex, [material] + used


def _window_views(rng) -> list[np.ndarray]:
    """Every photograph cut into a fine grid of cells, shuffled, to be consumed from the end:
    each window shows a cell no other window shows, so no two windows look alike to SIFT."""
    cells = []
    for name, _rows, _cols in PHOTOS:
        img = _image(name)
        h, w = img.shape[:2]
        n = WINDOW_GRID
        cells += [img[r * h // n:(r + 1) * h // n, c * w // n:(c + 1) * w // n] for r in range(n) for c in range(n)]
    return [cells[i] for i in rng.permutation(len(cells))]


def _sun_direction(rng) -> np.ndarray:
    elevation = np.radians(rng.uniform(35.0, 50.0))
    azimuth = rng.uniform(0.3, 1.2) * rng.choice([-1.0, 1.0]) + np.pi / 2  # across the street
    return np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])


def sunlit(boxes: list[Box], points: np.ndarray, sun: np.ndarray) -> np.ndarray:
    """(N,) bool: points (N, 3) from which a ray towards the sun leaves every box unhit.  The
    rays are parallel, so each box is traced only against the points whose projection along
    the sun falls in its own projection's bounding rectangle."""
    a = np.cross(sun, [0.0, 0.0, 1.0]) if abs(sun[2]) < 0.99 else np.array([1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(sun, a)
    pa, pb = points @ a, points @ b
    lit = np.ones(len(points), bool)
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    for box in boxes:
        corners = box.centre + (signs * box.half) @ box.rotation.T
        ca, cb = corners @ a, corners @ b
        idx = np.flatnonzero(lit & (pa >= ca.min()) & (pa <= ca.max()) & (pb >= cb.min()) & (pb <= cb.max()))
        if len(idx):
            t, _ = _hit_box(box, points[idx], np.broadcast_to(sun, (len(idx), 3)).copy())
            lit[idx[np.isfinite(t)]] = False
    return lit


def _bake_sunlight(tex: np.ndarray, face, texel: float, casters: list[Box] | None, sun: np.ndarray) -> np.ndarray:
    """The texture of ``face`` (origin, u, v, size, normal) under sky light and the sun, in
    shadow where a box of ``casters`` stands between a texel and the sun (None: no shadows)."""
    origin, u, v, _size, normal = face
    h, w = tex.shape[:2]
    lambert = max(float(normal @ sun), 0.0)
    if lambert == 0.0 or casters is None:
        return np.clip(tex * (SUN_AMBIENT + SUN_GAIN * lambert), 0, 1).astype(np.float32)
    s, t = np.meshgrid((np.arange(w) + 0.5) * texel, (np.arange(h) + 0.5) * texel)
    pts = origin + s.reshape(-1, 1) * u + t.reshape(-1, 1) * v + 0.01 * normal
    lit = sunlit(casters, pts, sun).reshape(h, w, 1)
    return np.clip(tex * (SUN_AMBIENT + SUN_GAIN * lambert * lit), 0, 1).astype(np.float32)


def make_street(name: str, seed: int, spec: dict, textures: bool = True) -> SynthScene:
    """The street of scene preset ``name`` for ``seed`` (see the module doc)."""
    spec = StreetPreset(**spec)
    rng = np.random.default_rng([int(seed), 0x57EE7])
    static, hw, hl, lanes = _street_geometry(rng, spec)
    mover_boxes, movers = _movers(rng, spec, len(static), hw, hl, lanes)
    boxes = [b for b, _f, _t in static] + mover_boxes
    sun = _sun_direction(rng)
    pieces = _photo_pieces(rng) if textures else []
    views = _window_views(rng) if textures else []
    images, texel, usage = [], [], {}
    for b, box in enumerate(boxes):
        front, front_texel = (static[b][1], static[b][2]) if b < len(static) else (-1, spec.texel_m)
        mover = b >= len(static)
        for f, face in enumerate(_box_faces(box)):
            size = face[3]
            # Faces nobody sees: a box's bottom, the backs and roofs of the buildings, the sides
            # of the ground slabs.  A building's sides show where its neighbour is lower.
            building = box.name.endswith("facade") or box.name == "end building"
            hidden = f == 4 or (building and f != front and (f >= 4 or f // 2 == front // 2)) \
                or (front == 5 and f != 5)
            if not textures or hidden:
                tex, coarse = unseen_face(size)
                images.append(tex)
                texel.append(coarse)
                continue
            face_texel = front_texel if f == front or not building else 2 * front_texel
            if building:
                tex, used = _facade_texture(rng, size[0], size[1], face_texel, pieces, views,
                                            shops=f == front and front_texel == spec.texel_m)
            else:
                tex, material = _material_texture(rng, max(2, int(np.ceil(size[0] / face_texel))),
                                                  max(2, int(np.ceil(size[1] / face_texel))), face_texel)
                used = [material] + (_paste_posters(rng, tex, face_texel, 1, pieces, (0.3, 0.8 * min(size)))
                                     if min(size) > 0.4 and front != 5 else [])
            images.append(_bake_sunlight(tex, face, face_texel, None if mover else boxes[:len(static)], sun))
            texel.append(face_texel)
            usage[f"{box.name}#{b}.face{f}"] = used
    return assemble_scene(
        name, seed, boxes, images, texel, light_position=sun * 1e6, ambient=1.0,
        light_gain=0.0, layout="street", enclosed=False, sky=SKY, movers=movers,
        absent=frozenset(m.box for m in movers),
        info={"street_length_m": round(2 * hl, 3), "street_width_m": round(2 * hw, 3),
              "sun_direction": [round(float(x), 6) for x in sun], "lanes_y_m": [round(y, 3) for y in lanes],
              "textures": usage, "mover_sequences": spec.walks},
    )


register_layout("street", make_street)


def make_walks(scene: SynthScene, cfg) -> list[Trajectory]:
    """One walk per sequence of ``cfg`` (a SynthConfig) along the street, each on its lane
    (walk k on lane k, cycling), at about ``cfg.step_m`` per frame: a walking pace."""
    from scipy.interpolate import CubicSpline

    rng = np.random.default_rng([cfg.seed, 0x3A1C])
    hw = scene.info["street_width_m"] / 2
    span = cfg.step_m * (cfg.frames - 1)
    if span > scene.info["street_length_m"] + 20.0:
        raise WsclocError(f"a walk of {cfg.frames} frames at {cfg.step_m} m per frame ({span:.0f} m) is longer "
                          f"than the {scene.info['street_length_m']:.0f} m street (use fewer frames or a smaller step)")
    static = [b for i, b in enumerate(scene.boxes) if i not in {m.box for m in scene.movers}]
    walks = []
    for s in range(cfg.sequences):
        y_frac, height, turn = LANES[s % len(LANES)]
        for _try in range(100):
            every = 8.0
            knots = np.arange(-2 * every, cfg.frames - 1 + 2 * every + 1e-9, every)
            x0 = -span / 2 + rng.uniform(-2.0, 2.0)
            steps = cfg.step_m * every * rng.uniform(0.8, 1.2, len(knots))
            xs = x0 + np.concatenate([[0.0], np.cumsum(steps[:-1])]) - steps[:2].sum()
            ys = hw * y_frac + np.clip(rng.normal(0, 0.2, len(knots)).cumsum() * 0.5, -0.4, 0.4)
            zs = height + rng.normal(0, 0.03, len(knots))
            position = CubicSpline(knots, np.stack([xs, ys, zs], 1))
            yaw = np.radians(turn + _noise_spline(rng, 0, cfg.frames - 1, 24.0, 12.0, 1)(knots))
            pitch = np.radians(rng.uniform(2.0, 8.0, len(knots)))  # a little upwards: the facades rise
            ahead = np.stack([np.cos(yaw), np.sin(yaw), np.tan(pitch)], 1) * 15.0
            target = CubicSpline(knots, np.stack([xs, ys, zs], 1) + ahead)
            traj = Trajectory(cfg.frames, position, target, CubicSpline(knots, np.ones(len(knots))),
                              _noise_spline(rng, 0, cfg.frames - 1, 24.0, np.radians(1.5), 1),
                              _noise_spline(rng, 0, cfg.frames - 1, 1.5, np.radians(0.3), 3),
                              _noise_spline(rng, 0, cfg.frames - 1, 1.5, 0.01, 3))
            centres = traj.centre_at(np.linspace(-1.0, cfg.frames, 8 * (cfg.frames + 2)))
            if not any(np.any(b.contains(centres, 0.5)) for b in static):
                walks.append(traj)
                break
        else:
            raise WsclocError(f"could not fit walk {s + 1} into the street after 100 tries")
    return walks
