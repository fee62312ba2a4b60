"""The ``object`` scene: one textured object seen from rings of views, as in DTU or Middlebury.

World frame: metres, z up, the floor at z = 0.  A plain studio (a room whose walls carry a
low-contrast material and no pictures) holds a table with a patterned top, and on it the
object: a few boxes stacked at random offsets and turns, every face covered with photograph
pieces.  Shading is the room's (ambient plus a point light above the table, view independent).

Each sequence is one full ring of views round the object, at the elevation, radius and
starting angle of its ring (``RINGS``), every view looking at the object's centre as a gantry
or a turntable capture does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import WsclocError
from .scene import (
    Box, SynthScene, _box_faces, _material_texture, _paste_posters, _photo_pieces, _yaw_rotation, assemble_scene,
    register_layout, unseen_face,
)
from .trajectories import Trajectory, _noise_spline


@dataclass(frozen=True)
class ObjectPreset:
    """Geometry and texture settings of the object scene.  Metres."""

    studio_size: tuple[float, float, float]
    table_size: tuple[float, float, float]
    parts: tuple[int, int]  # boxes in the object
    object_texel_m: float
    table_texel_m: float
    studio_texel_m: float


# Rings of views by sequence (cycling): elevation above the object's centre in degrees and
# radius in metres.  Each ring starts at an angle of its own drawn from the seed.
RINGS = ((20.0, 1.1), (45.0, 1.0), (32.0, 1.2), (60.0, 0.9))


def _object_parts(rng, spec: ObjectPreset, table_top: float) -> list[Box]:
    """The object: a base box and smaller boxes stacked on it, each turned and offset."""
    parts = []
    z = table_top
    width = rng.uniform(0.3, 0.42)
    xy = np.zeros(2)
    for k in range(int(rng.integers(spec.parts[0], spec.parts[1] + 1))):
        size = np.array([width * rng.uniform(0.8, 1.0), width * rng.uniform(0.6, 1.0), rng.uniform(0.08, 0.2)])
        yaw = rng.uniform(-np.pi, np.pi)
        parts.append(Box(np.array([xy[0], xy[1], z + size[2] / 2]), _yaw_rotation(yaw), size / 2, False,
                         "object base" if k == 0 else "object part"))
        z += size[2]
        xy = xy + rng.uniform(-0.25, 0.25, 2) * width
        width *= rng.uniform(0.6, 0.85)
    return parts


def make_object_scene(name: str, seed: int, spec: dict, textures: bool = True) -> SynthScene:
    """The object scene of scene preset ``name`` for ``seed`` (see the module doc)."""
    spec = ObjectPreset(**spec)
    rng = np.random.default_rng([int(seed), 0x0B1EC7])
    half = np.asarray(spec.studio_size, dtype=np.float64) / 2
    studio = Box(np.array([0.0, 0.0, half[2]]), np.eye(3), half, True, "studio")
    table_half = np.asarray(spec.table_size, dtype=np.float64) / 2
    table = Box(np.array([0.0, 0.0, table_half[2]]), np.eye(3), table_half, False, "table")
    parts = _object_parts(rng, spec, 2 * table_half[2])
    boxes = [studio, table] + parts
    top = max(p.centre[2] + p.half[2] for p in parts)
    centre = np.array([0.0, 0.0, (2 * table_half[2] + top) / 2])
    pieces = _photo_pieces(rng) if textures else []
    images, texel, usage = [], [], {}
    for b, box in enumerate(boxes):
        for f, face in enumerate(_box_faces(box)):
            size = face[3]
            if not textures or (not box.inside and f == 4):  # bottoms stand on something: never seen
                tex, coarse = unseen_face(size)
                images.append(tex)
                texel.append(coarse)
                continue
            tx = spec.studio_texel_m if box.inside else spec.table_texel_m if box is table else spec.object_texel_m
            w, h = (max(2, int(np.ceil(x / tx))) for x in size)
            tex, material = _material_texture(rng, w, h, tx)
            used = [material]
            if box.inside:  # a plain backdrop: the object, not the studio, should carry the views
                tex = 0.75 * tex.mean((0, 1)) + 0.25 * tex
            elif box is table and f == 5:
                used += _paste_posters(rng, tex, tx, 8, pieces, (0.15, 0.35))
            elif box is not table:
                used += _paste_posters(rng, tex, tx, 2, pieces, (0.5 * min(size), 0.95 * min(size)))
            images.append(tex)
            texel.append(tx)
            usage[f"{box.name}#{b}.face{f}"] = used
    return assemble_scene(
        name, seed, boxes, images, texel, light_position=np.array([0.3, -0.2, 2 * half[2] - 0.3]),
        light_falloff_m=2.5, layout="object",
        info={"object_centre": [round(float(x), 6) for x in centre],
              "object_height_m": round(float(top - 2 * table_half[2]), 6), "textures": usage},
    )


register_layout("object", make_object_scene)


def make_rings(scene: SynthScene, cfg) -> list[Trajectory]:
    """One full ring of ``cfg.frames`` views round the object per sequence of ``cfg`` (a
    SynthConfig), ring k of ``RINGS`` for sequence k (cycling), each view looking at the
    object's centre give or take a centimetre."""
    from scipy.interpolate import CubicSpline

    rng = np.random.default_rng([cfg.seed, 0x818C])
    centre = np.asarray(scene.info["object_centre"])
    rings = []
    for s in range(cfg.sequences):
        elevation, radius = RINGS[s % len(RINGS)]
        el = np.radians(elevation)
        knots = np.arange(-4.0, cfg.frames + 4.0, 1.0)
        azimuth = 2 * np.pi * knots / cfg.frames + rng.uniform(-np.pi, np.pi)
        ring = centre + radius * np.stack([np.cos(el) * np.cos(azimuth), np.cos(el) * np.sin(azimuth),
                                           np.full_like(azimuth, np.sin(el))], 1)
        position = CubicSpline(knots, ring)
        target = CubicSpline(knots, centre + rng.normal(0, 0.01, (len(knots), 3)))
        traj = Trajectory(cfg.frames, position, target, CubicSpline(knots, np.ones(len(knots))),
                          _noise_spline(rng, 0, cfg.frames - 1, 12.0, np.radians(0.5), 1),
                          _noise_spline(rng, 0, cfg.frames - 1, 1.5, np.radians(0.05), 3),
                          _noise_spline(rng, 0, cfg.frames - 1, 1.5, 0.002, 3))
        if not np.all(scene.is_free(traj.centre_at(np.linspace(-1.0, cfg.frames, 4 * cfg.frames)), margin=0.2)):
            raise WsclocError(f"ring {s + 1} of the object scene ({radius} m at {elevation} deg) leaves the free space")
        rings.append(traj)
    return rings
