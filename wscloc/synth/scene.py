"""The synthetic scene: a textured box room with textured boxes inside it.

World frame: metres, z up, the floor at z = 0, the room centred on x = y = 0.  Every surface
is a rectangle (a face of the room or of a box) with its own texture image made at the face's
physical size: a tinted material (brick, grass, gravel, ...) under a slowly varying colour
field, with pieces of real photographs pasted on as posters.  Photograph pieces are used at
most once in a scene, so no two walls look alike and SfM has nothing to confuse.  All images
ship with scikit-image (no download).

Shading is view independent (ambient plus one point light near the ceiling, no shadows), so a
surface point has the same colour in every view: exact photo-consistency for tests.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np
import skimage.data
from PIL import Image

from .. import presets
from ..errors import WsclocError

# Grey images used as surface materials (tinted and tiled at a physical scale).
MATERIALS = ("brick", "grass", "gravel")
# Images cut into pieces and pasted as posters; (name, grid rows, grid cols).
# Smooth images (retina, moon, clock, cell, colorwheel) are left out: too little texture.
PHOTOS = (
    ("astronaut", 4, 4), ("coffee", 4, 5), ("chelsea", 3, 4), ("rocket", 3, 5),
    ("hubble_deep_field", 5, 5), ("immunohistochemistry", 4, 4), ("camera", 4, 4),
    ("page", 1, 3), ("text", 1, 3), ("coins", 2, 3), ("motorcycle_left", 4, 5),
)
MIN_PIECE_DETAIL = 0.035  # mean absolute gradient of a piece resampled to 96 px


@dataclass(frozen=True)
class ScenePreset:
    """Geometry and texture settings of a scene preset."""

    room_size: tuple[tuple[float, float], ...]  # (lo, hi) for each of x, y, z extents in metres
    n_central: int  # boxes in the middle of the room (a table, a pillar, ...)
    n_peripheral: int  # boxes along the walls (cabinets, shelves)
    texel_m: float  # texture resolution at level 0
    posters_per_wall: tuple[int, int]



@dataclass
class Box:
    """An oriented box: ``centre`` (3,), ``rotation`` (3, 3) whose columns are the box axes in
    world coordinates, ``half`` (3,) half extents along those axes.  ``inside`` marks the room
    (seen from within)."""

    centre: np.ndarray
    rotation: np.ndarray
    half: np.ndarray
    inside: bool = False
    name: str = ""

    def contains(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """(N,) bool: points (N, 3) inside the box grown by ``margin`` on every side."""
        local = (np.asarray(points, dtype=np.float64) - self.centre) @ self.rotation
        return np.all(np.abs(local) <= self.half + margin, axis=-1)

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "centre": [round(float(x), 6) for x in self.centre],
            "size": [round(float(2 * x), 6) for x in self.half],
            "yaw_deg": round(float(np.degrees(np.arctan2(self.rotation[1, 0], self.rotation[0, 0]))), 4),
        }


@dataclass(frozen=True)
class Mover:
    """A transient: box ``box`` of the scene, seen only by sequence ``sequence`` between frame
    times ``start`` and ``end``, moving from where it was built at ``velocity`` (2,) metres
    per frame along the ground."""

    box: int
    sequence: int
    start: float
    end: float
    velocity: np.ndarray

    def to_dict(self, box: Box) -> dict:
        return {**box.to_dict(), "sequence": self.sequence, "frames": [round(self.start, 3), round(self.end, 3)],
                "velocity_m_per_frame": [round(float(x), 6) for x in self.velocity]}


@dataclass
class TextureAtlas:
    """All face textures and their mip levels packed into one array for vectorised lookup.

    texels: (M, 3) float32 RGB in [0, 1]; offset, width, height: (F, L) int64 per face and
    level (levels past a face's coarsest repeat it); n_levels: (F,); texel_m: (F,) texel size
    of level 0 in metres.
    """

    texels: np.ndarray
    offset: np.ndarray
    width: np.ndarray
    height: np.ndarray
    n_levels: np.ndarray
    texel_m: np.ndarray


@dataclass
class SynthScene:
    """Everything the renderer needs.  Faces are numbered box by box, 6 per box, face
    ``6 b + 2 axis + (1 if on the + side)``.  Per face: ``face_origin`` (F, 3) corner,
    ``face_u`` / ``face_v`` (F, 3) unit texture axes (v points "down" on walls), ``face_size``
    (F, 2) metres along u and v, ``face_normal`` (F, 3) the side that is seen."""

    preset: str
    seed: int
    boxes: list[Box]  # boxes[0] is the room
    face_origin: np.ndarray
    face_u: np.ndarray
    face_v: np.ndarray
    face_size: np.ndarray
    face_normal: np.ndarray
    atlas: TextureAtlas
    light_position: np.ndarray
    ambient: float = 0.6
    light_gain: float = 1.0
    light_falloff_m: float = 3.5
    # Where cameras may go: an elliptic annulus around the room centre, as fractions of the
    # room's half extents, and a height band.
    camera_ring: tuple[float, float] = (0.44, 0.70)
    camera_height: tuple[float, float] = (1.05, 1.65)
    look_region: float = 0.3  # look-at targets within this fraction of the half extents
    info: dict = field(default_factory=dict)
    layout: str = "room"  # which scene builder made it: room, street or object
    # False: boxes[0] is an ordinary box and rays that miss every box see the sky.
    enclosed: bool = True
    sky: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None  # (horizon, zenith) RGB
    movers: tuple[Mover, ...] = ()  # transient boxes, placed per frame by ``at_time``
    absent: frozenset[int] = frozenset()  # box indices neither traced nor seen (transients off stage)

    @cached_property
    def shading_table(self) -> np.ndarray:
        """(F, 11) per-face constants for shading: u (3), v (3), normal (3), origin . u, origin . v."""
        return np.concatenate([
            self.face_u, self.face_v, self.face_normal,
            np.einsum("fj,fj->f", self.face_origin, self.face_u)[:, None],
            np.einsum("fj,fj->f", self.face_origin, self.face_v)[:, None],
        ], 1)

    @property
    def room(self) -> Box:
        if not self.enclosed:
            raise WsclocError(f"the {self.layout!r} scene is open: it has no room")
        return self.boxes[0]

    @property
    def object_indices(self) -> list[int]:
        """Indices into ``boxes`` of the boxes seen from outside that are on stage now."""
        return [b for b in range(1 if self.enclosed else 0, len(self.boxes)) if b not in self.absent]

    @property
    def objects(self) -> list[Box]:
        return [self.boxes[b] for b in self.object_indices]

    def at_time(self, sequence: int, time: float) -> "SynthScene":
        """The scene as sequence ``sequence`` (0-based) sees it at frame time ``time``: each
        transient of that sequence on stage at its place along its straight track, every other
        transient absent.  A scene without transients is returned as it is."""
        if not self.movers:
            return self
        boxes = list(self.boxes)
        origin = self.face_origin.copy()
        absent = set()
        for m in self.movers:
            on = m.sequence == sequence % self.info["mover_sequences"] and m.start <= time <= m.end
            if not on:
                absent.add(m.box)
                continue
            shift = np.array([*(m.velocity * (time - m.start)), 0.0])
            box = self.boxes[m.box]
            boxes[m.box] = Box(box.centre + shift, box.rotation, box.half, box.inside, box.name)
            origin[6 * m.box:6 * m.box + 6] += shift
        return replace(self, boxes=boxes, face_origin=origin, absent=frozenset(absent))

    def is_free(self, points: np.ndarray, margin: float = 0.3) -> np.ndarray:
        """(N,) bool: points (N, 3) at least ``margin`` metres inside the room (if there is
        one) and away from every box on stage."""
        pts = np.atleast_2d(np.asarray(points, dtype=np.float64))
        if self.enclosed:
            room = self.room
            free = np.all(np.abs((pts - room.centre) @ room.rotation) <= room.half - margin, axis=-1)
        else:
            free = np.ones(len(pts), bool)
        for box in self.objects:
            free &= ~box.contains(pts, margin)
        return free

    def to_dict(self) -> dict:
        if self.layout == "room":
            return {
                "room_size": [round(float(2 * x), 6) for x in self.room.half],
                "objects": [b.to_dict() for b in self.objects],
                "light_position": [round(float(x), 6) for x in self.light_position],
                "textures": self.info.get("textures", {}),
            }
        static = [b for i, b in enumerate(self.boxes) if i not in {m.box for m in self.movers}]
        return {
            "layout": self.layout,
            "boxes": [b.to_dict() for b in static],
            "transients": [m.to_dict(self.boxes[m.box]) for m in self.movers],
            **{k: v for k, v in self.info.items() if k != "mover_sequences"},
        }


# ----------------------------------------------------------------------------- images


def _load_skimage(name: str) -> np.ndarray:
    """An image shipped with scikit-image as float32 in [0, 1], (H, W) or (H, W, 3)."""

    try:
        img = skimage.data.stereo_motorcycle()[0] if name == "motorcycle_left" else getattr(skimage.data, name)()
    except Exception as e:  # a data file missing from this scikit-image installation
        raise WsclocError(
            f"scikit-image image {name!r} cannot be loaded offline ({type(e).__name__}: {e}); "
            "the synthetic scene needs the images that ship with scikit-image"
        ) from None
    img = np.asarray(img)
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[..., :3]
    if img.dtype == np.uint8:
        return img.astype(np.float32) / 255.0
    img = img.astype(np.float32)
    return (img - img.min()) / max(float(img.max() - img.min()), 1e-6)


_IMAGE_CACHE: dict[str, np.ndarray] = {}


def _image(name: str) -> np.ndarray:
    if name not in _IMAGE_CACHE:
        _IMAGE_CACHE[name] = _load_skimage(name)
    return _IMAGE_CACHE[name]


def _resize(img: np.ndarray, width: int, height: int) -> np.ndarray:
    """Resample a float image (H, W[, 3]) to (height, width) with a Lanczos filter."""

    width, height = max(int(width), 1), max(int(height), 1)
    chans = img[..., None] if img.ndim == 2 else img
    out = [
        np.asarray(Image.fromarray(np.ascontiguousarray(chans[..., c]), mode="F").resize(
            (width, height), Image.Resampling.LANCZOS))
        for c in range(chans.shape[2])
    ]
    res = np.stack(out, -1).astype(np.float32)
    return res[..., 0] if img.ndim == 2 else res


def _smooth_field(rng: np.random.Generator, height: int, width: int, cells: int, amplitude: float) -> np.ndarray:
    """(height, width) smooth random field around 1 (a bicubic upsampling of a coarse grid)."""

    gh = max(2, int(round(cells * height / max(height, width))) + 1)
    gw = max(2, int(round(cells * width / max(height, width))) + 1)
    coarse = rng.uniform(-amplitude, amplitude, size=(gh, gw)).astype(np.float32)
    up = Image.fromarray(coarse, mode="F").resize((width, height), Image.Resampling.BICUBIC)
    return 1.0 + np.asarray(up, dtype=np.float32)


def _random_tint(rng: np.random.Generator, saturation: tuple[float, float] = (0.15, 0.55)) -> np.ndarray:
    h = rng.uniform(0, 1)
    s = rng.uniform(*saturation)
    v = rng.uniform(0.7, 1.0)
    return np.array(colorsys.hsv_to_rgb(h, s, v), dtype=np.float32)


def _detail(img: np.ndarray) -> float:
    """Mean absolute gradient of an image resampled to 96 pixels wide (texture at poster scale)."""
    g = img.mean(-1) if img.ndim == 3 else img
    g = _resize(g, 96, max(2, round(96 * g.shape[0] / g.shape[1])))
    return float(np.abs(np.diff(g, axis=0)).mean() + np.abs(np.diff(g, axis=1)).mean())


def _photo_pieces(rng: np.random.Generator) -> list[tuple[str, np.ndarray]]:
    """Every photograph cut into a grid of pieces, shuffled, to be consumed from the end;
    each piece is used once."""
    pieces = []
    for name, rows, cols in PHOTOS:
        img = _image(name)
        h, w = img.shape[:2]
        for r in range(rows):
            for c in range(cols):
                piece = img[r * h // rows:(r + 1) * h // rows, c * w // cols:(c + 1) * w // cols]
                if _detail(piece) > MIN_PIECE_DETAIL:  # skip smooth pieces (sky, blank paper)
                    pieces.append((f"{name}[{r},{c}]", piece))
    originals = [pieces[i] for i in rng.permutation(len(pieces))]
    # Mirrored copies, used only once the originals run out: SIFT does not match a mirror
    # image to its original, so they add texture without adding look-alikes.
    mirrored = [(f"{n}(mirrored)", p[:, ::-1]) for n, p in (pieces[i] for i in rng.permutation(len(pieces)))]
    return mirrored + originals  # consumed from the end


def _material_texture(rng: np.random.Generator, width: int, height: int, texel_m: float) -> tuple[np.ndarray, str]:
    """(height, width, 3) tinted, mirror-tiled material under a smooth colour field."""
    name = MATERIALS[int(rng.integers(len(MATERIALS)))]
    base = _image(name)
    if base.ndim == 3:
        base = base.mean(-1)
    tile_m = rng.uniform(0.35, 0.9)  # physical size of one material image
    tw = max(4, int(round(tile_m / texel_m)))
    th = max(4, int(round(tw * base.shape[0] / base.shape[1])))
    tile = _resize(base, tw, th)
    if rng.uniform() < 0.5:
        tile = tile.T.copy()
    # Mirror tiling avoids seams; the colour field below breaks the exact repetition.
    reps_y = -(-height // tile.shape[0]) + 1
    reps_x = -(-width // tile.shape[1]) + 1
    row = np.concatenate([tile if i % 2 == 0 else tile[:, ::-1] for i in range(reps_x)], 1)
    full = np.concatenate([row if i % 2 == 0 else row[::-1] for i in range(reps_y)], 0)
    oy = int(rng.integers(full.shape[0] - height + 1))
    ox = int(rng.integers(full.shape[1] - width + 1))
    gray = full[oy:oy + height, ox:ox + width]
    contrast = rng.uniform(0.7, 1.0)
    gray = (1 - contrast) + contrast * gray
    tint = _random_tint(rng)
    colour = _smooth_field(rng, height, width, 6, 0.18)[..., None] * np.stack(
        [_smooth_field(rng, height, width, 3, 0.08) for _ in range(3)], -1
    )
    return np.clip(gray[..., None] * tint * colour, 0, 1), name


def _paste_posters(
    rng: np.random.Generator, tex: np.ndarray, texel_m: float, count: int,
    pieces: list[tuple[str, np.ndarray]], size_m: tuple[float, float],
) -> list[str]:
    """Paste up to ``count`` photo pieces (consumed from ``pieces``) onto ``tex`` in place,
    without overlap, each with a thin dark frame.  Returns the names used."""
    h, w = tex.shape[:2]
    taken: list[tuple[int, int, int, int]] = []
    used = []
    for _ in range(count):
        if not pieces:
            break
        name, piece = pieces[-1]
        ph0, pw0 = piece.shape[:2]
        for _attempt in range(20):
            width_m = rng.uniform(*size_m)
            pw = int(round(width_m / texel_m))
            ph = int(round(pw * ph0 / pw0))
            if ph > 0.9 * h:  # too tall for the face: shrink to fit
                ph = int(0.9 * h)
                pw = int(round(ph * pw0 / ph0))
            if pw < 6 or ph < 6 or pw > 0.9 * w:
                continue
            y0 = int(rng.integers(0, h - ph + 1))
            x0 = int(rng.integers(0, w - pw + 1))
            box = (y0, x0, y0 + ph, x0 + pw)
            if any(not (box[2] <= t[0] or t[2] <= box[0] or box[3] <= t[1] or t[3] <= box[1]) for t in taken):
                continue
            img = _resize(piece, pw, ph)
            if img.ndim == 2:
                img = img[..., None] * _random_tint(rng, (0.0, 0.3))
            frame = max(1, int(round(0.012 / texel_m)))
            tex[y0:y0 + ph, x0:x0 + pw] = rng.uniform(0.03, 0.15)
            tex[y0 + frame:y0 + ph - frame, x0 + frame:x0 + pw - frame] = img[frame:ph - frame, frame:pw - frame]
            taken.append((box[0] - frame, box[1] - frame, box[2] + frame, box[3] + frame))
            pieces.pop()
            used.append(name)
            break
    return used


def _mip_levels(tex: np.ndarray) -> list[np.ndarray]:
    """Mip pyramid by 2x2 averaging (odd sizes padded by edge replication), down to 1 texel."""
    levels = [tex]
    while max(levels[-1].shape[:2]) > 1:
        t = levels[-1]
        if t.shape[0] % 2:
            t = np.concatenate([t, t[-1:]], 0)
        if t.shape[1] % 2:
            t = np.concatenate([t, t[:, -1:]], 1)
        levels.append(0.25 * (t[0::2, 0::2] + t[1::2, 0::2] + t[0::2, 1::2] + t[1::2, 1::2]))
    return levels


def _build_atlas(textures: list[np.ndarray], texel_m: list[float]) -> TextureAtlas:
    pyramids = [_mip_levels(t.astype(np.float32)) for t in textures]
    n_levels = np.array([len(p) for p in pyramids], dtype=np.int64)
    L = int(n_levels.max())
    F = len(pyramids)
    offset = np.zeros((F, L), np.int64)
    width = np.zeros((F, L), np.int64)
    height = np.zeros((F, L), np.int64)
    chunks = []
    pos = 0
    for f, pyr in enumerate(pyramids):
        for lvl in range(L):
            t = pyr[min(lvl, len(pyr) - 1)]
            if lvl < len(pyr):
                offset[f, lvl] = pos
                chunks.append(t.reshape(-1, 3))
                pos += t.shape[0] * t.shape[1]
            else:
                offset[f, lvl] = offset[f, len(pyr) - 1]
            height[f, lvl], width[f, lvl] = t.shape[:2]
    return TextureAtlas(
        np.concatenate(chunks, 0), offset, width, height, n_levels, np.asarray(texel_m, dtype=np.float64)
    )


# ----------------------------------------------------------------------------- geometry


def _yaw_rotation(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _box_faces(box: Box) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """The 6 faces of a box as (origin, u, v, size, normal), in face-number order.  The
    normal is the seen side (inward for the room); u x v = -normal so that a texture reads
    left-to-right, top-to-bottom when the face is seen from the front."""
    faces = []
    up = box.rotation[:, 2]
    for axis in range(3):
        for side in (-1.0, 1.0):
            a = box.rotation[:, axis]
            normal = side * a * (-1.0 if box.inside else 1.0)
            centre = box.centre + side * box.half[axis] * a
            if axis < 2:  # side face: v points down
                v_axis = -up
                v_len = 2 * box.half[2]
                other = 1 - axis
            else:  # floor / ceiling / top / bottom: v along the box's y axis
                v_axis = box.rotation[:, 1]
                v_len = 2 * box.half[1]
                other = 0
            u_axis = np.cross(normal, v_axis)
            u_len = 2 * box.half[other]
            origin = centre - 0.5 * u_len * u_axis - 0.5 * v_len * v_axis
            faces.append((origin, u_axis, v_axis, np.array([u_len, v_len]), normal))
    return faces


def _ring_points(room_half: np.ndarray, band: tuple[float, float]) -> np.ndarray:
    """(N, 2) points of the elliptic band where camera paths run (fractions of half extents)."""
    ang = np.linspace(0, 2 * np.pi, 96, endpoint=False)
    rad = np.linspace(band[0], band[1], 4)
    a, r = np.meshgrid(ang, rad)
    return np.stack([r * np.cos(a) * room_half[0], r * np.sin(a) * room_half[1]], -1).reshape(-1, 2)


def _place_boxes(rng: np.random.Generator, spec: ScenePreset, room_half: np.ndarray, ring_core: tuple[float, float]) -> list[Box]:
    """Central boxes inside the camera ring, peripheral ones along the walls, some stacked.
    No box (grown by a margin) covers the core of the camera ring."""
    boxes: list[Box] = []
    footprints: list[tuple[np.ndarray, float]] = []  # (xy centre, bounding radius)
    ring = _ring_points(room_half, ring_core)
    scale = min(1.0, float(room_half[:2].min()) / 2.1)  # smaller rooms get smaller furniture

    def fits(xy: np.ndarray, size, yaw: float) -> bool:
        radius = 0.5 * float(np.hypot(size[0], size[1]))
        if not all(np.linalg.norm(xy - c) > radius + r + 0.05 for c, r in footprints):
            return False
        local = (ring - xy) @ _yaw_rotation(yaw)[:2, :2]
        return not np.any(np.all(np.abs(local) <= np.asarray(size[:2]) / 2 + 0.25, axis=-1))

    def add(centre_xy, size, yaw, z0, name) -> Box:
        half = np.asarray(size, dtype=np.float64) / 2
        box = Box(np.array([centre_xy[0], centre_xy[1], z0 + half[2]]), _yaw_rotation(yaw), half, False, name)
        boxes.append(box)
        return box

    def stack_on(base: Box, name: str) -> None:
        top = base.centre[2] + base.half[2]
        sx = rng.uniform(0.3, 0.6) * 2 * base.half[0]
        sy = rng.uniform(0.3, 0.6) * 2 * base.half[1]
        sz = rng.uniform(0.15, 0.45) * scale
        local = rng.uniform(-1, 1, 2) * (base.half[:2] - [sx / 2, sy / 2]) * 0.8
        xy = base.centre[:2] + base.rotation[:2, :2] @ local
        yaw = np.arctan2(base.rotation[1, 0], base.rotation[0, 0]) + rng.uniform(-0.4, 0.4)
        add(xy, (sx, sy, sz), yaw, top, name)

    central_kinds = ["table", "pillar", "crate", "crate"]
    for i in range(spec.n_central):
        kind = central_kinds[i % len(central_kinds)]
        for _attempt in range(300):
            if kind == "table":
                size = (rng.uniform(0.8, 1.1) * scale, rng.uniform(0.55, 0.8) * scale, rng.uniform(0.55, 0.8))
            elif kind == "pillar":
                size = (rng.uniform(0.25, 0.45) * scale, rng.uniform(0.25, 0.45) * scale, rng.uniform(1.2, 1.9))
            else:
                size = (rng.uniform(0.3, 0.55) * scale, rng.uniform(0.3, 0.55) * scale, rng.uniform(0.3, 0.9))
            xy = rng.uniform(-0.35, 0.35, 2) * room_half[:2]
            yaw = rng.uniform(-np.pi, np.pi)
            if fits(xy, size, yaw):
                break
        else:
            continue
        box = add(xy, size, yaw, 0.0, kind)
        footprints.append((xy, 0.5 * float(np.hypot(size[0], size[1]))))
        if kind == "table":
            stack_on(box, "table-top box")

    for i in range(spec.n_peripheral):
        for _attempt in range(300):
            wall = int(rng.integers(4))
            axis, side = wall // 2, (-1.0, 1.0)[wall % 2]
            size = (rng.uniform(0.6, 1.3) * scale, rng.uniform(0.3, 0.5) * scale, rng.uniform(0.5, 2.0))
            xy = np.zeros(2)
            xy[axis] = side * (room_half[axis] - size[1] / 2 - rng.uniform(0.02, 0.08))
            xy[1 - axis] = rng.uniform(-1, 1) * (room_half[1 - axis] - size[0] / 2 - 0.1)
            yaw = (np.pi / 2 if axis == 0 else 0.0) + rng.uniform(-0.15, 0.15)  # x axis along the wall
            if fits(xy, size, yaw):
                break
        else:
            continue
        box = add(xy, size, yaw, 0.0, "cabinet")
        footprints.append((xy, 0.5 * float(np.hypot(size[0], size[1]))))
        if size[2] < 1.3 and rng.uniform() < 0.6:
            stack_on(box, "cabinet-top box")
    return boxes


# ----------------------------------------------------------------------------- the scene


def make_scene(preset: str = "room", seed: int = 0, textures: bool = True) -> SynthScene:
    """Build the scene of ``preset`` (a ``scene`` preset: "tiny", "room", "street", "object",
    ...) for ``seed``: geometry, textures and light.  Deterministic: the same arguments give
    the same scene.  ``textures=False`` gives the same geometry and light with flat grey
    surfaces, fast (for geometry-only uses)."""
    spec = presets.preset("scene", preset)
    layout = spec.pop("layout", "room")
    if layout not in LAYOUTS:
        raise WsclocError(f"scene preset {preset!r}: unknown layout {layout!r}; known: {', '.join(LAYOUTS)}")
    return LAYOUTS[layout](preset, seed, spec, textures)


def _make_room(preset: str, seed: int, spec: dict, textures: bool) -> SynthScene:
    """The box room of the module doc."""
    spec = ScenePreset(**spec)
    rng = np.random.default_rng([int(seed), 0x5CE7E])
    size = np.array([rng.uniform(lo, hi) for lo, hi in spec.room_size])
    room_half = size / 2
    room = Box(np.array([0.0, 0.0, room_half[2]]), np.eye(3), room_half, True, "room")
    ring = (0.44, 0.70)
    boxes = [room] + _place_boxes(rng, spec, room_half, (0.52, 0.62))
    light = np.array([rng.uniform(-0.3, 0.3) * room_half[0], rng.uniform(-0.3, 0.3) * room_half[1], size[2] - 0.25])

    pieces = _photo_pieces(rng) if textures else []
    images, texel, usage = [], [], {}
    for b, box in enumerate(boxes):
        for f, (origin, u, v, fsize, normal) in enumerate(_box_faces(box)):
            # A box's bottom rests on the floor or on a box: never seen.
            if not textures or (not box.inside and f == 4):
                tex, coarse = unseen_face(fsize)
                images.append(tex)
                texel.append(coarse)
                continue
            w = max(2, int(np.ceil(fsize[0] / spec.texel_m)))
            h = max(2, int(np.ceil(fsize[1] / spec.texel_m)))
            tex, material = _material_texture(rng, w, h, spec.texel_m)
            if box.inside:
                count = int(rng.integers(spec.posters_per_wall[0], spec.posters_per_wall[1] + 1))
                used = _paste_posters(rng, tex, spec.texel_m, count, pieces, (0.25, 0.8))
            elif min(fsize) > 0.3:
                used = _paste_posters(rng, tex, spec.texel_m, 2, pieces, (0.15, 0.7 * min(fsize)))
            else:
                used = []
            usage[f"{box.name}#{b}.face{f}"] = [material] + used
            images.append(tex)
            texel.append(spec.texel_m)

    return assemble_scene(preset, seed, boxes, images, texel, light_position=light, camera_ring=ring,
                          info={"textures": usage})


def unseen_face(size) -> tuple[np.ndarray, float]:
    """(texture, texel size) of a face no camera sees (or any face, untextured): one grey
    texel over the whole face."""
    return np.full((1, 1, 3), 0.5, np.float32), float(max(size))


def assemble_scene(preset: str, seed: int, boxes: list[Box], images: list[np.ndarray], texel: list[float],
                   **fields) -> SynthScene:
    """The SynthScene of ``boxes`` whose faces (6 a box, in ``_box_faces`` order) have the
    textures ``images`` with level-0 texel sizes ``texel``; ``fields``: its other fields."""
    rows = [face for box in boxes for face in _box_faces(box)]
    origin, u, v, fsize, normal = (np.array(x, dtype=np.float64) for x in zip(*rows))
    return SynthScene(preset=preset, seed=int(seed), boxes=boxes, face_origin=origin, face_u=u, face_v=v,
                      face_size=fsize, face_normal=normal, atlas=_build_atlas(images, texel), **fields)


# Scene builders by the ``layout`` of a scene preset: (preset name, seed, the preset's other
# keys, textures) -> SynthScene.  The street and object modules, which build on this one, add
# theirs when the package is imported.
LAYOUTS: dict = {"room": _make_room}


def register_layout(name: str, builder) -> None:
    LAYOUTS[name] = builder
