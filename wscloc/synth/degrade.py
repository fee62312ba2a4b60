"""Capture degradations of the synthetic camera, each switchable.

* motion blur: a frame is the mean of sub-frame renders at instants spread over its exposure
  (along the continuous path, so rotation and translation both smear);
* exposure: per-frame gain, gamma and white balance, drifting smoothly like auto-exposure;
* sensor noise: signal-dependent (shot) plus constant (read) Gaussian noise before 8-bit
  quantisation;
* rolling shutter: each image row is exposed at its own instant (top row first), i.e. with
  its own pose along the path.

The stored pose and depth are always those of the nominal instant (the exposure centre of
the middle row).  Without motion blur, frames are still anti-aliased with a few sub-pixel
samples at the nominal instant.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace

import numpy as np

from ..errors import WsclocError
from ..geometry.camera import Intrinsics
from .renderer import render
from .scene import SynthScene
from .trajectories import Trajectory

SWITCHES = ("motion_blur", "exposure", "noise", "rolling_shutter")


@dataclass(frozen=True)
class Degradations:
    """Which degradations are on, and how strong they are.  Times are in frame intervals."""

    motion_blur: bool = False
    exposure: bool = False
    noise: bool = False
    rolling_shutter: bool = False
    blur_exposure: tuple[float, float] = (0.1, 0.5)  # exposure time range (frame intervals)
    blur_samples: int = 6  # sub-frame renders per blurred frame
    aa_samples: int = 4  # sub-pixel samples of a frame without blur
    gain_log_sigma: float = 0.25  # log-gain drift amplitude
    gamma_jitter: float = 0.12  # gamma in 1 +- this
    white_balance: float = 0.04  # per-channel log-gain amplitude
    exposure_every: float = 10.0  # frames between exposure knots (how fast auto-exposure drifts)
    read_noise: float = 0.006  # sigma of the constant noise (image in [0, 1])
    shot_noise: float = 0.018  # sigma = shot_noise * sqrt(intensity)
    readout: float = 0.3  # top-to-bottom readout time (frame intervals)

    @classmethod
    def all_on(cls, **kw) -> "Degradations":
        return cls(**{**{k: True for k in SWITCHES}, **kw})

    def any(self) -> bool:
        return any(getattr(self, k) for k in SWITCHES)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["blur_exposure"] = list(self.blur_exposure)
        return d

    @classmethod
    def from_dict(cls, d: dict, where: str = "degradations") -> "Degradations":
        if not isinstance(d, dict):
            raise WsclocError(f"{where}: expected an object with keys {[f.name for f in fields(cls)]}, got {d!r}")
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(d) - set(known))
        if unknown:
            raise WsclocError(f"{where}: unknown key(s) {unknown} (expected some of {sorted(known)})")
        out = cls()
        for k, v in d.items():
            default = getattr(out, k)
            if isinstance(default, bool):
                if not isinstance(v, bool):
                    raise WsclocError(f"{where}.{k}: expected true or false, got {v!r}")
            elif isinstance(default, tuple):
                if not (isinstance(v, (list, tuple)) and len(v) == 2 and all(isinstance(x, (int, float)) for x in v)):
                    raise WsclocError(f"{where}.{k}: expected [min, max], got {v!r}")
                v = (float(v[0]), float(v[1]))
            elif isinstance(default, int):
                if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                    raise WsclocError(f"{where}.{k}: expected a positive integer, got {v!r}")
            else:
                if not isinstance(v, (int, float)) or isinstance(v, bool) or v < 0:
                    raise WsclocError(f"{where}.{k}: expected a non-negative number, got {v!r}")
                v = float(v)
            out = replace(out, **{k: v})
        lo, hi = out.blur_exposure
        if not 0 <= lo <= hi <= 1:
            raise WsclocError(f"{where}.blur_exposure: expected 0 <= min <= max <= 1 frame interval, got {[lo, hi]}")
        if out.readout > 1:
            raise WsclocError(f"{where}.readout: expected at most 1 frame interval, got {out.readout}")
        return out


@dataclass(frozen=True)
class FrameCapture:
    """How one frame was captured (recorded in synth.json)."""

    exposure_time: float  # frame intervals (0 without motion blur)
    gain: float
    gamma: float
    white_balance: tuple[float, float, float]
    noise_seed: int

    def to_dict(self) -> dict:
        return {
            "exposure_time": round(self.exposure_time, 6), "gain": round(self.gain, 6),
            "gamma": round(self.gamma, 6), "white_balance": [round(x, 6) for x in self.white_balance],
        }


def capture_schedule(rng: np.random.Generator, n_frames: int, deg: Degradations) -> list[FrameCapture]:
    """Per-frame capture settings of one sequence.  Every random draw happens whether or not
    a degradation is on, so switching one degradation does not change the others."""
    from scipy.interpolate import CubicSpline  # a second to import; only rendering a dataset needs it

    t = np.arange(n_frames, dtype=np.float64)
    knots = np.arange(-2 * deg.exposure_every, n_frames + 2 * deg.exposure_every, deg.exposure_every)
    log_gain = CubicSpline(knots, rng.normal(0, deg.gain_log_sigma, len(knots)))(t)
    gamma = 1.0 + CubicSpline(knots, rng.uniform(-deg.gamma_jitter, deg.gamma_jitter, len(knots)))(t)
    wb = CubicSpline(knots, rng.normal(0, deg.white_balance, (len(knots), 3)))(t)
    exposure = rng.uniform(*deg.blur_exposure, n_frames)
    noise_seeds = rng.integers(0, 2**63 - 1, n_frames)
    out = []
    for i in range(n_frames):
        out.append(FrameCapture(
            exposure_time=float(exposure[i]) if deg.motion_blur else 0.0,
            gain=float(np.exp(log_gain[i])) if deg.exposure else 1.0,
            gamma=float(gamma[i]) if deg.exposure else 1.0,
            white_balance=tuple(float(x) for x in np.exp(wb[i])) if deg.exposure else (1.0, 1.0, 1.0),
            noise_seed=int(noise_seeds[i]),
        ))
    return out


def _subpixel_offsets(k: int) -> np.ndarray:
    """(k, 2) sub-pixel sample offsets in (-0.5, 0.5): the rotated-grid pattern for 4, an R2
    low-discrepancy sequence otherwise, (0, 0) for 1."""
    if k == 1:
        return np.zeros((1, 2))
    if k == 4:
        return np.array([[-0.125, -0.375], [0.375, -0.125], [0.125, 0.375], [-0.375, 0.125]])
    g = 1.32471795724474602596  # plastic number
    a = np.array([1 / g, 1 / g**2])
    return (0.5 + np.arange(1, k + 1)[:, None] * a) % 1.0 - 0.5


def capture_frame(scene: SynthScene, intrinsics: Intrinsics, path: Trajectory, index: int,
                  capture: FrameCapture, deg: Degradations) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Capture frame ``index`` of ``path``.

    Returns (rgb (H, W, 3) uint8, depth (H, W) float64 metres at the nominal pose,
    c2w (4, 4) nominal pose).
    """
    H = intrinsics.height
    t0 = float(index)
    c2w = path.pose_at(t0)

    row_times = deg.readout * ((np.arange(H) + 0.5) / H - 0.5)  # middle row at 0

    def pose_at(tau: float) -> np.ndarray:  # (4, 4), or (H, 4, 4) with one pose per row
        return path.pose_at(t0 + tau + row_times) if deg.rolling_shutter else path.pose_at(t0 + tau)

    lod_bias = -0.5  # the samples below average out aliasing
    if deg.motion_blur:
        k = deg.blur_samples
        times = capture.exposure_time * ((np.arange(k) + 0.5) / k - 0.5)
        acc = np.zeros((H, intrinsics.width, 3), np.float32)
        for tau, off in zip(times, _subpixel_offsets(k)):
            rgb, _ = render(scene, intrinsics, pose_at(tau), offsets=[tuple(off)], with_depth=False, lod_bias=lod_bias)
            acc += rgb
        img = acc.astype(np.float64) / k
    else:
        rgb, _ = render(scene, intrinsics, pose_at(0.0), offsets=_subpixel_offsets(deg.aa_samples),
                        with_depth=False, lod_bias=lod_bias)
        img = rgb.astype(np.float64)
    # Depth of the nominal pose (global shutter, pixel centres).
    _, depth = render(scene, intrinsics, c2w, with_rgb=False)

    if deg.exposure:
        img = np.clip(img * capture.gain * np.asarray(capture.white_balance), 0.0, 1.0) ** capture.gamma
    if deg.noise:
        rng = np.random.default_rng(capture.noise_seed)
        sigma = np.sqrt(deg.read_noise**2 + deg.shot_noise**2 * np.clip(img, 0, 1))
        img = img + rng.standard_normal(img.shape) * sigma
    rgb8 = np.round(np.clip(img, 0.0, 1.0) * 255.0).astype(np.uint8)
    return rgb8, depth, c2w
