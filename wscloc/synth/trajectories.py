"""Handheld-like camera paths through the synthetic room.

A path is a continuous function of time (in frame intervals: frame i is at time i), so motion
blur and rolling shutter can ask for the pose at any instant between frames:

* the camera centre follows a cubic spline through knots that wander round the room in an
  elliptic band (radius and height random walks, speed varying from segment to segment),
* it looks at a target that drifts slowly round the middle of the room, blended with the
  direction of travel ("looking roughly inward / along the path"),
* a slow random roll, a fast small hand shake (rotation) and a few millimetres of positional
  jitter are smooth random splines on top.

A test path is a later capture of a place the training paths saw (as 7-Scenes' test sequences
are): ``make_revisit`` goes over a stretch of a training path again at another speed, a smooth
offset of some centimetres away and a few degrees turned (``RevisitStyle``).

All random choices come from one ``numpy.random.Generator``; the same seed gives the same
path.  Poses are camera-to-world 4x4 in OpenCV axes (x right, y down, z forward).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from typing import TYPE_CHECKING

from ..errors import WsclocError

if TYPE_CHECKING:  # scipy.interpolate costs a second to import; only path making needs it
    from scipy.interpolate import CubicSpline
from ..geometry import axis_angle_to_matrix, rotation_looking
from .scene import SynthScene

WORLD_UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class PathStyle:
    """How a camera moves.  Lengths in metres, angles in degrees, times in frames."""

    step_m: float = 0.04  # mean distance per frame
    speed_jitter: float = 0.35  # speed varies by +-35 % between knots
    knot_every: float = 8.0  # frames between position knots
    target_every: float = 24.0  # frames between look-at knots
    inward: float = 0.8  # weight of "look at the middle" versus "look along the path"
    roll_deg: float = 3.0  # slow roll amplitude
    shake_deg: float = 0.25  # hand shake amplitude (rotation)
    shake_every: float = 1.5  # frames between shake knots
    jitter_m: float = 0.003  # hand shake amplitude (position)
    max_pitch_deg: float = 50.0  # steepest view up or down


class _Path:
    n_frames: int

    def pose_at(self, times) -> np.ndarray:
        raise NotImplementedError

    def frame_poses(self) -> np.ndarray:
        """(n_frames, 4, 4) poses of the frames (times 0, 1, ...)."""
        return self.pose_at(np.arange(self.n_frames, dtype=np.float64))


@dataclass
class Trajectory(_Path):
    """A smooth camera path; ``pose_at(times)`` gives camera-to-world poses (..., 4, 4)."""

    n_frames: int
    position: CubicSpline  # time -> (3,)
    target: CubicSpline  # time -> (3,)
    inward: CubicSpline  # time -> weight of the look-at direction
    roll: CubicSpline  # time -> radians about the optical axis
    shake: CubicSpline  # time -> (3,) rotation vector in the camera frame
    jitter: CubicSpline  # time -> (3,) world offset of the centre

    def centre_at(self, times) -> np.ndarray:
        t = np.asarray(times, dtype=np.float64)
        return self.position(t) + self.jitter(t)

    def pose_at(self, times) -> np.ndarray:
        """Camera-to-world poses (..., 4, 4) float64 at ``times`` (...) in frame units."""
        t = np.asarray(times, dtype=np.float64)
        centre = self.centre_at(t)
        look = self.target(t) - self.position(t)
        look /= np.linalg.norm(look, axis=-1, keepdims=True)
        vel = self.position(t, 1)
        vel[..., 2] *= 0.3  # travel direction mostly horizontal
        vel /= np.maximum(np.linalg.norm(vel, axis=-1, keepdims=True), 1e-9)
        w = np.clip(self.inward(t), 0.0, 1.0)[..., None]
        forward = w * look + (1 - w) * vel
        R_look = rotation_looking(forward, WORLD_UP)  # columns: camera x, y, z in the world
        rv = self.shake(t)
        rv[..., 2] += self.roll(t)
        R = R_look @ axis_angle_to_matrix(rv)  # roll and shake in the camera frame
        pose = np.zeros(t.shape + (4, 4))
        pose[..., :3, :3] = R
        pose[..., :3, 3] = centre
        pose[..., 3, 3] = 1.0
        return pose


def _noise_spline(rng: np.random.Generator, t0: float, t1: float, every: float, amplitude, dims: int) -> "CubicSpline":
    from scipy.interpolate import CubicSpline

    knots = np.arange(t0 - 2 * every, t1 + 2 * every + 1e-9, every)
    values = rng.normal(0.0, amplitude, size=(len(knots), dims))
    return CubicSpline(knots, values[:, 0] if dims == 1 else values)


def make_trajectory(scene: SynthScene, rng: np.random.Generator, n_frames: int, style: PathStyle = PathStyle(),
                    start_angle: float | None = None, max_tries: int = 200) -> Trajectory:
    """A random handheld path of ``n_frames`` frames in the free space of ``scene``: the
    centre stays at least 0.4 m from every surface at every instant between frames."""
    from scipy.interpolate import CubicSpline

    if n_frames < 2:
        raise WsclocError(f"a synthetic sequence needs at least 2 frames, got {n_frames}")
    half = scene.room.half
    ring_lo, ring_hi = scene.camera_ring
    h_lo, h_hi = scene.camera_height
    t_end = n_frames - 1
    check_t = np.linspace(-1.0, t_end + 1.0, 8 * (n_frames + 2))  # includes blur/readout spill
    for _try in range(max_tries):
        theta = rng.uniform(-np.pi, np.pi) if start_angle is None else start_angle + rng.normal(0, 0.15)
        direction = rng.choice([-1.0, 1.0])
        knots = np.arange(-2 * style.knot_every, t_end + 2 * style.knot_every + 1e-9, style.knot_every)
        rho = rng.uniform(ring_lo + 0.05, ring_hi - 0.05)
        z = rng.uniform(h_lo, h_hi)
        pts = []
        for _k in knots:
            pts.append([rho * half[0] * np.cos(theta), rho * half[1] * np.sin(theta), z])
            seg = style.step_m * style.knot_every * rng.uniform(1 - style.speed_jitter, 1 + style.speed_jitter)
            # Split the segment between going round, going in or out, and going up or down.
            radial = rng.normal(0.0, 0.35) * seg
            vertical = rng.normal(0.0, 0.2) * seg
            along = np.sqrt(max(seg**2 - radial**2 - vertical**2, (0.3 * seg) ** 2))
            arc_rate = rho * np.hypot(half[0] * np.sin(theta), half[1] * np.cos(theta))  # |dP/dtheta|
            theta += direction * along / max(arc_rate, 1e-6)
            rho = float(np.clip(rho + radial / float(np.mean(half[:2])), ring_lo, ring_hi))
            z = float(np.clip(z + vertical, h_lo, h_hi))
        position = CubicSpline(knots, np.array(pts))
        if not np.all(scene.is_free(position(check_t), margin=0.4)):
            continue
        t_knots = np.arange(-2 * style.target_every, t_end + 2 * style.target_every + 1e-9, style.target_every)
        targets = np.stack([
            rng.uniform(-1, 1, len(t_knots)) * scene.look_region * half[0],
            rng.uniform(-1, 1, len(t_knots)) * scene.look_region * half[1],
            rng.uniform(0.5, 1.3, len(t_knots)),
        ], 1)
        target = CubicSpline(t_knots, targets)
        inward = CubicSpline(t_knots, np.clip(style.inward + rng.normal(0, 0.12, len(t_knots)), 0.5, 1.0))
        roll = _noise_spline(rng, 0, t_end, style.target_every, np.radians(style.roll_deg), 1)
        shake = _noise_spline(rng, 0, t_end, style.shake_every, np.radians(style.shake_deg), 3)
        jitter = _noise_spline(rng, 0, t_end, style.shake_every, style.jitter_m, 3)
        traj = Trajectory(n_frames, position, target, inward, roll, shake, jitter)
        # The look-at point stays well away (no flips near it) and the view roughly level
        # (within 50 degrees of the horizon), as when holding a camera.
        if np.min(np.linalg.norm(target(check_t) - position(check_t), axis=-1)) < 0.6:
            continue
        if np.max(np.abs(traj.pose_at(check_t)[:, 2, 2])) > np.sin(np.radians(style.max_pitch_deg)):
            continue
        return traj
    raise WsclocError(
        f"could not fit a {n_frames}-frame camera path into the synthetic room after {max_tries} tries "
        "(use fewer frames or a smaller step)"
    )


@dataclass(frozen=True)
class RevisitStyle:
    """How far a revisit strays from the path it follows.  Metres, degrees, frames."""

    offset_m: float = 0.12  # horizontal offset of the centre (per axis, standard deviation)
    offset_up_m: float = 0.06  # vertical offset
    turn_deg: float = 4.0  # turn of the view (per camera axis)
    every: float = 16.0  # frames between offset / turn knots
    rate: tuple[float, float] = (0.8, 1.0)  # base-path frames per frame


@dataclass
class Revisit(_Path):
    """A stretch of ``base`` gone over again: frame time t is base time start + rate t, the
    centre moved by ``offset(t)`` (world) and the view turned by ``turn(t)`` (camera frame)."""

    n_frames: int
    base: Trajectory
    start: float
    rate: float
    offset: CubicSpline  # time -> (3,) world offset of the centre
    turn: CubicSpline  # time -> (3,) rotation vector in the camera frame

    def centre_at(self, times) -> np.ndarray:
        t = np.asarray(times, dtype=np.float64)
        return self.base.centre_at(self.start + self.rate * t) + self.offset(t)

    def pose_at(self, times) -> np.ndarray:
        t = np.asarray(times, dtype=np.float64)
        pose = self.base.pose_at(self.start + self.rate * t)
        pose[..., :3, :3] = pose[..., :3, :3] @ axis_angle_to_matrix(self.turn(t))
        pose[..., :3, 3] += self.offset(t)
        return pose


def make_revisit(scene: SynthScene, rng: np.random.Generator, base: Trajectory, n_frames: int,
                 style: RevisitStyle = RevisitStyle(), path_style: PathStyle = PathStyle(),
                 max_tries: int = 200) -> Revisit:
    """A ``n_frames``-frame path over part of ``base`` (a training path), kept in free space
    (0.4 m from every surface) and roughly level like ``make_trajectory``'s."""
    t_end = n_frames - 1
    check_t = np.linspace(-1.0, t_end + 1.0, 8 * (n_frames + 2))
    scale = np.array([style.offset_m, style.offset_m, style.offset_up_m])
    for _try in range(max_tries):
        rate = rng.uniform(*style.rate)
        span = rate * t_end
        start = rng.uniform(1.0, max(base.n_frames - 2 - span, 1.0))  # 1 frame of margin for blur
        offset = _noise_spline(rng, 0, t_end, style.every, scale, 3)
        turn = _noise_spline(rng, 0, t_end, style.every, np.radians(style.turn_deg), 3)
        path = Revisit(n_frames, base, start, rate, offset, turn)
        if not np.all(scene.is_free(path.centre_at(check_t), margin=0.4)):
            continue
        if np.max(np.abs(path.pose_at(check_t)[:, 2, 2])) > np.sin(np.radians(path_style.max_pitch_deg)):
            continue
        return path
    raise WsclocError(f"could not fit a {n_frames}-frame revisit of a {base.n_frames}-frame path into the "
                      f"synthetic room after {max_tries} tries (use fewer test frames)")


def path_stats(poses: np.ndarray) -> dict:
    """Per-frame motion of a sequence of poses (N, 4, 4): median / max translation (m) and
    rotation (degrees) between consecutive frames."""
    if len(poses) < 2:
        return {"step_m_median": 0.0, "step_m_max": 0.0, "turn_deg_median": 0.0, "turn_deg_max": 0.0}
    dt = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    rel = np.einsum("nji,njk->nik", poses[:-1, :3, :3], poses[1:, :3, :3])
    cos = np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)
    ang = np.degrees(np.arccos(cos))
    return {
        "step_m_median": round(float(np.median(dt)), 5), "step_m_max": round(float(dt.max()), 5),
        "turn_deg_median": round(float(np.median(ang)), 4), "turn_deg_max": round(float(ang.max()), 4),
    }
