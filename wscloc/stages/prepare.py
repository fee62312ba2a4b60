"""Stage 1, ``wscloc prepare DATA RUN``: the sparse subset, time codes, histograms and matches.

From a dataset (any format `wscloc.formats.load_scene` reads) it writes, atomically, a new run
directory (layout in `wscloc.run_dir`):

* the kept training frames (every K-th frame of each training sequence, the first included,
  `wscloc.scene.subsample`) and the whole test split (a dataset without one, such as a
  folder of photos or a video, gets a held-out one: `with_evaluation_split`), resized with ``cv2.INTER_AREA`` to the
  working resolution, as PNG in RUN/prepare/images/, with their intrinsics scaled to match;
* RUN/prepare/frames.json: one `RunFrame` per frame -- training frames first, then test
  frames, each split by sequence (in the dataset's order) and time -- keeping each frame's
  original time index within its sequence (so time codes are comparable across K) and its
  10-bin luminance histogram (`wscloc.features.luminance_histogram` on the working image);
* RUN/prepare/features.npz and matches.npz: SIFT on every kept training frame, matched between
  adjacent kept frames of the same sequence and verified epipolarly (`wscloc.features`); with
  ``--pairs all`` (the default ``auto`` when at most 80 frames are kept) also every other pair
  of kept frames, within and across sequences, keeping those with at least 30 verified matches
  (repeated texture verifies false pairs below that): these tie separate
  sequences together for the NeRF stage's match losses (the pose stage's inter-frame loss
  uses the adjacent pairs only, as the paper does);
* RUN/prepare/config.json (the `PrepareConfig` it ran with), summary.json (counts, timings,
  warnings) and RUN/run.json.

Working resolution (one rule for every frame, from its own dataset size): ``--width`` and/or
``--height`` (one alone keeps the aspect ratio), or ``--downscale F`` (size / F, rounded), or by
default the dataset size if it is at most ``--max-width`` (320) pixels wide, else scaled to
that width (7-Scenes 640x480 -> 320x240; the paper used 160x120 for its NeRF: the NeRF stage
may downscale further).  320 px keeps enough SIFT keypoints for SfM on 7-Scenes-like images
while staying CPU-friendly.
"""

from __future__ import annotations

import hashlib
import os
import re
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from ..config import Option, StageCommand, config_from_dict, stage_config
from ..errors import WsclocError
from ..features import (
    MatchConfig,
    SiftConfig,
    create_sift,
    extract_sift,
    luminance_histogram,
    match_pair,
    save_features,
    save_matches,
)
from ..formats import load_scene
from ..formats.common import IMAGE_SUFFIXES
from ..io import atomic_directory, atomic_write_json, image_size, read_image, read_json
from ..run_dir import CONFIG_JSON, RUN_JSON, SUMMARY_JSON, RunDir, RunFrame, dataset_fingerprint
from ..scene import Frame, Scene, subsample

PAIR_MODES = ("auto", "adjacent", "all")


@dataclass
class PrepareConfig:
    """Everything `prepare` needs besides the paths; saved to RUN/prepare/config.json."""

    data: str | None = None  # the dataset (any format `wscloc.formats.load_scene` reads)
    every: int = 1  # keep every K-th training frame per sequence (1, 5, 10: the paper's 100/20/10 %)
    width: int | None = None  # working width in pixels (with or without height)
    height: int | None = None  # working height in pixels
    downscale: float | None = None  # working size = dataset size / downscale
    max_width: int = 320  # default rule: downscale only images wider than this
    format: str | None = None  # dataset format for load_scene; None detects it
    # photos / video without a calibration: a field of view or a focal length (else EXIF, else a guess)
    fov_deg: float | None = None  # horizontal field of view, degrees
    focal_px: float | None = None  # fx = fy in pixels at the dataset's image size
    # video: frames kept per second, or about num_frames over the clip; at most max_frames
    fps: float | None = None
    num_frames: int | None = None
    max_frames: int | None = None
    # A dataset without a test split: the frame midway between two kept frames of a sequence,
    # in every K-th such gap, is held out as the evaluation split (0: none).
    holdout_every: int = 1
    threads: int = 0  # OpenCV threads; 0 = every CPU core of this process
    pairs: str = "auto"  # adjacent | all | auto (all when at most all_pairs_max_frames are kept)
    all_pairs_max_frames: int = 80
    # Other pairs have no temporal prior, and repeated texture verifies false ones: on the room
    # scene 21 of 189 verified other pairs at 10 % had the wrong geometry, all with 15-29 matches;
    # on the 7-Scenes stairs sample 3 of 5, with 16-18.  None at 30 or more.
    other_pairs_min_inliers: int = 30
    sift: SiftConfig = field(default_factory=SiftConfig)
    match: MatchConfig = field(default_factory=MatchConfig)

    def __post_init__(self) -> None:
        if isinstance(self.sift, dict):
            self.sift = SiftConfig(**self.sift)
        if isinstance(self.match, dict):
            self.match = MatchConfig(**self.match)
        if isinstance(self.every, bool) or not isinstance(self.every, (int, np.integer)) or self.every < 1:
            raise WsclocError(f"--every must be a positive integer, got {self.every!r}")
        for name in ("width", "height"):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, (int, np.integer)) or v < 1):
                raise WsclocError(f"--{name} must be a positive integer number of pixels, got {v!r}")
        if self.downscale is not None:
            if not self.downscale > 0 or not np.isfinite(self.downscale):
                raise WsclocError(f"--downscale must be a positive factor, got {self.downscale!r}")
            if self.width is not None or self.height is not None:
                raise WsclocError("give either --downscale or --width/--height, not both")
        if not isinstance(self.max_width, (int, np.integer)) or self.max_width < 1:
            raise WsclocError(f"--max-width must be a positive integer, got {self.max_width!r}")
        if self.threads < 0:
            raise WsclocError(f"--threads must be >= 0 (0 = all cores), got {self.threads}")
        if self.other_pairs_min_inliers < 0:
            raise WsclocError(f"other_pairs_min_inliers must be >= 0, got {self.other_pairs_min_inliers}")
        if isinstance(self.holdout_every, bool) or not isinstance(self.holdout_every, (int, np.integer)) \
                or self.holdout_every < 0:
            raise WsclocError(f"--holdout-every must be an integer >= 0, got {self.holdout_every!r}")
        if self.pairs not in PAIR_MODES:
            raise WsclocError(f"--pairs must be one of {', '.join(PAIR_MODES)}, got {self.pairs!r}")

    def match_all_pairs(self, n_kept: int) -> bool:
        """Whether every pair of the ``n_kept`` kept frames is matched, not only adjacent ones."""
        return self.pairs == "all" or (self.pairs == "auto" and n_kept <= self.all_pairs_max_frames)

    def working_size(self, width: int, height: int) -> tuple[int, int]:
        """Working (width, height) for a dataset image of ``width`` x ``height``."""
        if self.width is not None and self.height is not None:
            return int(self.width), int(self.height)
        if self.width is not None:
            return int(self.width), max(1, round(height * self.width / width))
        if self.height is not None:
            return max(1, round(width * self.height / height)), int(self.height)
        if self.downscale is not None:
            return max(1, round(width / self.downscale)), max(1, round(height / self.downscale))
        if width <= self.max_width:
            return int(width), int(height)
        return int(self.max_width), max(1, round(height * self.max_width / width))

    def load_scene(self) -> Scene:
        """The dataset at ``data``, read with this config's format and input options."""
        if not self.data:
            raise WsclocError("prepare: no dataset given (PrepareConfig.data)")
        return load_scene(self.data, self.format, fov_deg=self.fov_deg, focal_px=self.focal_px, fps=self.fps,
                          num_frames=self.num_frames, max_frames=self.max_frames)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "PrepareConfig":
        return config_from_dict(cls, d, "prepare config")


def safe_image_names(names: list[str]) -> list[str]:
    """File names (without suffix) for frame names, safe on every file system and unique even
    where the file system ignores case: path separators become "_", any character outside
    [A-Za-z0-9._-] becomes "_", an image suffix is dropped, clashes get "-2", "-3", ..."""
    out: list[str] = []
    taken: set[str] = set()
    for name in names:
        base = name
        if base.lower().endswith(IMAGE_SUFFIXES):
            base = base[: base.rfind(".")]
        base = re.sub(r"[^A-Za-z0-9._-]", "_", base.replace("\\", "/").strip("/").replace("/", "_"))
        base = base.lstrip(".") or "frame"
        if len(base) > 150:  # keep well below common 255-byte limits

            base = base[:140] + "-" + hashlib.sha1(name.encode()).hexdigest()[:8]
        cand, k = base, 1
        while cand.lower() in taken:
            k += 1
            cand = f"{base}-{k}"
        taken.add(cand.lower())
        out.append(cand)
    return out


def intrinsics_known(scene: Scene) -> bool:
    """False when the reader guessed the intrinsics (a folder of photos or a video without a
    calibration, EXIF or --fov-deg / --focal-px marks ``scene.extra["intrinsics_guessed"]``):
    then matches are verified with a fundamental matrix, which does not depend on them."""
    return not (scene.extra or {}).get("intrinsics_guessed", False)


def with_evaluation_split(scene: Scene, every: int, holdout_every: int) -> tuple[Scene, str]:
    """The kept training frames (`subsample`) and the evaluation split, with what that split is.

    A dataset's own test split is kept whole.  Without one, the frame midway between two kept
    frames of a training sequence (position ``every // 2`` of the gap), in every
    ``holdout_every``-th gap, becomes a test frame: frames the training never sees, from the
    same capture."""
    kept = subsample(scene, every)
    if scene.test:
        return kept, "the dataset's test split"
    if every < 2 or holdout_every < 1:
        why = "every frame is kept" if every < 2 else "--holdout-every 0"
        return kept, f"none ({why}; the dataset has no test split)"
    held: list[Frame] = []
    for seq in scene.sequences("train").values():
        held += [replace(f, split="test") for k, f in enumerate(seq)
                 if k % every == every // 2 and (k // every) % holdout_every == 0]
    if not held:
        return kept, "none (no frame lies between two kept frames)"
    names = {f.name for f in held}
    frames = [f for f in kept.frames if f.name not in names] + held
    gap = "each gap" if holdout_every == 1 else f"every {holdout_every}th gap"
    return replace(kept, frames=frames), (f"held out: the frame midway between two kept frames in {gap} "
                                          f"({len(held)} frames never trained on)")


def _ordered(scene: Scene) -> tuple[list[Frame], list[Frame]]:
    """Training and test frames, each grouped by sequence and sorted by time."""
    train = [f for seq in scene.sequences("train").values() for f in seq]
    test = [f for seq in scene.sequences("test").values() for f in seq]
    return train, test


def _check_sizes(frames: list[Frame]) -> dict[str, tuple[int, int]]:
    """Dataset (width, height) of every frame, from the file headers; one size per sequence
    and the intrinsics must describe that size."""

    sizes: dict[str, tuple[int, int]] = {}
    first_of_seq: dict[str, Frame] = {}
    for f in frames:
        size = image_size(f.image_path)
        sizes[f.name] = size
        ref = first_of_seq.setdefault(f.sequence, f)
        if size != sizes[ref.name]:
            w0, h0 = sizes[ref.name]
            raise WsclocError(
                f"sequence {f.sequence!r} mixes image sizes: {ref.image_path} is {w0}x{h0} but "
                f"{f.image_path} is {size[0]}x{size[1]}; every frame of a sequence must have one size"
            )
        intr = f.intrinsics
        if (intr.width, intr.height) != size:
            raise WsclocError(
                f"{f.image_path}: image is {size[0]}x{size[1]} but its intrinsics describe a "
                f"{intr.width}x{intr.height} camera"
            )
    return sizes


def _check_run_path(run_path: Path, data_path: Path | None, overwrite: bool) -> None:
    if run_path.exists() and (not run_path.is_dir() or any(run_path.iterdir())):
        if not overwrite:
            raise WsclocError(f"{run_path}: already exists and is not empty; choose another RUN or pass --overwrite")
        if not run_path.is_dir() or not (run_path / RUN_JSON).is_file():
            raise WsclocError(
                f"{run_path}: exists and is not a wscloc run directory (no run.json); refusing to overwrite it"
            )
    if data_path is not None:
        d, r = data_path.resolve(), run_path.resolve()
        if d == r or r in d.parents:
            raise WsclocError(f"{run_path}: the run directory must not contain the dataset {data_path}")


def main(config: PrepareConfig, run: str | Path | RunDir, *, overwrite: bool = False, progress: bool = True,
         verbose: bool = True) -> dict:
    """Load the dataset at ``config.data`` and write a new run directory at ``run`` (run.json
    records the dataset's absolute path).

    An existing non-empty ``run`` is an error unless ``overwrite`` (then it must be a run
    directory; it is replaced only when the new one is complete).  Returns the summary
    (RUN/prepare/summary.json).
    """
    if not config.data:
        raise WsclocError("prepare: no dataset given (PrepareConfig.data)")
    data_path = Path(config.data)
    run_path = run.path if isinstance(run, RunDir) else Path(run)
    _check_run_path(run_path, data_path, overwrite)  # before loading: fail fast
    scene = config.load_scene()
    prepare_scene(scene, run_path, config, data=str(data_path.resolve()), overwrite=overwrite, progress=progress,
                  verbose=verbose)
    return read_json(RunDir(run_path).prepare_summary_json)


def prepare_scene(
    scene: Scene, run_path: str | Path, config: PrepareConfig | None = None, *, data: str = "",
    overwrite: bool = False, progress: bool = True, verbose: bool = True,
) -> RunDir:
    """`prepare` for an already loaded scene; ``data`` is recorded in run.json."""

    config = config or PrepareConfig()
    run_path = Path(run_path)
    _check_run_path(run_path, Path(data) if data else None, overwrite)

    kept_scene, test_split = with_evaluation_split(scene, config.every, config.holdout_every)
    train, test = _ordered(kept_scene)
    warnings: list[str] = []
    all_train = scene.sequences("train")
    kept_per_seq = {s: len(fr) for s, fr in kept_scene.sequences("train").items()}
    for seq, n in kept_per_seq.items():
        if n < 2:
            warnings.append(
                f"training sequence {seq!r} keeps {n} frame at --every {config.every} "
                f"({len(all_train[seq])} frames): it has no adjacent pair to match"
            )
    frames = train + test
    sizes = _check_sizes(frames)
    stems = safe_image_names([f.name for f in frames])
    use_e = config.match.geometry == "essential" or (config.match.geometry == "auto" and intrinsics_known(scene))

    old_threads = cv2.getNumThreads()
    cv2.setNumThreads(config.threads or (len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1))
    try:
        with atomic_directory(run_path, overwrite=overwrite) as tmp:
            summary = _build(tmp, frames, train, sizes, stems, config, use_e, progress)
            n_pairs, n_unmatched = summary["pairs"], summary["unmatched_pairs"]
            if n_pairs and n_unmatched * 2 > n_pairs:
                w, h = summary["working_sizes"][0]
                warnings.append(
                    f"{n_unmatched} of {n_pairs} adjacent pairs have fewer than {config.match.min_inliers} verified "
                    f"matches (median {summary['keypoints_per_frame'].get('median', 0):.0f} SIFT keypoints per frame "
                    f"at {w}x{h}): try a larger working size, a smaller --every or a lower --contrast-threshold"
                )
            summary.update(
                data=data, source_format=scene.source_format, warnings=warnings, test_split=test_split,
                intrinsics=(scene.extra or {}).get("intrinsics", "from the dataset"),
                intrinsics_guessed=bool((scene.extra or {}).get("intrinsics_guessed", False)),
                kept_per_sequence=kept_per_seq, test_frames=len(test),
                test_per_sequence={s: len(fr) for s, fr in kept_scene.sequences("test").items()},
            )
            atomic_write_json(tmp / "prepare" / CONFIG_JSON, config.to_dict())
            atomic_write_json(tmp / "prepare" / SUMMARY_JSON, summary)
            RunDir.write_run_json(tmp, data, dataset_fingerprint(data) if data and Path(data).exists() else None)
    finally:
        cv2.setNumThreads(old_threads)
    if verbose:
        for w in warnings:
            print(f"wscloc prepare: warning: {w}", file=sys.stderr)
        print(format_summary(summary))
    return RunDir(run_path)


def _build(tmp: Path, frames, train, sizes, stems, config: PrepareConfig, use_e: bool, progress: bool) -> dict:
    rd = RunDir(tmp)
    rd.images_dir.mkdir(parents=True)
    detector = create_sift(config.sift)
    train_names = {f.name for f in train}
    run_frames: list[RunFrame] = []
    keypoints = []
    t_io = t_sift = 0.0
    for f, stem in tqdm(list(zip(frames, stems)), desc="prepare: frames", unit="frame", disable=not progress):
        t0 = time.perf_counter()
        rgb = read_image(f.image_path)
        w0, h0 = sizes[f.name]
        if rgb.shape[:2] != (h0, w0):
            raise WsclocError(f"{f.image_path}: decoded size {rgb.shape[1]}x{rgb.shape[0]} differs from its header {w0}x{h0}")
        w, h = config.working_size(w0, h0)
        if (w, h) != (w0, h0):
            rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
        _write_png(rd.images_dir / f"{stem}.png", rgb)
        run_frames.append(RunFrame(
            name=f.name, image=f"{stem}.png", sequence=f.sequence, time_index=int(f.time_index), split=f.split,
            intrinsics=f.intrinsics.scaled(w, h), histogram=luminance_histogram(rgb).tolist(),
            gt_c2w=f.gt_c2w, input_c2w=f.input_c2w,
        ))
        t1 = time.perf_counter()
        t_io += t1 - t0
        if f.name in train_names:
            keypoints.append(extract_sift(rgb, detector=detector))
            t_sift += time.perf_counter() - t1

    # Adjacent kept frames of one sequence (`train` is grouped by sequence and time-sorted), kept
    # even without matches; then every other pair when asked, kept only when it verifies.
    n = len(train)
    adjacent = [(i, i + 1) for i in range(n - 1) if train[i].sequence == train[i + 1].sequence]
    others = []
    if config.match_all_pairs(n):
        adj = set(adjacent)
        others = [(i, j) for i in range(n) for j in range(i + 1, n) if (i, j) not in adj]
    pairs, matches, putative, is_adjacent = [], [], [], []
    t0 = time.perf_counter()
    for k, (i, j) in enumerate(tqdm(adjacent + others, desc="prepare: pairs", unit="pair", disable=not progress)):
        a, b = run_frames[i].intrinsics, run_frames[j].intrinsics
        kw = dict(K1=a.K, K2=b.K, dist1=a.dist, dist2=b.dist) if use_e else {}
        res = match_pair(keypoints[i], keypoints[j], config.match, **kw)
        if k >= len(adjacent) and len(res.matches) < max(config.other_pairs_min_inliers, 1):
            continue
        pairs.append((i, j))
        matches.append(res.matches)
        putative.append(len(res.putative))
        is_adjacent.append(k < len(adjacent))
    t_match = time.perf_counter() - t0

    save_features(rd.features_npz, [f.name for f in train], keypoints)
    save_matches(rd.matches_npz, np.array(pairs, np.int32).reshape(-1, 2), matches, np.array(putative, np.int32),
                 np.array(is_adjacent, bool))
    atomic_write_json(rd.frames_json, {"frames": [fr.to_dict() for fr in run_frames]})

    n_kp = [len(k) for k in keypoints]
    n_m = [len(m) for m, a in zip(matches, is_adjacent) if a]
    n_other = [len(m) for m, a in zip(matches, is_adjacent) if not a]
    cross = sum(1 for (i, j), a in zip(pairs, is_adjacent) if not a and train[i].sequence != train[j].sequence)
    sizes_out = sorted({(fr.intrinsics.width, fr.intrinsics.height) for fr in run_frames})
    return {
        "train_frames": len(train),
        "working_sizes": [list(s) for s in sizes_out],
        "geometry": "essential" if use_e else "fundamental",
        "robust_method": config.match.robust_method,
        "keypoints_per_frame": _stats(n_kp),
        "pairs": len(adjacent),
        "putative_per_pair": _stats([p for p, a in zip(putative, is_adjacent) if a]),
        "matches_per_pair": _stats(n_m),
        "unmatched_pairs": int(sum(1 for m in n_m if m == 0)),
        "other_pairs_tried": len(others),
        "other_pairs_matched": len(n_other),
        "other_pairs_min_inliers": config.other_pairs_min_inliers,
        "cross_sequence_pairs_matched": int(cross),
        "matches_per_other_pair": _stats(n_other),
        "seconds": {"images": round(t_io, 3), "sift": round(t_sift, 3), "matching": round(t_match, 3)},
    }


def _write_png(path: Path, rgb: np.ndarray) -> None:
    """8-bit RGB PNG via OpenCV: about 3x faster than PIL at its default compression, which
    matters for thousands of frames.  The run directory is already a temporary one, renamed
    into place at the end, so a plain write is as safe as an atomic one here."""

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    if not ok:
        raise WsclocError(f"{path}: OpenCV could not encode the image")
    path.write_bytes(buf.tobytes())


def _stats(values) -> dict:
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return {"n": 0}
    return {"n": int(v.size), "min": int(v.min()), "median": float(np.median(v)), "max": int(v.max())}


def format_summary(s: dict) -> str:
    """A few human-readable lines from the summary dict `prepare` writes."""
    seqs = ", ".join(f"{k}: {v}" for k, v in s["kept_per_sequence"].items())
    kp, mp = s["keypoints_per_frame"], s["matches_per_pair"]
    sizes = ", ".join(f"{w}x{h}" for w, h in s["working_sizes"])
    lines = [
        f"kept {s['train_frames']} training frames ({seqs}); {s['test_frames']} test frames; working size {sizes}",
    ]
    if kp.get("n"):
        lines.append(f"SIFT keypoints per frame: median {kp['median']:.0f}, min {kp['min']}, max {kp['max']}")
    if mp.get("n"):
        lines.append(
            f"{s['pairs']} adjacent pairs, verified matches per pair ({s['geometry']} matrix, {s['robust_method']}): median "
            f"{mp['median']:.0f}, min {mp['min']}, max {mp['max']}; {s['unmatched_pairs']} unmatched"
        )
    else:
        lines.append("no adjacent pairs to match")
    if s.get("other_pairs_tried"):
        mo = s["matches_per_other_pair"]
        extra = f", median {mo['median']:.0f}" if mo.get("n") else ""
        lines.append(f"other pairs: {s['other_pairs_matched']} of {s['other_pairs_tried']} kept (at least "
                     f"{s.get('other_pairs_min_inliers', 30)} verified matches{extra}), "
                     f"{s['cross_sequence_pairs_matched']} of them across sequences")
    if s.get("test_split"):
        lines.append(f"evaluation split: {s['test_split']}")
    if s.get("intrinsics_guessed"):
        lines.append(f"intrinsics {s['intrinsics']}: the label stage lets SfM refine them (give --fov-deg or "
                     f"--focal-px if you know them)")
    sec = s["seconds"]
    lines.append(f"time: images {sec['images']:.1f} s, SIFT {sec['sift']:.1f} s, matching {sec['matching']:.1f} s")
    return "\n".join(lines)


# -- command line ---------------------------------------------------------------------------

OPTIONS = (
    Option("--every", "every", "keep every K-th training frame of each sequence (5 / 10 = 20 / 10 %)", metavar="K"),
    Option("--format", "format", "dataset format (default: detect)"),
    Option("--fov-deg", "fov_deg", "photos / video: horizontal field of view in degrees (default: EXIF focal, "
           "else a guess of 60 that SfM then refines)", type=float, metavar="DEG"),
    Option("--focal-px", "focal_px", "photos / video: focal length in pixels at the dataset's size (fx = fy)",
           type=float, metavar="PX"),
    Option("--fps", "fps", "video: frames kept per second of video", type=float),
    Option("--num-frames", "num_frames", "video: keep about N frames spread over the clip (default 100; not with "
           "--fps)", type=int, metavar="N"),
    Option("--max-frames", "max_frames", "video: keep at most N frames", type=int, metavar="N"),
    Option("--holdout-every", "holdout_every", "data without a test split: hold out the frame midway between two "
           "kept frames in every K-th gap for evaluation (0: none)", metavar="K"),
    Option("--width", "width", "working width in pixels (alone: keep the aspect ratio)", type=int),
    Option("--height", "height", "working height in pixels (alone: keep the aspect ratio)", type=int),
    Option("--downscale", "downscale", "working size = dataset size / F", type=float, metavar="F"),
    Option("--max-width", "max_width", "without --width/--height/--downscale: downscale images wider than this"),
    Option("--pairs", "pairs", "frame pairs to match: adjacent kept frames of a sequence, or all pairs (within and "
           f"across sequences); auto = all when at most {PrepareConfig.all_pairs_max_frames} frames are kept",
           choices=PAIR_MODES),
    Option("--threads", "threads", "OpenCV threads (0: all cores)"),
    Option("--max-keypoints", "sift.max_keypoints", "SIFT keypoints kept per frame, strongest first; 0 = all"),
    Option("--contrast-threshold", "sift.contrast_threshold", "SIFT contrast threshold (OpenCV units)"),
    Option("--ratio", "match.ratio", "Lowe ratio test threshold"),
    Option("--no-mutual", "match.mutual", "skip the mutual nearest-neighbour check", const=False),
    Option("--ransac-threshold", "match.ransac_threshold_px", "epipolar RANSAC threshold in working-resolution pixels"),
    Option("--min-inliers", "match.min_inliers", "pairs with fewer verified matches count as unmatched"),
    Option("--geometry", "match.geometry", "verification model (auto: the essential matrix when intrinsics are known)",
           choices=("auto", "essential", "fundamental")),
    Option("--robust-method", "match.robust_method", "OpenCV robust estimator",
           choices=("ransac", "usac_default", "usac_accurate", "usac_magsac")),
)


def _command(args) -> int:
    config = stage_config(PrepareConfig, args, base={"data": args.data}, stage="prepare")
    main(config, args.run, overwrite=args.overwrite, progress=not args.quiet)
    print(f"wrote {args.run}")
    return 0


COMMAND = StageCommand(
    name="prepare", description=(
        "Keep every K-th training frame of each sequence and the whole test split, resize them to the "
        "working resolution, compute luminance histograms, SIFT features and verified matches between "
        "adjacent kept frames (and, for small sets, all other pairs), and write them to a new run directory RUN."
    ),
    config=PrepareConfig, options=OPTIONS, run=_command,
    positionals=(
        ("data", dict(metavar="DATA", help="dataset: 7-Scenes, Cambridge, COLMAP model, transforms.json, image folder")),
        ("run", dict(metavar="RUN", help="run directory to create")),
    ),
    overwrite_help="replace an existing run directory (when the new one is complete)",
)
register = COMMAND.register
