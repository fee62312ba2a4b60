"""Image features shared by the stages: luminance histograms, SIFT keypoints, matching between
two frames and epipolar verification, and the run directory's feature/match files.

Matching follows the classic recipe: OpenCV SIFT on the grayscale working-resolution image;
exact nearest neighbours (an exhaustive search, `match_descriptors`) on the descriptors; Lowe's ratio
test; a mutual nearest-neighbour check; robust estimation (OpenCV USAC, a RANSAC with local
optimisation, by default) of the epipolar constraint (an essential matrix in
normalised coordinates when the intrinsics are known, else a fundamental matrix in pixels).

Files (written by ``wscloc prepare``, read by the label and NeRF stages)::

    RUN/prepare/features.npz   names (N,) str                 kept training frames, frames.json order
                               kp_{i} (Ni, 2) float32         (x, y) pixels, working resolution,
                                                              OpenCV pixel-centre convention, as
                                                              observed (distorted if the camera
                                                              has distortion coefficients)
                               desc_{i} (Ni, 128) float32     SIFT descriptors (integer-valued)
                               scale_{i}, angle_{i} (Ni,)     keypoint size (px) and angle (deg)
    RUN/prepare/matches.npz    pairs (P, 2) int32             indices into names, earlier first:
                                                              adjacent kept frames of one sequence,
                                                              then (``--pairs``) other pairs
                               adjacent (P,) bool             pair p is two adjacent kept frames of
                                                              one sequence (absent: all are)
                               match_{p} (Mp, 2) int32        keypoint indices (into kp_{i}, kp_{j})
                                                              of the verified matches of pair p
                               putative (P,) int32            matches before verification
                                                              (ratio + mutual test)

Both load with ``numpy.load(..., allow_pickle=False)``; use `load_features` / `load_matches`.
"""

from __future__ import annotations

import contextlib
import zipfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .errors import WsclocError
from .geometry import pixels_to_normalised
from .io import atomic_save_npz
from .run_dir import RunDir

HISTOGRAM_BINS = 10
# distances computed at once when matching descriptors (a block of this many: 16-32 MB)
_MATCH_BLOCK = 4_000_000

# -- luminance histogram --------------------------------------------------------------------


def luminance_histogram(image: np.ndarray, bins: int = HISTOGRAM_BINS) -> np.ndarray:
    """Luminance histogram as integer percentages (DFNet's NeRF-H appearance input).

    image: (..., H, W, 3) RGB, uint8 (0..255) or float in [0, 1] (values outside are clipped).
    Y = 0.299 R + 0.587 G + 0.114 B on [0, 1], ``bins`` equal bins (the last one closed, so
    Y = 1 counts in it); each bin's share of the pixels times 100, rounded half to even (as
    ``torch.round``), so the entries are integers in 0..100 whose sum may differ from 100 by
    rounding.  Returns (..., bins) int64.
    """
    img = np.asarray(image)
    if img.ndim < 3 or img.shape[-1] != 3:
        raise ValueError(f"luminance_histogram expects (..., H, W, 3) RGB, got shape {img.shape}")
    if img.dtype == np.uint8:
        # Exact integer arithmetic: 1000 * 255 * Y = 299 R + 587 G + 114 B, so a pixel exactly on
        # a bin edge (grey 51 is Y = 0.2) lands in the upper bin, as numpy.histogram would put it.
        lum = img.astype(np.int64) @ np.array([299, 587, 114], dtype=np.int64)
        idx = np.minimum(lum * bins // 255000, bins - 1)
    elif np.issubdtype(img.dtype, np.floating):
        y = np.clip(img.astype(np.float64), 0.0, 1.0) @ np.array([0.299, 0.587, 0.114])
        # The float weights sum to 1 - 1e-16: a grey 0.5 must not fall into bin 4.
        idx = np.clip(np.floor(y * bins + 1e-9), 0, bins - 1).astype(np.int64)
    else:
        raise ValueError(f"luminance_histogram expects uint8 or float images, got {img.dtype}")
    lead = idx.shape[:-2]
    flat = idx.reshape(-1, idx.shape[-2] * idx.shape[-1])
    offsets = np.arange(flat.shape[0])[:, None] * bins
    counts = np.bincount((flat + offsets).ravel(), minlength=flat.shape[0] * bins).reshape(-1, bins)
    pct = np.rint(counts * 100.0 / flat.shape[1]).astype(np.int64)
    return pct.reshape(*lead, bins)


# -- SIFT -----------------------------------------------------------------------------------


@dataclass
class SiftConfig:
    """OpenCV SIFT detector settings (``cv2.SIFT_create``)."""

    max_keypoints: int = 2000  # the strongest by response; 0 keeps all
    n_octave_layers: int = 3
    # OpenCV divides it by n_octave_layers; 0.02 is COLMAP's default peak threshold (0.02 / 3) in
    # OpenCV units.  OpenCV's own 0.04 finds a third of the keypoints and about half the
    # verified matches on the degraded synthetic room at --every 5 and 10.
    contrast_threshold: float = 0.02
    edge_threshold: float = 10.0
    sigma: float = 1.6
    # Maps pixel x of the base octave to 2x exactly when upsampling, removing OpenCV's
    # half-pixel localisation bias (matters at our small working resolutions).
    precise_upscale: bool = True

    def __post_init__(self) -> None:
        if self.max_keypoints < 0:
            raise WsclocError(f"SIFT max_keypoints must be >= 0 (0 = all), got {self.max_keypoints}")
        if self.n_octave_layers < 1:
            raise WsclocError(f"SIFT n_octave_layers must be >= 1, got {self.n_octave_layers}")
        if not self.contrast_threshold >= 0 or not self.edge_threshold > 0 or not self.sigma > 0:
            raise WsclocError(
                f"SIFT thresholds must be contrast >= 0, edge > 0, sigma > 0; got {self.contrast_threshold}, "
                f"{self.edge_threshold}, {self.sigma}"
            )


@dataclass
class Keypoints:
    """SIFT keypoints of one image.

    xy: (N, 2) float32 pixel coordinates (x, y); descriptors: (N, 128) float32;
    scale: (N,) float32 keypoint diameter in pixels; angle: (N,) float32 degrees.
    """

    xy: np.ndarray
    descriptors: np.ndarray
    scale: np.ndarray
    angle: np.ndarray

    def __len__(self) -> int:
        return int(self.xy.shape[0])


def _to_gray_uint8(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.dtype != np.uint8:
        if not np.issubdtype(img.dtype, np.floating):
            raise ValueError(f"expected a uint8 or float image, got {img.dtype}")
        img = np.round(np.clip(img, 0.0, 1.0) * 255.0).astype(np.uint8)
    if img.ndim == 3 and img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    if img.ndim == 2:
        return img
    raise ValueError(f"expected an (H, W) or (H, W, 3) image, got shape {img.shape}")


def create_sift(config: SiftConfig | None = None):
    """A ``cv2.SIFT`` detector for ``config``; reuse it across images."""

    c = config or SiftConfig()
    return cv2.SIFT_create(
        nfeatures=c.max_keypoints, nOctaveLayers=c.n_octave_layers, contrastThreshold=c.contrast_threshold,
        edgeThreshold=c.edge_threshold, sigma=c.sigma, enable_precise_upscale=c.precise_upscale,
    )


def extract_sift(image: np.ndarray, config: SiftConfig | None = None, detector=None) -> Keypoints:
    """SIFT keypoints of an (H, W) gray or (H, W, 3) RGB image (uint8, or float in [0, 1]).

    Pass ``detector`` (from `create_sift`) to avoid rebuilding it per image.
    """
    gray = _to_gray_uint8(image)
    sift = detector if detector is not None else create_sift(config)
    kps, desc = sift.detectAndCompute(gray, None)
    n = len(kps)
    if n == 0 or desc is None:
        empty = np.zeros((0,), np.float32)
        return Keypoints(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32), empty, empty.copy())
    xy = np.array([k.pt for k in kps], dtype=np.float32).reshape(n, 2)
    scale = np.array([k.size for k in kps], dtype=np.float32)
    angle = np.array([k.angle for k in kps], dtype=np.float32)
    return Keypoints(xy, np.ascontiguousarray(desc, dtype=np.float32), scale, angle)


# -- matching -------------------------------------------------------------------------------


# Names of the OpenCV robust estimators `verify_matches` may use (cv2 constant names).
ROBUST_METHODS = {"ransac": "RANSAC", "usac_default": "USAC_DEFAULT", "usac_accurate": "USAC_ACCURATE",
                  "usac_magsac": "USAC_MAGSAC"}


@dataclass
class MatchConfig:
    """Descriptor matching and epipolar verification settings."""

    ratio: float = 0.8  # Lowe's ratio test: nearest / second-nearest distance below this
    mutual: bool = True  # keep a match only if each point is the other's nearest neighbour
    # RANSAC inlier threshold in working-resolution pixels (Sampson distance for E and F).
    ransac_threshold_px: float = 1.0
    ransac_confidence: float = 0.999
    ransac_max_iters: int = 2000
    # A pair with fewer verified matches than this is treated as unmatched (its few
    # "inliers" are more likely a chance model than the true geometry).
    min_inliers: int = 15
    # "auto": essential matrix when intrinsics are known, else fundamental; or force one.
    geometry: str = "auto"
    # OpenCV robust estimator: USAC "accurate" (local optimisation + graph-cut) keeps about 10 %
    # more true matches than plain RANSAC on our scenes at the same threshold and cost.
    robust_method: str = "usac_accurate"
    seed: int = 0  # OpenCV RNG seed, reset before each pair so results do not depend on order

    def __post_init__(self) -> None:
        if not 0.0 < self.ratio <= 1.0:
            raise WsclocError(f"match ratio must be in (0, 1], got {self.ratio}")
        if not self.ransac_threshold_px > 0:
            raise WsclocError(f"RANSAC threshold must be > 0 pixels, got {self.ransac_threshold_px}")
        if not 0.0 < self.ransac_confidence < 1.0:
            raise WsclocError(f"RANSAC confidence must be in (0, 1), got {self.ransac_confidence}")
        if self.ransac_max_iters < 1 or self.min_inliers < 0:
            raise WsclocError(
                f"RANSAC max iterations must be >= 1 and min inliers >= 0, got {self.ransac_max_iters}, "
                f"{self.min_inliers}"
            )
        if self.geometry not in ("auto", "essential", "fundamental"):
            raise WsclocError(f"geometry must be auto, essential or fundamental, got {self.geometry!r}")
        if self.robust_method not in ROBUST_METHODS:
            raise WsclocError(f"robust method must be one of {sorted(ROBUST_METHODS)}, got {self.robust_method!r}")


def _distance_dtype(*descs: np.ndarray):
    """float32 when it computes the squared distances exactly (integer-valued descriptors with
    squared norms at most 2^22: every product, sum and difference is then an integer below
    2^24), else float64.  OpenCV's SIFT descriptors are integers with norms about 512."""
    for d in descs:
        if len(d) and (not np.array_equal(d, np.rint(d)) or float(np.einsum("ij,ij->i", d, d).max()) > 2.0 ** 22):
            return np.float64
    return np.float32


def match_descriptors(desc1: np.ndarray, desc2: np.ndarray, ratio: float = 0.8, mutual: bool = True) -> np.ndarray:
    """Putative matches between two descriptor sets by exact nearest neighbours.

    desc1: (N1, D), desc2: (N2, D).  Keeps i -> j when j is i's nearest neighbour in desc2 and
    d(i, j) < ratio * d(i, second nearest); with ``mutual`` also i must be j's nearest
    neighbour in desc1.  Returns (M, 2) int32 index pairs (i, j), sorted by i.

    The search is exhaustive, on the matrix of squared distances (one matrix product per block
    of rows): in 128 dimensions a k-d tree visits most of its leaves anyway, and is 3-4x slower
    at a thousand keypoints.  SIFT descriptors are integer-valued, so their squared distances
    come out exact in float32 (`_distance_dtype`; float64 otherwise); the nearest and second
    nearest are two minimum passes, and the mutual check reads the same matrix's columns.
    """

    if len(desc1) == 0 or len(desc2) < 2:  # the ratio test needs a second neighbour
        return np.zeros((0, 2), np.int32)
    d1, d2 = np.asarray(desc1), np.asarray(desc2)
    dtype = _distance_dtype(d1, d2)
    d1, d2 = d1.astype(dtype, copy=False), d2.astype(dtype, copy=False)
    n1, n2 = np.einsum("ij,ij->i", d1, d1), np.einsum("ij,ij->i", d2, d2)
    first = np.empty(len(d1), np.int64)
    best = np.empty(len(d1))
    second = np.empty(len(d1))
    col_best = np.full(len(d2), np.inf)
    col_arg = np.zeros(len(d2), np.int64)
    rows = max(1, _MATCH_BLOCK // max(len(d2), 1))
    for a in range(0, len(d1), rows):
        blk = d1[a:a + rows]
        sq = blk @ d2.T
        sq *= -2.0
        sq += n1[a:a + len(blk), None]
        sq += n2[None, :]
        np.maximum(sq, 0.0, out=sq)
        r = np.arange(len(blk))
        arg = sq.argmin(1)
        first[a:a + len(blk)], best[a:a + len(blk)] = arg, sq[r, arg]
        if mutual:
            col = sq.argmin(0)
            val = sq[col, np.arange(len(d2))]
            better = val < col_best
            col_best[better], col_arg[better] = val[better], col[better] + a
        sq[r, arg] = np.inf
        second[a:a + len(blk)] = sq.min(1)
    keep = np.sqrt(best) < ratio * np.sqrt(second)
    i = np.nonzero(keep)[0]
    j = first[keep]
    if mutual and len(i):
        ok = col_arg[j] == i
        i, j = i[ok], j[ok]
    return np.stack([i, j], 1).astype(np.int32).reshape(-1, 2)


@dataclass
class VerifiedMatches:
    """Result of `match_pair`.

    matches: (M, 2) int32 verified keypoint index pairs; putative: (P, 2) int32 before
    verification; model: (3, 3) essential (normalised coordinates) or fundamental (pixels)
    matrix, or None; kind: "essential", "fundamental" or "" when no model was found.
    """

    matches: np.ndarray
    putative: np.ndarray
    model: np.ndarray | None
    kind: str


def verify_matches(
    xy1: np.ndarray, xy2: np.ndarray, matches: np.ndarray, config: MatchConfig | None = None,
    K1: np.ndarray | None = None, K2: np.ndarray | None = None, dist1=(), dist2=(),
) -> tuple[np.ndarray, np.ndarray | None, str]:
    """Keep the matches consistent with one epipolar geometry (RANSAC).

    xy1: (N1, 2), xy2: (N2, 2) pixel coordinates; matches: (M, 2) index pairs.  With K1 and K2
    (3, 3) (and optional OpenCV distortion coefficients) an essential matrix is fitted to
    undistorted normalised coordinates, the threshold converted from pixels by the mean focal
    length; without them a fundamental matrix in pixels.  Returns (inlier matches (Mi, 2)
    int32, model (3, 3) or None, kind).
    """

    c = config or MatchConfig()
    m = np.asarray(matches, dtype=np.int32).reshape(-1, 2)
    use_e = c.geometry == "essential" or (c.geometry == "auto" and K1 is not None and K2 is not None)
    if use_e and (K1 is None or K2 is None):
        raise ValueError("essential-matrix verification needs K1 and K2")
    need = 5 if use_e else 8
    none = (np.zeros((0, 2), np.int32), None, "")
    if len(m) < max(need, c.min_inliers):
        return none
    p1 = np.asarray(xy1, dtype=np.float64)[m[:, 0]]
    p2 = np.asarray(xy2, dtype=np.float64)[m[:, 1]]
    cv2.setRNGSeed(int(c.seed))
    kind = "essential" if use_e else "fundamental"
    if use_e:
        n1, n2 = pixels_to_normalised(p1, K1, dist1), pixels_to_normalised(p2, K2, dist2)
        focal = float(np.mean([K1[0, 0], K1[1, 1], K2[0, 0], K2[1, 1]]))

    def estimate(method):
        if use_e:
            return cv2.findEssentialMat(
                n1, n2, np.eye(3), method=method, prob=c.ransac_confidence,
                threshold=c.ransac_threshold_px / focal, maxIters=c.ransac_max_iters,
            )
        return cv2.findFundamentalMat(p1, p2, method, c.ransac_threshold_px, c.ransac_confidence, c.ransac_max_iters)

    method = getattr(cv2, ROBUST_METHODS[c.robust_method])
    try:
        model, mask = estimate(method)
    except cv2.error:
        # USAC raises an assertion on some near-degenerate sets (e.g. a nearly planar object
        # for F) where plain RANSAC still returns a consistent inlier set: fall back to it.
        if method == cv2.RANSAC:
            return none
        cv2.setRNGSeed(int(c.seed))
        try:
            model, mask = estimate(cv2.RANSAC)
        except cv2.error:
            return none
    if model is None or mask is None or model.shape[0] < 3:
        return none
    inl = mask.ravel().astype(bool)
    if inl.sum() < max(c.min_inliers, need):
        return none
    # findEssentialMat may return several stacked solutions; the mask belongs to the first.
    return m[inl], np.asarray(model[:3], dtype=np.float64), kind


def match_pair(
    kp1: Keypoints, kp2: Keypoints, config: MatchConfig | None = None,
    K1: np.ndarray | None = None, K2: np.ndarray | None = None, dist1=(), dist2=(),
) -> VerifiedMatches:
    """Ratio-test + mutual matches between two keypoint sets, then epipolar RANSAC."""
    c = config or MatchConfig()
    putative = match_descriptors(kp1.descriptors, kp2.descriptors, c.ratio, c.mutual)
    verified, model, kind = verify_matches(kp1.xy, kp2.xy, putative, c, K1, K2, dist1, dist2)
    return VerifiedMatches(verified, putative, model, kind)


# -- run directory files --------------------------------------------------------------------


def save_features(path: str | Path, names: list[str], keypoints: list[Keypoints]) -> None:
    """Write features.npz (see the module docstring) atomically."""
    if len(names) != len(keypoints):
        raise ValueError(f"{len(names)} names but {len(keypoints)} keypoint sets")
    arrays: dict[str, np.ndarray] = {"names": np.array(list(names), dtype=np.str_).reshape(-1)}
    for i, k in enumerate(keypoints):
        arrays[f"kp_{i}"] = np.asarray(k.xy, np.float32).reshape(-1, 2)
        arrays[f"desc_{i}"] = np.asarray(k.descriptors, np.float32).reshape(-1, 128)
        arrays[f"scale_{i}"] = np.asarray(k.scale, np.float32).reshape(-1)
        arrays[f"angle_{i}"] = np.asarray(k.angle, np.float32).reshape(-1)
    atomic_save_npz(path, **arrays)


def save_matches(path: str | Path, pairs: np.ndarray, matches: list[np.ndarray], putative: np.ndarray,
                 adjacent: np.ndarray | None = None) -> None:
    """Write matches.npz (see the module docstring) atomically.  ``adjacent`` (P,) bool
    marks the pairs of adjacent kept frames (default: all)."""
    pairs = np.asarray(pairs, np.int32).reshape(-1, 2)
    adjacent = np.ones(len(pairs), bool) if adjacent is None else np.asarray(adjacent, bool).reshape(-1)
    if len(matches) != len(pairs) or len(putative) != len(pairs) or len(adjacent) != len(pairs):
        raise ValueError(f"{len(pairs)} pairs but {len(matches)} match arrays, {len(putative)} counts and "
                         f"{len(adjacent)} adjacency flags")
    arrays = {"pairs": pairs, "putative": np.asarray(putative, np.int32).reshape(-1), "adjacent": adjacent}
    for p, m in enumerate(matches):
        arrays[f"match_{p}"] = np.asarray(m, np.int32).reshape(-1, 2)
    atomic_save_npz(path, **arrays)


def _npz_path(run, attr: str, filename: str) -> Path:
    if isinstance(run, RunDir):
        return getattr(run, attr)
    p = Path(run)
    if p.is_dir():
        return getattr(RunDir(p), attr)
    return p  # the file itself


@contextlib.contextmanager
def _open_npz(path: Path):
    """The open archive; an unreadable file, or an array it holds that is not plain data (an
    object array would need pickle), is a WsclocError naming it."""
    if not path.is_file():
        raise WsclocError(f"{path}: not found; run `wscloc prepare` first")
    try:
        z = np.load(path, allow_pickle=False)
    except Exception as e:  # zipfile.BadZipFile, ValueError, OSError
        raise WsclocError(f"{path}: cannot read ({e}); rerun `wscloc prepare`") from None
    with z:
        try:
            yield z
        except (ValueError, OSError, zipfile.BadZipFile) as e:
            raise WsclocError(f"{path}: cannot read ({e}); rerun `wscloc prepare`") from None


def load_features(run) -> dict:
    """Read RUN/prepare/features.npz.  ``run``: a RunDir, a run directory or the file.

    Returns {"names": list[str] (N), "keypoints": list of (Ni, 2) float32,
    "descriptors": list of (Ni, 128) float32, "scales": list of (Ni,) float32 or None,
    "angles": list of (Ni,) float32 or None, "index": {name: i}}.
    """
    path = _npz_path(run, "features_npz", "features.npz")
    with _open_npz(path) as z:
        if "names" not in z.files:
            raise WsclocError(f"{path}: no 'names' array; not a wscloc features file")
        names = [str(n) for n in z["names"]]
        out = {"names": names, "keypoints": [], "descriptors": [], "scales": [], "angles": []}
        for i in range(len(names)):
            try:
                kp, desc = z[f"kp_{i}"], z[f"desc_{i}"]
            except KeyError as e:
                raise WsclocError(f"{path}: missing array {e.args[0]} for frame {names[i]!r}") from None
            if kp.ndim != 2 or kp.shape[1] != 2 or desc.shape != (kp.shape[0], 128):
                raise WsclocError(
                    f"{path}: frame {names[i]!r} has kp shape {kp.shape} and desc shape {desc.shape}; "
                    f"expected (N, 2) and (N, 128)"
                )
            out["keypoints"].append(kp.astype(np.float32, copy=False))
            out["descriptors"].append(desc.astype(np.float32, copy=False))
            out["scales"].append(z[f"scale_{i}"] if f"scale_{i}" in z.files else None)
            out["angles"].append(z[f"angle_{i}"] if f"angle_{i}" in z.files else None)
    out["index"] = {n: i for i, n in enumerate(names)}
    return out


def load_matches(run, features: dict | None = None) -> dict:
    """Read RUN/prepare/matches.npz.  ``run``: a RunDir, a run directory or the file.

    Returns {"pairs": (P, 2) int32, "matches": list of (Mp, 2) int32, "putative": (P,) int32
    or None, "adjacent": (P,) bool}.  With ``features`` (from `load_features`) the indices are
    checked against it.
    """
    path = _npz_path(run, "matches_npz", "matches.npz")
    with _open_npz(path) as z:
        if "pairs" not in z.files:
            raise WsclocError(f"{path}: no 'pairs' array; not a wscloc matches file")
        pairs = z["pairs"].astype(np.int32).reshape(-1, 2)
        matches = []
        for p in range(len(pairs)):
            if f"match_{p}" not in z.files:
                raise WsclocError(f"{path}: missing array match_{p} for pair {p} {tuple(pairs[p])}")
            matches.append(z[f"match_{p}"].astype(np.int32).reshape(-1, 2))
        putative = z["putative"].astype(np.int32) if "putative" in z.files else None
        # files written before other pairs were matched hold adjacent pairs only
        adjacent = z["adjacent"].astype(bool).reshape(-1) if "adjacent" in z.files else np.ones(len(pairs), bool)
        if len(adjacent) != len(pairs):
            raise WsclocError(f"{path}: {len(adjacent)} adjacency flags for {len(pairs)} pairs")
    if features is not None:
        n = len(features["names"])
        for p, (i, j) in enumerate(pairs):
            if not (0 <= i < n and 0 <= j < n):
                raise WsclocError(f"{path}: pair {p} = ({i}, {j}) indexes outside the {n} feature frames")
            m = matches[p]
            if len(m) and (m[:, 0].max() >= len(features["keypoints"][i]) or m[:, 1].max() >= len(features["keypoints"][j])
                           or m.min() < 0):
                raise WsclocError(f"{path}: pair {p} has keypoint indices outside frames {i} / {j}")
    return {"pairs": pairs, "matches": matches, "putative": putative, "adjacent": adjacent}
