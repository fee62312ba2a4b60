"""Stage 1 (`wscloc prepare`) and the feature toolkit it uses (wscloc.features)."""

from __future__ import annotations

import functools
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from wscloc.cli import main
from wscloc.errors import WsclocError
from wscloc.features import (
    MatchConfig,
    extract_sift,
    load_features,
    load_matches,
    luminance_histogram,
    match_descriptors,
    match_pair,
    save_matches,
)
from wscloc.geometry.camera import Intrinsics, pixel_to_ray
from wscloc.geometry.twoview import epipolar_distances, fundamental_from_poses, sampson_distances
from wscloc.io import atomic_save_npz, read_image, write_image
from wscloc.run_dir import RunDir
from wscloc.scene import Frame, Scene
from wscloc.stages.prepare import PrepareConfig, main as prepare_main, prepare_scene, safe_image_names
from wscloc.synth import render

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
STAIRS = SHARED_DATA / "7scenes_stairs_mini"


# -- a constructed scene: three textured planes (floor, back and left wall), ray-cast -------

def _texture(seed: int, size: int = 512) -> np.ndarray:
    """Multi-scale smooth noise, (size, size, 3) float in [0, 1]: rich in SIFT blobs."""
    rng = np.random.default_rng(seed)
    tex = np.zeros((size, size, 3))
    for cells, weight in ((8, 1.0), (32, 0.6), (96, 0.4)):
        small = rng.uniform(0, 1, (cells, cells, 3))
        tex += weight * cv2.resize(small, (size, size), interpolation=cv2.INTER_CUBIC)
    tex -= tex.min()
    return tex / tex.max()


PLANES = [  # (normal, offset d with n.X = d, in-plane axes u, v, texture seed)
    (np.array([0.0, 0.0, 1.0]), 4.0, np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), 1),  # back wall z = 4
    (np.array([0.0, 1.0, 0.0]), 1.0, np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), 2),  # floor y = 1 (y down)
    (np.array([1.0, 0.0, 0.0]), -1.5, np.array([0, 0, 1.0]), np.array([0, 1.0, 0]), 3),  # left wall x = -1.5
]
TEXTURES = {}


def render_planes(K: np.ndarray, c2w: np.ndarray, width: int, height: int) -> np.ndarray:
    """Ray-cast the three planes: (H, W, 3) uint8.  Texture period 3 m, 512 px."""
    uv = np.stack(np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64)), -1)
    o, d = pixel_to_ray(uv, K, c2w)
    best_t = np.full((height, width), np.inf)
    out = np.zeros((height, width, 3))
    for n, off, au, av, seed in PLANES:
        tex = TEXTURES.setdefault(seed, _texture(seed).astype(np.float32))
        denom = d @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (off - o @ n) / denom
        hit = (t > 0) & (t < best_t)
        X = o + t[..., None] * d
        s = ((X @ au) / 3.0 % 1.0) * 512
        r = ((X @ av) / 3.0 % 1.0) * 512
        col = cv2.remap(tex, s.astype(np.float32), r.astype(np.float32), cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        out[hit] = col[hit]
        best_t[hit] = t[hit]
    return np.round(out * 255).astype(np.uint8)


def _pose(tx=0.0, ty=0.0, tz=0.0, yaw_deg=0.0) -> np.ndarray:
    a = np.radians(yaw_deg)
    c2w = np.eye(4)
    c2w[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    c2w[:3, 3] = [tx, ty, tz]
    return c2w


INTR = Intrinsics(320, 240, 260.0, 260.0, 159.5, 119.5)


# -- histogram -----------------------------------------------------------------------------

def test_histogram_matches_hand_computed_percentages():
    img = np.zeros((10, 10, 3), np.uint8)  # 100 px: 30 black (Y = 0, bin 0) ...
    flat = img.reshape(100, 3)
    flat[30:50] = 255  # 20 white: Y = 1 -> last bin (closed)
    flat[50:60] = (255, 0, 0)  # 10 red: Y = 0.299 -> bin 2
    flat[60:75] = (0, 255, 0)  # 15 green: Y = 0.587 -> bin 5
    flat[75:80] = (0, 0, 255)  # 5 blue: Y = 0.114 -> bin 1
    flat[80:100] = (140, 140, 140)  # 20 grey: Y = 0.549 -> bin 5
    expected = [30, 5, 10, 0, 0, 35, 0, 0, 0, 20]
    np.testing.assert_array_equal(luminance_histogram(img), expected)
    # The same image as float in [0, 1] gives the same histogram; a batch gives one per image.
    np.testing.assert_array_equal(luminance_histogram(img.astype(np.float32) / 255), expected)
    batch = np.stack([img, np.full_like(img, 255)])
    np.testing.assert_array_equal(luminance_histogram(batch), [expected, [0] * 9 + [100]])


def test_histogram_rounds_each_bin():
    # Three equal thirds: 33.33 % each, rounded per bin (so the sum is 99, as DFNet's).
    img = np.zeros((1, 3, 3), np.uint8)
    img[0, 0], img[0, 1], img[0, 2] = 10, 128, 250  # bins 0, 5, 9
    assert luminance_histogram(img).tolist() == [33, 0, 0, 0, 0, 33, 0, 0, 0, 33]
    # Bin edges: Y just below 0.1 is bin 0, at 0.1 bin 1 (as numpy.histogram on [0, 1]).
    y = np.array([0.0999, 0.1, 0.5, 0.9999, 1.0])
    img = np.repeat(y[None, :, None], 3, axis=2)
    np.testing.assert_array_equal(
        luminance_histogram(img), np.round(np.histogram(y, bins=10, range=(0, 1))[0] * 100 / 5)
    )
    # uint8 grey 51 is exactly Y = 0.2: the upper bin; 50 is below it.
    grey = np.array([[[51, 51, 51], [50, 50, 50]]], np.uint8)
    assert luminance_histogram(grey).tolist() == [0, 50, 50, 0, 0, 0, 0, 0, 0, 0]


# -- matching and verification ---------------------------------------------------------------

@functools.lru_cache(maxsize=1)
def _moving_patch_pair():
    """Two renders of the planes, the second camera 0.25 m to the right and turned 3 deg, plus a
    textured 'moving object' pasted 30 px lower in the second image than in the first: its
    SIFT matches are genuine look-alikes but break the epipolar geometry of the static scene."""
    c1, c2 = _pose(), _pose(tx=0.25, yaw_deg=3.0)
    im1, im2 = render_planes(INTR.K, c1, 320, 240), render_planes(INTR.K, c2, 320, 240)
    patch = np.round(_texture(7, 48) * 255).astype(np.uint8)
    im1[40:88, 200:248] = patch
    im2[70:118, 200:248] = patch
    return im1, im2, c1, c2


def test_verification_keeps_true_matches_and_removes_outliers():
    im1, im2, c1, c2 = _moving_patch_pair()
    k1, k2 = extract_sift(im1), extract_sift(im2)
    assert len(k1) > 200 and len(k2) > 200
    F = fundamental_from_poses(INTR.K, c1, INTR.K, c2)
    res = match_pair(k1, k2, MatchConfig(), K1=INTR.K, K2=INTR.K)
    assert res.kind == "essential"
    raw_err = epipolar_distances(F, k1.xy[res.putative[:, 0]], k2.xy[res.putative[:, 1]])
    n_bad_raw = int((raw_err > 5).sum())
    assert n_bad_raw >= 5, "the constructed moving object should give wrong putative matches"
    ver_err = epipolar_distances(F, k1.xy[res.matches[:, 0]], k2.xy[res.matches[:, 1]])
    assert len(res.matches) >= 100
    assert np.median(ver_err) < 0.5
    assert (ver_err > 5).sum() <= 0.1 * n_bad_raw  # verification removes (almost) all of them
    samp = sampson_distances(F, k1.xy[res.matches[:, 0]], k2.xy[res.matches[:, 1]])
    assert np.median(samp) < 0.5
    # The verified set is a subset of the putative set.
    put = {tuple(m) for m in res.putative.tolist()}
    assert all(tuple(m) in put for m in res.matches.tolist())
    # The fundamental-matrix route (no intrinsics) removes them too.
    f_res = match_pair(k1, k2, MatchConfig(geometry="fundamental"))
    f_err = epipolar_distances(F, k1.xy[f_res.matches[:, 0]], k2.xy[f_res.matches[:, 1]])
    assert f_res.kind == "fundamental" and len(f_res.matches) >= 100
    assert np.median(f_err) < 0.5 and (f_err > 5).sum() <= 0.1 * n_bad_raw


def test_ratio_and_mutual_tests_on_constructed_descriptors():
    rng = np.random.default_rng(0)
    d2 = rng.uniform(0, 100, (50, 128)).astype(np.float32)
    d1 = d2[[3, 7, 11]] + rng.normal(0, 1, (3, 128)).astype(np.float32)  # clear matches 0->3, 1->7, 2->11
    ambiguous = 0.5 * (d2[20] + d2[21])  # equidistant from two: fails the ratio test
    d1 = np.vstack([d1, ambiguous[None]])
    m = match_descriptors(d1, d2, ratio=0.8, mutual=True)
    assert m.tolist() == [[0, 3], [1, 7], [2, 11]]
    # Two query descriptors both nearest to d2[3]: the mutual check keeps only the closer one.
    d1b = np.vstack([d2[3] + 0.5, d2[3] + 2.0]).astype(np.float32)
    assert match_descriptors(d1b, d2, ratio=0.8, mutual=False).tolist() == [[0, 3], [1, 3]]
    assert match_descriptors(d1b, d2, ratio=0.8, mutual=True).tolist() == [[0, 3]]


@pytest.mark.parametrize("block", [4_000_000, 1000])  # one block, and many blocks of rows
def test_matching_agrees_with_a_k_d_tree_search(monkeypatch, block):
    """The exhaustive search gives a k-d tree's exact nearest neighbours, on integer-valued
    (SIFT-like) descriptors and on real-valued ones."""
    from scipy.spatial import cKDTree

    import wscloc.features as features

    monkeypatch.setattr(features, "_MATCH_BLOCK", block)
    rng = np.random.default_rng(3)

    def pair(n, dim, noise, integer):
        d2 = rng.normal(30, 10, (n, dim))
        seen = d2[rng.permutation(n)[: n // 2]] + rng.normal(0, noise, (n // 2, dim))  # half of them seen again
        d1 = np.vstack([seen, rng.normal(30, 10, (n // 3, dim))])
        return (np.round(d1).clip(0), np.round(d2).clip(0)) if integer else (d1, d2)

    cases = (pair(400, 128, 8.0, True), pair(500, 8, 2.0, False))
    # integer-valued with small norms: float32 distances, exact; otherwise float64
    assert features._distance_dtype(*cases[0]) is np.float32 and features._distance_dtype(*cases[1]) is np.float64
    assert features._distance_dtype(cases[0][0] * 64) is np.float64  # squared norms past 2^22
    for d1, d2 in cases + ((cases[0][0] * 64, cases[0][1] * 64),):
        dist, nn = cKDTree(d2).query(d1, k=2)
        keep = dist[:, 0] < 0.8 * dist[:, 1]
        i, j = np.nonzero(keep)[0], nn[keep, 0]
        assert match_descriptors(d1, d2, 0.8, mutual=False).tolist() == np.stack([i, j], 1).tolist()
        back = cKDTree(d1).query(d2[j], k=1)[1]
        expected = np.stack([i[back == i], j[back == i]], 1).tolist()
        assert len(expected) > 20 and match_descriptors(d1, d2, 0.8, mutual=True).tolist() == expected


# -- prepare on constructed scenes -----------------------------------------------------------

def _plane_scene(root: Path, lengths=(7, 5), n_test=3, size=(320, 240), step=0.04) -> Scene:
    """Training sequences of the given lengths (camera sliding right) and one test sequence."""
    frames = []
    intr = INTR.scaled(*size) if size != (320, 240) else INTR
    seqs = [(f"seq-{i + 1:02d}", n, "train") for i, n in enumerate(lengths)] + [("seq-test", n_test, "test")]
    for s, (seq, n, split) in enumerate(seqs):
        for t in range(n):
            c2w = _pose(tx=step * t, ty=-0.1 * s, yaw_deg=0.5 * t)
            path = root / seq / f"frame-{t:06d}.color.png"
            write_image(path, render_planes(intr.K, c2w, *size))
            frames.append(Frame(f"{seq}/frame-{t:06d}.color.png", path, seq, t, intr, split, gt_c2w=c2w))
    return Scene(frames, root, "test")


@pytest.fixture(scope="module")
def small_scene(tmp_path_factory) -> Scene:
    return _plane_scene(tmp_path_factory.mktemp("planes"), size=(160, 120))


def _frames_json(run: Path) -> list[dict]:
    return json.loads((run / "prepare" / "frames.json").read_text())["frames"]


@pytest.mark.parametrize(
    "every, kept",
    [(1, {"seq-01": list(range(7)), "seq-02": list(range(5))}),
     (2, {"seq-01": [0, 2, 4, 6], "seq-02": [0, 2, 4]}),
     (5, {"seq-01": [0, 5], "seq-02": [0]})],
)
def test_prepare_keeps_every_kth_frame_and_all_test_frames(small_scene, tmp_path, every, kept):
    run = tmp_path / "run"
    prepare_scene(small_scene, run, PrepareConfig(every=every), progress=False, verbose=False)
    frames = _frames_json(run)
    train = [f for f in frames if f["split"] == "train"]
    test = [f for f in frames if f["split"] == "test"]
    got = {}
    for f in train:
        got.setdefault(f["sequence"], []).append(f["time_index"])
        assert f["name"].endswith(f"frame-{f['time_index']:06d}.color.png")  # original index kept
    assert got == kept
    assert [f["time_index"] for f in test] == [0, 1, 2]  # never subsampled
    feats = load_features(run)
    assert feats["names"] == [f["name"] for f in train]
    matches = load_matches(run, feats)
    # Adjacent pairs: consecutive kept frames of the same sequence, first, whether or not they
    # verify; then (auto: few frames, so all pairs) the other pairs that verify, across
    # sequences too (these planes are seen by both sequences).
    expected_pairs = []
    offset = 0
    for seq in ("seq-01", "seq-02"):
        n = len(kept[seq])
        expected_pairs += [[offset + i, offset + i + 1] for i in range(n - 1)]
        offset += n
    adjacent = matches["adjacent"]
    assert matches["pairs"][adjacent].tolist() == expected_pairs
    assert adjacent[: len(expected_pairs)].all() and not adjacent[len(expected_pairs):].any()
    others = matches["pairs"][~adjacent].tolist()
    assert all(i < j and [i, j] not in expected_pairs for i, j in others)
    assert all(len(m) >= PrepareConfig().other_pairs_min_inliers for m, a in zip(matches["matches"], adjacent) if not a)
    seq_of = [f["sequence"] for f in train]
    cross = [(i, j) for i, j in others if seq_of[i] != seq_of[j]]
    if every < 5:
        assert cross
    summary = json.loads((run / "prepare" / "summary.json").read_text())
    assert summary["pairs"] == len(expected_pairs) and summary["other_pairs_matched"] == len(others)
    assert summary["cross_sequence_pairs_matched"] == len(cross)
    # --pairs adjacent: exactly the adjacent pairs
    run_adj = tmp_path / "run-adjacent"
    prepare_scene(small_scene, run_adj, PrepareConfig(every=every, pairs="adjacent"), progress=False, verbose=False)
    m_adj = load_matches(run_adj, load_features(run_adj))
    assert m_adj["pairs"].tolist() == expected_pairs and m_adj["adjacent"].all()
    summary = json.loads((run / "prepare" / "summary.json").read_text())
    assert any("seq-02" in w for w in summary["warnings"]) == (every == 5)  # one kept frame: warned
    cfg = json.loads((run / "prepare" / "config.json").read_text())
    assert PrepareConfig.from_dict(cfg) == PrepareConfig(every=every)


def test_prepare_outputs_are_consistent(tmp_path):
    scene = _plane_scene(tmp_path / "data", lengths=(4,), n_test=1, size=(320, 240))
    run = tmp_path / "run"
    rd = prepare_scene(scene, run, PrepareConfig(width=240), data="planes", progress=False, verbose=False)
    assert json.loads(rd.run_json.read_text())["data"] == "planes"
    frames = rd.frames()
    assert len(frames) == 5
    for f in frames:
        src = scene.frame(f.name)
        assert (f.intrinsics.width, f.intrinsics.height) == (240, 180)
        assert f.intrinsics == src.intrinsics.scaled(240, 180)
        np.testing.assert_array_equal(f.gt_c2w, src.gt_c2w)
        assert f.input_c2w is None
        img = read_image(rd.image_path(f))
        assert img.shape == (180, 240, 3)
        assert f.histogram == luminance_histogram(img).tolist()
    feats = load_features(rd)
    matches = load_matches(rd, feats)
    with np.load(rd.features_npz, allow_pickle=False) as z:
        assert z["kp_0"].dtype == np.float32 and z["desc_0"].shape[1] == 128
    with np.load(rd.matches_npz, allow_pickle=False) as z:
        assert z["pairs"].dtype == np.int32 and z["match_0"].dtype == np.int32
    # Verified matches agree with the ground-truth epipolar geometry at the working resolution.
    by_name = {f.name: f for f in frames}
    for p, (i, j) in enumerate(matches["pairs"]):
        a, b = by_name[feats["names"][i]], by_name[feats["names"][j]]
        m = matches["matches"][p]
        assert len(m) >= 50
        F = fundamental_from_poses(a.intrinsics.K, a.gt_c2w, b.intrinsics.K, b.gt_c2w)
        err = epipolar_distances(F, feats["keypoints"][i][m[:, 0]], feats["keypoints"][j][m[:, 1]])
        assert np.median(err) < 0.5, (p, np.median(err))
        assert matches["putative"][p] >= len(m)


def test_default_working_size_rule():
    c = PrepareConfig()
    assert c.working_size(640, 480) == (320, 240)
    assert c.working_size(320, 240) == (320, 240)
    assert c.working_size(160, 120) == (160, 120)
    assert c.working_size(1920, 1080) == (320, 180)
    assert PrepareConfig(downscale=4).working_size(640, 480) == (160, 120)
    assert PrepareConfig(height=120).working_size(640, 480) == (160, 120)
    assert PrepareConfig(width=100, height=50).working_size(640, 480) == (100, 50)
    with pytest.raises(WsclocError, match="not both"):
        PrepareConfig(downscale=2, width=100)
    with pytest.raises(WsclocError, match="--every"):
        PrepareConfig(every=0)
    with pytest.raises(WsclocError, match="--pairs must be one of auto, adjacent, all, got 'some'"):
        PrepareConfig(pairs="some")
    with pytest.raises(WsclocError, match="other_pairs_min_inliers"):
        PrepareConfig(other_pairs_min_inliers=-1)
    assert PrepareConfig(pairs="auto").match_all_pairs(80) and not PrepareConfig(pairs="auto").match_all_pairs(81)
    assert PrepareConfig(pairs="all").match_all_pairs(500) and not PrepareConfig(pairs="adjacent").match_all_pairs(2)


def test_safe_image_names_are_unique_and_plain():
    names = ["seq-01/frame-000000.color.png", "seq 01/frame:1.jpg", "A.png", "a.png", "../x/../y.png", ".hidden"]
    out = safe_image_names(names)
    assert out[0] == "seq-01_frame-000000.color"
    assert all(n and not n.startswith(".") and "/" not in n for n in out)
    assert len({n.lower() for n in out}) == len(out)
    assert all(set(n) <= set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789._-") for n in out)


# -- bad input -----------------------------------------------------------------------------

def _snapshot(path: Path) -> dict:
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


def test_no_training_frames(tmp_path, small_scene):
    only_test = Scene([f for f in small_scene.frames if f.split == "test"], small_scene.root)
    with pytest.raises(WsclocError, match="no training frames"):
        prepare_scene(only_test, tmp_path / "run", progress=False, verbose=False)
    assert not (tmp_path / "run").exists()


def test_every_larger_than_every_sequence(tmp_path, small_scene):
    with pytest.raises(WsclocError, match="longest training sequence"):
        prepare_scene(small_scene, tmp_path / "run", PrepareConfig(every=8), progress=False, verbose=False)
    assert not (tmp_path / "run").exists()


def test_mixed_image_sizes_in_a_sequence(tmp_path):
    scene = _plane_scene(tmp_path / "data", lengths=(3,), n_test=1, size=(160, 120))
    odd = scene.frames[1]
    write_image(odd.image_path, np.zeros((100, 150, 3), np.uint8))
    scene.frames[1] = Frame(odd.name, odd.image_path, odd.sequence, odd.time_index,
                            odd.intrinsics.scaled(150, 100), odd.split, odd.gt_c2w)
    with pytest.raises(WsclocError) as e:
        prepare_scene(scene, tmp_path / "run", progress=False, verbose=False)
    msg = str(e.value)
    assert "frame-000000.color.png is 160x120" in msg and "frame-000001.color.png is 150x100" in msg
    assert not (tmp_path / "run").exists()


def test_intrinsics_that_do_not_fit_the_image(tmp_path):
    scene = _plane_scene(tmp_path / "data", lengths=(2,), n_test=1, size=(160, 120))
    f = scene.frames[0]
    scene.frames[0] = Frame(f.name, f.image_path, f.sequence, f.time_index, INTR, f.split)
    with pytest.raises(WsclocError, match=r"image is 160x120 but its intrinsics describe a 320x240 camera"):
        prepare_scene(scene, tmp_path / "run", progress=False, verbose=False)


def test_unreadable_image_leaves_the_run_as_it_was(tmp_path, small_scene):
    run = tmp_path / "run"
    prepare_scene(small_scene, run, PrepareConfig(every=5), progress=False, verbose=False)
    before = _snapshot(run)
    scene = _plane_scene(tmp_path / "data", lengths=(3,), n_test=1, size=(160, 120))
    # A valid PNG header (so the size check passes) with a corrupt body: fails while decoding.
    bad = scene.frames[-1].image_path
    bad.write_bytes(bad.read_bytes()[:60])
    with pytest.raises(WsclocError, match=r"seq-test/frame-000000.color.png: cannot read image"):
        prepare_scene(scene, run, overwrite=True, progress=False, verbose=False)
    assert _snapshot(run) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data", "run"]  # no temporary left


def test_existing_run_needs_overwrite(tmp_path, small_scene):
    run = tmp_path / "run"
    prepare_scene(small_scene, run, PrepareConfig(every=5), progress=False, verbose=False)
    before = _snapshot(run)
    with pytest.raises(WsclocError, match="--overwrite"):
        prepare_scene(small_scene, run, PrepareConfig(every=2), progress=False, verbose=False)
    assert _snapshot(run) == before
    prepare_scene(small_scene, run, PrepareConfig(every=2), overwrite=True, progress=False, verbose=False)
    assert json.loads((run / "prepare" / "config.json").read_text())["every"] == 2
    # --overwrite never deletes a directory that is not a run.
    other = tmp_path / "notes"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    with pytest.raises(WsclocError, match="not a wscloc run directory"):
        prepare_scene(small_scene, other, overwrite=True, progress=False, verbose=False)
    assert (other / "keep.txt").read_text() == "mine"


def test_load_features_rejects_missing_and_bad_files(tmp_path):
    with pytest.raises(WsclocError, match="run `wscloc prepare` first"):
        load_features(tmp_path)
    (tmp_path / "prepare").mkdir()
    (tmp_path / "prepare" / "matches.npz").write_bytes(b"garbage")
    with pytest.raises(WsclocError, match="matches.npz: cannot read"):
        load_matches(tmp_path)


def test_matches_without_adjacency_flags_read_as_adjacent(tmp_path):
    """matches.npz from before other pairs were matched has no 'adjacent' array: all its pairs
    are adjacent ones; a written file keeps the flags."""
    (tmp_path / "prepare").mkdir()
    path = tmp_path / "prepare" / "matches.npz"
    pairs = np.array([[0, 1], [1, 2]], np.int32)
    atomic_save_npz(path, pairs=pairs, putative=np.array([3, 4], np.int32),
                    match_0=np.zeros((3, 2), np.int32), match_1=np.zeros((4, 2), np.int32))
    assert load_matches(tmp_path)["adjacent"].tolist() == [True, True]
    save_matches(path, np.array([[0, 1], [0, 2]]), [np.zeros((3, 2)), np.zeros((5, 2))], np.array([3, 5]),
                 np.array([True, False]))
    assert load_matches(tmp_path)["adjacent"].tolist() == [True, False]
    with pytest.raises(ValueError, match="adjacency flags"):
        save_matches(path, pairs, [np.zeros((3, 2))] * 2, np.array([3, 3]), np.array([True]))
    # a file whose flags do not cover its pairs is named, not misread
    atomic_save_npz(path, pairs=pairs, putative=np.array([3, 4], np.int32), adjacent=np.array([True]),
                    match_0=np.zeros((3, 2), np.int32), match_1=np.zeros((4, 2), np.int32))
    with pytest.raises(WsclocError, match=r"matches.npz: 1 adjacency flags for 2 pairs"):
        load_matches(tmp_path)


# -- real and synthetic datasets through load_scene ----------------------------------------

@pytest.mark.skipif(not STAIRS.is_dir(), reason=f"7-Scenes sample not found at {STAIRS}")
def test_prepare_on_7scenes_sample(tmp_path):
    run = tmp_path / "run"
    summary = prepare_main(PrepareConfig(data=str(STAIRS), every=1), run, progress=False, verbose=False)
    rd = RunDir(run)
    assert summary == json.loads(rd.prepare_summary_json.read_text())
    assert json.loads(rd.run_json.read_text())["data"] == str(STAIRS.resolve())
    frames = rd.frames()
    train, test = [f for f in frames if f.split == "train"], [f for f in frames if f.split == "test"]
    assert len(train) == 6 and len(test) == 6  # TrainSplit: sequences 2, 3; TestSplit: 1, 4
    assert all((f.intrinsics.width, f.intrinsics.height) == (320, 240) for f in frames)
    assert abs(train[0].intrinsics.fx - 292.5) < 1e-9
    feats = load_features(rd)
    matches = load_matches(rd, feats)
    adjacent = matches["adjacent"]
    assert adjacent.sum() == 4
    assert min(len(m) for m, a in zip(matches["matches"], adjacent) if a) >= 30
    assert all(len(k) >= 200 for k in feats["keypoints"])
    # the other pairs (within and across the two sequences) that verified agree with the
    # dataset's ground-truth epipolar geometry, as the adjacent ones do
    by_name = {f.name: f for f in train}
    assert (~adjacent).sum() >= 1
    for p, (i, j) in enumerate(matches["pairs"]):
        a, b = by_name[feats["names"][i]], by_name[feats["names"][j]]
        m = matches["matches"][p]
        F = fundamental_from_poses(a.intrinsics.K, a.gt_c2w, b.intrinsics.K, b.gt_c2w)
        err = epipolar_distances(F, feats["keypoints"][i][m[:, 0]], feats["keypoints"][j][m[:, 1]])
        assert np.median(err) < 2.0, (a.name, b.name, np.median(err))


def test_usac_failure_falls_back_to_ransac(monkeypatch):
    """OpenCV's USAC asserts on some near-degenerate real pairs (seen on the Middlebury dino);
    verification then retries with plain RANSAC instead of failing the whole run."""
    im1, im2, c1, c2 = _moving_patch_pair()
    k1, k2 = extract_sift(im1), extract_sift(im2)
    real = cv2.findFundamentalMat
    used = []

    def flaky(p1, p2, method, *args):
        used.append(method)
        if method != cv2.RANSAC:
            raise cv2.error("simulated USAC assertion")
        return real(p1, p2, method, *args)

    monkeypatch.setattr(cv2, "findFundamentalMat", flaky)
    res = match_pair(k1, k2, MatchConfig(geometry="fundamental"))
    assert used == [cv2.USAC_ACCURATE, cv2.RANSAC]
    F = fundamental_from_poses(INTR.K, c1, INTR.K, c2)
    err = epipolar_distances(F, k1.xy[res.matches[:, 0]], k2.xy[res.matches[:, 1]])
    assert len(res.matches) >= 100 and np.median(err) < 0.5


def test_evaluation_split_of_data_without_a_test_split(small_scene):
    from dataclasses import replace

    from wscloc.stages.prepare import with_evaluation_split

    no_test = replace(small_scene, frames=small_scene.train)  # seq-01: 7 frames, seq-02: 5
    def held_out(scene):
        return {(f.sequence, f.time_index) for f in scene.test}

    scene, how = with_evaluation_split(no_test, 2, 1)  # the frame between each pair of kept frames
    assert held_out(scene) == {("seq-01", 1), ("seq-01", 3), ("seq-01", 5), ("seq-02", 1), ("seq-02", 3)}
    assert {(f.sequence, f.time_index) for f in scene.train} == {("seq-01", t) for t in (0, 2, 4, 6)} | {
        ("seq-02", t) for t in (0, 2, 4)}
    assert "5 frames never trained on" in how
    scene, _ = with_evaluation_split(no_test, 3, 2)  # gaps 0-3, 3-6 ...: the middle of the 1st, 3rd ...
    assert held_out(scene) == {("seq-01", 1), ("seq-02", 1)}
    scene, how = with_evaluation_split(no_test, 1, 1)
    assert not scene.test and how.startswith("none (every frame is kept")
    scene, how = with_evaluation_split(small_scene, 2, 1)  # a dataset's own test split stays as it is
    assert [f.name for f in scene.test] == [f.name for f in small_scene.test] and how == "the dataset's test split"


def test_cli_on_an_image_folder_uses_the_fundamental_matrix(tmp_path, capsys):
    scene = _plane_scene(tmp_path / "frames", lengths=(4,), n_test=0, size=(160, 120))
    data = scene.root / "seq-01"  # a plain folder of images: intrinsics are guessed
    run = tmp_path / "run"
    assert main(["prepare", str(data), str(run), "--every", "2", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "kept 2 training frames" in out and "fundamental matrix" in out
    summary = json.loads((run / "prepare" / "summary.json").read_text())
    assert summary["geometry"] == "fundamental" and summary["matches_per_pair"]["min"] >= 30
    # no test split in a folder: the frames between kept ones are held out for evaluation
    assert [(f["time_index"], f["split"]) for f in _frames_json(run)] == [(0, "train"), (2, "train"), (1, "test"),
                                                                       (3, "test")]
    assert summary["test_split"].startswith("held out") and summary["intrinsics_guessed"] is True
    assert "evaluation split: held out" in out and "SfM refine" in out
    meta = json.loads((run / "run.json").read_text())  # the run remembers its data
    assert meta["data"] == str(data.resolve()) and meta["data_fingerprint"]["files"] == 4
    # Bad input through the CLI: exit status 2 with the message, run left as it was.
    before = _snapshot(run)
    assert main(["prepare", str(data), str(run), "--quiet"]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert main(["prepare", str(data), str(tmp_path / "run2"), "--every", "9", "--quiet"]) == 2
    assert "longest training sequence" in capsys.readouterr().err
    assert _snapshot(run) == before and not (tmp_path / "run2").exists()


# -- the built-in synthetic scene -----------------------------------------------------------

def _look(pos, yaw_deg) -> np.ndarray:
    """c2w of a level camera at ``pos`` looking along compass ``yaw_deg`` in the synthetic
    scene's world (z up): OpenCV axes x right, y down, z forward."""
    a = np.radians(yaw_deg)
    fwd = np.array([np.cos(a), np.sin(a), 0.0])
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, np.cross(fwd, right), fwd, pos
    return c2w


def test_verified_matches_follow_the_synthetic_scene_geometry(tiny_scene):
    c1, c2 = _look([-1.2, -0.3, 1.3], 10.0), _look([-1.1, -0.15, 1.32], 14.0)
    rgb1, _ = render(tiny_scene, INTR, c1)
    rgb2, _ = render(tiny_scene, INTR, c2)
    k1, k2 = extract_sift(rgb1), extract_sift(rgb2)
    F = fundamental_from_poses(INTR.K, c1, INTR.K, c2)
    # Raw nearest neighbours (no ratio or mutual test) contain many wrong matches...
    raw = match_pair(k1, k2, MatchConfig(ratio=1.0, mutual=False), K1=INTR.K, K2=INTR.K)
    raw_err = epipolar_distances(F, k1.xy[raw.putative[:, 0]], k2.xy[raw.putative[:, 1]])
    assert (raw_err > 3).sum() >= 20
    # ...the ratio + mutual tests remove most, verification the rest.
    res = match_pair(k1, k2, MatchConfig(), K1=INTR.K, K2=INTR.K)
    put_err = epipolar_distances(F, k1.xy[res.putative[:, 0]], k2.xy[res.putative[:, 1]])
    err = epipolar_distances(F, k1.xy[res.matches[:, 0]], k2.xy[res.matches[:, 1]])
    assert (put_err > 3).sum() >= 1
    assert len(res.matches) >= 200 and np.median(err) < 0.5 and (err > 3).sum() <= 0.01 * len(err)
    # Verification removes the wrong raw matches as well.
    raw_err_v = epipolar_distances(F, k1.xy[raw.matches[:, 0]], k2.xy[raw.matches[:, 1]])
    assert np.median(raw_err_v) < 0.5 and (raw_err_v > 3).sum() <= 0.05 * (raw_err > 3).sum()


def test_prepare_on_the_tiny_synthetic_dataset(tiny_preset_run):
    """`wscloc synth --preset tiny` (7-Scenes layout, 64x48) through load_scene, every 2nd frame:
    every file is there and holds the dataset's pixels and poses; at 64x48 SIFT finds too few
    keypoints to verify pairs, which prepare says in a warning rather than failing."""
    rd = RunDir(tiny_preset_run)
    data = tiny_preset_run.parent / "data"
    frames = rd.frames()
    train = [f for f in frames if f.split == "train"]
    assert len(train) == 10 and len([f for f in frames if f.split == "test"]) == 10
    assert {f.time_index for f in train} == {0, 2, 4, 6, 8}
    for f in frames:  # the working size is the dataset's: the images are the dataset's, unchanged
        img = read_image(rd.image_path(f))
        np.testing.assert_array_equal(img, read_image(data / f.name))
        np.testing.assert_allclose(f.gt_c2w, np.loadtxt(data / f.name.replace(".color.png", ".pose.txt")), atol=1e-12)
        assert f.histogram == luminance_histogram(img).tolist()
    feats = load_features(rd)
    matches = load_matches(rd, feats)
    assert feats["names"] == [f.name for f in train] and len(matches["pairs"]) == 8
    assert all(len(k) > 0 for k in feats["keypoints"])
    summary = json.loads((rd.prepare_dir / "summary.json").read_text())
    assert summary["keypoints_per_frame"]["median"] == np.median([len(k) for k in feats["keypoints"]])
    n_unmatched = sum(1 for m in matches["matches"] if len(m) == 0)
    assert summary["unmatched_pairs"] == n_unmatched
    assert any("verified matches" in w for w in summary["warnings"]) == (2 * n_unmatched > 8)
