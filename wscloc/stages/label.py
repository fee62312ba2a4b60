"""Stage 2, ``wscloc label RUN --init sfm|input|gt|noisy``: the weak pose labels.

Writes RUN/labels/initial/ atomically (the folder is replaced only when the command
succeeds):

* cameras.txt, images.txt, points3D.txt: a COLMAP text model of the labelled kept training
  frames (images named by frame name; SfM points when there are any, which the NeRF stage
  uses to normalise the scene), plus wscloc.json (how the labels were made);
* labels.json: per frame its status (``registered``: an SfM pose; ``interpolated``: no SfM
  pose, interpolated in time from registered neighbours of its sequence; ``oriented``: no SfM
  pose, but a rotation verified geometry fixes, with the centre interpolated in time -- a
  rotation-only label; ``given``: from the dataset or ground truth), the reason a frame was not
  registered, frames dropped, and the SfM steps with their timings;
* config.json: the `LabelConfig` it ran with;
* quality.json when every kept frame has ground truth: see `wscloc.metrics.label_quality`.

Label sources:

* ``sfm``: COLMAP through pycolmap on the kept frames (`wscloc.sfm`);
* ``input``: the poses that came with the dataset (``input_c2w``);
* ``gt``: ground truth (the fully supervised upper bound);
* ``noisy``: ground truth with controlled, seeded noise (`noisy_poses`).
"""

from __future__ import annotations

import math
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from ..config import Option, StageCommand, config_from_dict, stage_config
from ..errors import WsclocError
from ..features import load_features, load_matches
from ..formats.colmap import write_colmap_text
from ..geometry import axis_angle_to_matrix
from ..geometry.interpolation import interpolate_in_time
from ..geometry.camera import Intrinsics
from ..geometry.continuity import untrusted_frames
from ..io import atomic_directory, atomic_write_json
from ..metrics import format_quality, label_quality
from ..run_dir import CONFIG_JSON, LABELS_JSON, QUALITY_JSON, RunDir, RunFrame
from ..sfm import SfmImage, SfmOptions, run_sfm

INITS = ("sfm", "input", "gt", "noisy")


@dataclass
class LabelConfig:
    """Everything `label` needs besides the run directory; saved to labels/initial/config.json."""

    init: str = "sfm"
    # noisy
    noise_t: float = 0.1  # camera-centre error per frame, ground-truth units
    noise_r: float = 5.0  # rotation error per frame, degrees
    scale_drift: float = 0.0  # relative scale change from the start to the end of each sequence
    seed: int = 0
    # sfm
    sfm_preset: str = "sparse"
    sfm_features: str = "colmap"
    refine_intrinsics: bool | None = None  # None: refine when prepare guessed the intrinsics
    require_all: bool = False  # a frame without an SfM pose is an error
    drop_unregistered: bool = False  # drop frames without an SfM pose instead of interpolating
    # Fewer registered kept frames than this fraction is an error.  Off by default: the frames
    # SfM leaves out are handed on (interpolated), and the NeRF stage completes or drops them.
    min_registered: float = 0.0
    keep_sfm: bool = False  # keep COLMAP's database and models in labels/initial/sfm/
    threads: int = -1  # COLMAP threads (-1: all cores); 1 makes SfM reproducible run to run

    def __post_init__(self) -> None:
        if self.init not in INITS:
            raise WsclocError(f"--init must be one of {', '.join(INITS)}, got {self.init!r}")
        for name in ("noise_t", "noise_r"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise WsclocError(f"--{name.replace('_', '-')} must be a finite number >= 0, got {v!r}")
        if not (np.isfinite(self.scale_drift) and self.scale_drift > -1):
            raise WsclocError(f"--scale-drift must be > -1 (a relative scale change), got {self.scale_drift!r}")
        if not 0 <= self.min_registered <= 1:
            raise WsclocError(f"--min-registered must be a fraction in [0, 1], got {self.min_registered!r}")
        if self.threads == 0 or self.threads < -1:
            raise WsclocError(f"--threads must be -1 (all cores) or a positive number, got {self.threads}")
        if self.require_all and self.drop_unregistered:
            raise WsclocError("--require-all and --drop-unregistered exclude each other")
        self.sfm_options()  # validates preset / feature source

    def sfm_options(self):
        overrides = dict(features=self.sfm_features, seed=self.seed, num_threads=self.threads)
        if self.refine_intrinsics:
            overrides["refine_intrinsics"] = True
        return SfmOptions.from_preset(self.sfm_preset, **overrides)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "LabelConfig":
        return config_from_dict(cls, d, "label config")


# -- controlled noise ------------------------------------------------------------------------

def _random_unit_vectors(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def noisy_poses(frames: list[RunFrame], noise_t: float, noise_r_deg: float, scale_drift: float = 0.0,
                seed: int = 0) -> dict[str, np.ndarray]:
    """Ground truth with controlled noise, for experiments.

    Per frame: the camera centre moves by exactly ``noise_t`` (ground-truth units) in a random
    direction, the rotation turns by exactly ``noise_r_deg`` about a random axis (in the
    camera frame), so the per-frame errors before alignment are those magnitudes (after a
    Sim(3) alignment the medians stay close to them).  ``scale_drift`` F: within each sequence
    the step between consecutive frames is scaled by 1 + F * u (u from 0 at the start to 1 at
    the end), the scale drift of monocular SfM / odometry.  Seeded: the same seed gives the
    same labels."""
    rng = np.random.default_rng(seed)
    out: dict[str, np.ndarray] = {}
    by_seq: dict[str, list[RunFrame]] = {}
    for f in frames:
        if f.gt_c2w is None:
            raise WsclocError(f"--init noisy needs ground truth; frame {f.name!r} has none")
        by_seq.setdefault(f.sequence, []).append(f)
    for seq in by_seq.values():
        seq.sort(key=lambda f: f.time_index)
        gt = np.stack([f.gt_c2w for f in seq])
        centres = gt[:, :3, 3].copy()
        if scale_drift and len(seq) > 1:
            u = np.linspace(0.0, 1.0, len(seq))
            steps = np.diff(gt[:, :3, 3], axis=0) * (1.0 + scale_drift * u[1:, None])
            centres[1:] = centres[0] + np.cumsum(steps, axis=0)
        dirs = _random_unit_vectors(rng, len(seq))
        axes = _random_unit_vectors(rng, len(seq))
        dR = np.asarray(axis_angle_to_matrix(axes * math.radians(noise_r_deg)))
        for i, f in enumerate(seq):
            c2w = np.eye(4)
            c2w[:3, :3] = gt[i, :3, :3] @ dR[i]
            c2w[:3, 3] = centres[i] + noise_t * dirs[i]
            out[f.name] = c2w
    return out


# -- the stage -------------------------------------------------------------------------------

def sfm_inputs(run: RunDir, frames: list[RunFrame], features_source: str):
    """What `wscloc.sfm.run_sfm` takes for the kept ``frames``: (images, features, matches);
    features and matches are prepare's when ``features_source`` is "prepare", else None
    (COLMAP extracts and matches its own)."""
    images = [SfmImage(f.name, f.image, f.sequence, f.time_index, f.intrinsics) for f in frames]
    if features_source != "prepare":
        return images, None, None
    feats = load_features(run)
    features = {n: (feats["keypoints"][i], feats["descriptors"][i]) for i, n in enumerate(feats["names"])}
    m = load_matches(run, feats)
    matches = {(feats["names"][i], feats["names"][j]): mm for (i, j), mm in zip(m["pairs"], m["matches"])}
    return images, features, matches


def _sfm_labels(run: RunDir, frames: list[RunFrame], cfg: LabelConfig, work: Path, log):
    """Run SfM on the kept frames (`wscloc.sfm.run_sfm`); errors for too few registered."""
    images, features, matches = sfm_inputs(run, frames, cfg.sfm_features)
    res = run_sfm(images, run.images_dir, work, cfg.sfm_options(), features=features, matches=matches, log=log)
    n = len(frames)
    need = max(3, math.ceil(cfg.min_registered * n))
    if len(res.poses) < n:
        log(f"label: SfM placed {len(res.poses)} of {n} kept frames; the other {n - len(res.poses)} are handed on "
            f"({'dropped' if cfg.drop_unregistered else 'interpolated in time'}; `wscloc nerf` completes what it can "
            f"place by rendering and matching)")
    if len(res.poses) < need:
        reasons = "; ".join(f"{k}: {v}" for k, v in list(res.unregistered.items())[:5])
        raise WsclocError(
            f"COLMAP registered only {len(res.poses)} of {n} kept frames (need at least {need}: "
            f"--min-registered {cfg.min_registered}). Try a smaller --every in `wscloc prepare` (more, closer "
            f"frames), a scene with more texture and less blur, or relaxed thresholds (--min-registered). "
            f"Unregistered: {reasons}"
        )
    if cfg.require_all and res.unregistered:
        listed = "; ".join(f"{k}: {v}" for k, v in res.unregistered.items())
        raise WsclocError(f"--require-all: {len(res.unregistered)} kept frame(s) got no SfM pose: {listed}")
    return res


def main(config: LabelConfig, run: str | Path | RunDir, *, overwrite: bool = False, progress: bool = True,
         log=None) -> dict:
    """Stage 2 on a prepared run directory; returns the labels.json content (plus quality under
    "quality" when ground truth is known).  Finished labels are replaced only with
    ``overwrite`` (the later stages were built on them)."""
    log = log or (lambda s: print(s, file=sys.stderr))
    run = run if isinstance(run, RunDir) else RunDir(run)
    run.check()
    frames = run.frames("train")
    if not frames:
        raise WsclocError(f"{run.frames_json}: no kept training frames; rerun `wscloc prepare`")
    if run.finished("label") and not overwrite:
        raise WsclocError(f"{run.labels_json('initial')}: the run is labelled already; pass --overwrite to label "
                          f"it again (the nerf and pose stages built on these labels must then be rerun)")
    cfg = config if config.refine_intrinsics is not None else replace(config, refine_intrinsics=run.intrinsics_guessed())
    out_dir = run.labels_dir("initial")
    t_start = time.perf_counter()
    labels_root_existed = out_dir.parent.exists()
    try:
        labels, quality, ordered, status = _write_labels(run, frames, cfg, out_dir, log, t_start)
    except BaseException:
        # Leave RUN as it was: no empty labels/ folder from a failed first run.
        if not labels_root_existed and out_dir.parent.is_dir() and not any(out_dir.parent.iterdir()):
            out_dir.parent.rmdir()
        raise
    if quality is not None:
        log(format_quality(quality, units="GT units"))
    else:
        n_reg = sum(1 for s in status.values() if s == "registered")
        n_int = sum(1 for s in status.values() if s == "interpolated")
        n_or = sum(1 for s in status.values() if s == "oriented")
        log(f"labels: {len(ordered)}/{len(frames)} kept frames labelled ({n_reg} registered, {n_int} interpolated"
            f"{f', {n_or} oriented' if n_or else ''}); "
            f"no ground truth, no quality report")
    log(f"label: wrote {out_dir}")
    labels["quality"] = quality
    return labels


@dataclass
class _Labelling:
    """The labels of the kept frames before they are written."""

    poses: dict[str, np.ndarray]
    status: dict[str, str]  # frame name -> one of wscloc.metrics.STATUSES
    intrinsics: dict[str, Intrinsics]
    points: np.ndarray | None = None
    colors: np.ndarray | None = None
    reasons: dict[str, str] = field(default_factory=dict)  # frame name -> why SfM did not register it
    dropped: list[dict] = field(default_factory=list)
    sfm: dict | None = None


def _sfm_labelling(run: RunDir, frames: list[RunFrame], cfg: LabelConfig, tmp: Path, log) -> _Labelling:
    """SfM poses; the frames SfM did not register interpolated in time (or dropped)."""
    # Inside the stage's temporary folder even when not kept: a killed label run leaves it
    # where the next writer of the run cleans up (not in /tmp).
    work = tmp / "sfm"
    try:
        res = _sfm_labels(run, frames, cfg, work, log)
    finally:
        if not cfg.keep_sfm:
            shutil.rmtree(work, ignore_errors=True)
    poses, reasons = dict(res.poses), dict(res.unregistered)
    # The self-check: SfM poses off the capture's continuous path are withdrawn, and handed on
    # like the frames SfM did not register.
    for n, why in untrusted_frames(frames, poses).items():
        del poses[n]
        reasons[n] = f"SfM pose not trusted: {why}"
    lab = _Labelling(poses=poses, status={n: "registered" for n in poses},
                     intrinsics={**{f.name: f.intrinsics for f in frames}, **res.intrinsics},
                     points=res.points_xyz, colors=res.points_rgb, reasons=reasons)
    if lab.reasons and not cfg.drop_unregistered:
        filled = interpolate_in_time(frames, poses)
        lab.poses.update(filled)
        lab.status.update({n: "interpolated" for n in filled})
        # a rotation verified geometry fixes replaces the interpolated one; the centre stays
        # interpolated, so the label is a rotation only ("oriented")
        for n, (R, how) in res.oriented.items():
            if lab.status.get(n) == "interpolated":
                lab.poses[n] = lab.poses[n].copy()
                lab.poses[n][:3, :3] = R
                lab.status[n] = "oriented"
                lab.reasons[n] += f"; rotation from {how}, position unknown (interpolated in time)"
    for n, why in lab.reasons.items():
        if n not in lab.poses:
            lab.dropped.append({"name": n, "reason": why if cfg.drop_unregistered else
                                f"{why}; no registered frame in its sequence to interpolate from"})
    lab.sfm = {
        "options": cfg.sfm_options().to_dict(),
        "model_sizes": res.model_sizes,
        "merged": res.merged,
        "linked": res.linked,
        "steps": [asdict(s) for s in res.steps],
        "seconds": res.seconds,
    }
    for n, why in lab.reasons.items():
        said = why if n in res.poses else f"not registered: {why}"
        log(f"label: {n}: {said} -> {lab.status[n] if n in lab.status else 'dropped'}")
    return lab


def _given_labelling(frames: list[RunFrame], cfg: LabelConfig) -> _Labelling:
    """Poses that need no SfM: the dataset's own (input), ground truth, or noisy ground truth."""
    if cfg.init == "input":
        lacking = [f.name for f in frames if f.input_c2w is None]
        if lacking:
            raise WsclocError(
                f"--init input: the dataset has no input poses for {len(lacking)} of {len(frames)} kept frames "
                f"(e.g. {lacking[0]!r}); use --init sfm, or a dataset that brings its poses (a COLMAP model, "
                f"a transforms.json)"
            )
        poses = {f.name: f.input_c2w for f in frames}
    elif cfg.init == "gt":
        lacking = [f.name for f in frames if f.gt_c2w is None]
        if lacking:
            raise WsclocError(f"--init gt: no ground truth for {len(lacking)} kept frames (e.g. {lacking[0]!r})")
        poses = {f.name: f.gt_c2w for f in frames}
    else:  # noisy
        poses = noisy_poses(frames, cfg.noise_t, cfg.noise_r, cfg.scale_drift, cfg.seed)
    return _Labelling(poses=poses, status={f.name: "given" for f in frames},
                      intrinsics={f.name: f.intrinsics for f in frames})


def _write_labels(run: RunDir, frames: list[RunFrame], cfg: LabelConfig, out_dir: Path, log, t_start: float):
    """Label the kept frames and write RUN/labels/initial/ (see the module docstring)."""
    with atomic_directory(out_dir, overwrite=True) as tmp:
        lab = _sfm_labelling(run, frames, cfg, tmp, log) if cfg.init == "sfm" else _given_labelling(frames, cfg)
        ordered = [f for f in frames if f.name in lab.poses]
        entries = [(f.name, lab.intrinsics[f.name], lab.poses[f.name]) for f in ordered]
        write_colmap_text(tmp, entries, lab.points, colors=lab.colors, sidecar={"init": cfg.init})
        labels = {
            "init": cfg.init,
            "config": cfg.to_dict(),
            "frames": [
                {"name": f.name, "sequence": f.sequence, "time_index": f.time_index, "status": lab.status[f.name],
                 **({"reason": lab.reasons[f.name]} if f.name in lab.reasons else {})}
                for f in ordered
            ],
            "dropped": lab.dropped,
            "seconds": time.perf_counter() - t_start,
        }
        if lab.sfm is not None:
            labels["sfm"] = lab.sfm
        atomic_write_json(tmp / LABELS_JSON, labels)
        atomic_write_json(tmp / CONFIG_JSON, cfg.to_dict())
        quality = None
        if all(f.gt_c2w is not None for f in frames):
            quality = label_quality({f.name: lab.poses[f.name] for f in ordered}, {f.name: f.gt_c2w for f in frames},
                                    lab.status, total=len(frames))
            quality["init"] = cfg.init
            atomic_write_json(tmp / QUALITY_JSON, quality)
    return labels, quality, ordered, lab.status


OPTIONS = (
    Option("--init", "init", "sfm: COLMAP on the kept frames; input: the dataset's own poses; gt: ground truth; "
           "noisy: ground truth plus controlled noise", choices=INITS),
    Option("--noise-t", "noise_t", "--init noisy: camera-centre error per frame", metavar="M"),
    Option("--noise-r", "noise_r", "--init noisy: rotation error per frame", metavar="DEG"),
    Option("--scale-drift", "scale_drift", "--init noisy: relative scale change from start to end of each sequence",
           metavar="F"),
    Option("--seed", "seed", "random seed (noise, COLMAP's RANSAC)"),
    Option("--sfm-preset", "sfm_preset", "sparse: our settings for sparse degraded views; colmap-defaults: "
           "COLMAP's own defaults (the baseline)", choices=("sparse", "colmap-defaults")),
    Option("--sfm-features", "sfm_features", "colmap: COLMAP's SIFT; prepare: import prepare's SIFT features and "
           "matches", choices=("colmap", "prepare")),
    Option("--refine-intrinsics", "refine_intrinsics", "let bundle adjustment refine the intrinsics (default: when "
           "prepare guessed them)", const=True),
    Option("--require-all", "require_all", "fail if any kept frame gets no SfM pose", const=True),
    Option("--drop-unregistered", "drop_unregistered",
           "drop kept frames without an SfM pose instead of interpolating their pose in time", const=True),
    Option("--min-registered", "min_registered", "fail if fewer than this fraction of kept frames register "
           "(default 0: never; at least 3 always)", metavar="FRACTION"),
    Option("--keep-sfm", "keep_sfm", "keep COLMAP's database and models in labels/initial/sfm/", const=True),
    Option("--threads", "threads", "COLMAP threads (-1: all cores); multi-threaded mapping differs slightly from "
           "run to run, 1 is reproducible"),
)


def _command(args) -> int:
    main(stage_config(LabelConfig, args, stage="label"), args.run, overwrite=args.overwrite, progress=not args.quiet)
    return 0


COMMAND = StageCommand(
    name="label", description="Write the initial weak pose labels of a prepared run's kept training frames as a COLMAP text model "
                "in RUN/labels/initial/, with labels.json (per-frame status) and, when ground truth is known, "
                "quality.json (errors after one Sim(3) alignment).",
    config=LabelConfig, options=OPTIONS, run=_command,
    positionals=(("run", dict(metavar="RUN", help="run directory made by `wscloc prepare`")),),
    overwrite_help="label a labelled run again (the later stages must then be rerun)",
)
register = COMMAND.register
