"""The COLMAP database of a reconstruction: cameras, images and features, the pairs to match,
their matching and two-view verification, and the verified pairs held out of (and put back
into) the first mapping pass.

COLMAP conventions handled here, where our data enters COLMAP: its pixel centres are at +0.5
(ours at integers, OpenCV), poses are ``cam_from_world`` (world-to-camera), images are looked up
by name, never by id.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .._pycolmap import import_pycolmap
from ..errors import WsclocError
from ..geometry.camera import Intrinsics
from ..geometry.twoview import fundamental_from_poses, sampson_distances
from ..io import image_size
from .options import SfmImage, SfmOptions

pycolmap = import_pycolmap()

# COLMAP places pixel centres at half-integers; we (OpenCV) at integers.
COLMAP_PIXEL_OFFSET = 0.5


# -- COLMAP's conventions ------------------------------------------------------------------

def colmap_camera_params(K: Intrinsics) -> tuple[str, list[float]]:
    """COLMAP camera model name and parameters for our intrinsics (pixel offset applied)."""
    fx, fy = K.fx, K.fy
    cx, cy = K.cx + COLMAP_PIXEL_OFFSET, K.cy + COLMAP_PIXEL_OFFSET
    dist = list(K.dist)
    if not dist or not any(abs(d) > 0 for d in dist):
        return "PINHOLE", [fx, fy, cx, cy]
    if len(dist) == 4:
        return "OPENCV", [fx, fy, cx, cy, *dist]
    if len(dist) == 5:
        return "FULL_OPENCV", [fx, fy, cx, cy, *dist[:4], dist[4], 0.0, 0.0, 0.0]
    raise WsclocError(f"distortion with {len(dist)} coefficients is not supported (expected 4 or 5)")


def intrinsics_from_colmap(camera, template: Intrinsics) -> Intrinsics:
    """Our intrinsics from a COLMAP camera that was made from ``template``."""
    p = np.asarray(camera.params, dtype=np.float64)
    fx, fy, cx, cy = p[0], p[1], p[2] - COLMAP_PIXEL_OFFSET, p[3] - COLMAP_PIXEL_OFFSET
    dist = template.dist
    if len(p) > 4:
        dist = tuple(float(x) for x in p[4:4 + len(template.dist)])
    return Intrinsics(int(camera.width), int(camera.height), float(fx), float(fy), float(cx), float(cy), dist)


def cam_from_world_from_c2w(c2w: np.ndarray):
    """A pycolmap Rigid3d (world-to-camera) from a (4, 4) camera-to-world pose."""
    w2c = np.linalg.inv(c2w)
    return pycolmap.Rigid3d(pycolmap.Rotation3d(w2c[:3, :3]), w2c[:3, 3])


def c2w_from_cam_from_world(cam_from_world) -> np.ndarray:
    """(4, 4) camera-to-world from a pycolmap Rigid3d (world-to-camera)."""
    m = np.asarray(cam_from_world.matrix(), dtype=np.float64)  # (3, 4)
    R, t = m[:, :3], m[:, 3]
    c2w = np.eye(4)
    c2w[:3, :3] = R.T
    c2w[:3, 3] = -R.T @ t
    return c2w


def sift_descriptors_to_colmap(desc: np.ndarray) -> np.ndarray:
    """OpenCV SIFT float descriptors (N, 128) -> COLMAP's uint8 L1-root normalised form."""
    d = np.abs(np.asarray(desc, dtype=np.float64))
    d = d / np.maximum(d.sum(axis=1, keepdims=True), 1e-12)
    d = np.sqrt(d)  # L1-root: rows now have unit L2 norm
    return np.clip(np.round(512.0 * d), 0, 255).astype(np.uint8)


# -- matching options ----------------------------------------------------------------------

def _matching_options(opt: SfmOptions):
    mo = pycolmap.FeatureMatchingOptions()
    mo.num_threads = opt.num_threads
    mo.use_gpu = False
    mo.guided_matching = opt.guided_matching
    return mo


def verification_options(opt: SfmOptions):
    """COLMAP's two-view verification options for our settings."""
    vo = pycolmap.TwoViewGeometryOptions()
    vo.ransac.random_seed = opt.seed
    if opt.relaxed:
        vo.min_num_inliers = opt.two_view_min_inliers
    return vo


# -- database ------------------------------------------------------------------------------

def _group_by_camera(images: list[SfmImage]) -> list[tuple[Intrinsics, list[SfmImage]]]:
    groups: dict[Intrinsics, list[SfmImage]] = {}
    for im in images:
        groups.setdefault(im.intrinsics, []).append(im)
    return list(groups.items())


def check_images(images: list[SfmImage], image_dir: Path) -> None:
    """Distinct frame names, and each image of the size its intrinsics say (else COLMAP's
    camera would not be the one we give it)."""
    seen: set[str] = set()
    for im in images:
        if im.name in seen:
            raise WsclocError(f"two SfM images named {im.name!r}")
        seen.add(im.name)
        w, h = image_size(image_dir / im.image)
        if (w, h) != (im.intrinsics.width, im.intrinsics.height):
            raise WsclocError(
                f"{image_dir / im.image}: image is {w} x {h} but its intrinsics say "
                f"{im.intrinsics.width} x {im.intrinsics.height}"
            )


def create_database(db_path: Path, images: list[SfmImage], image_dir: Path, opt: SfmOptions,
                    features: dict | None) -> None:
    """Cameras (one per distinct intrinsics), images, and their features."""
    pycolmap.Database.open(str(db_path)).close()
    for K, group in _group_by_camera(images):
        model, params = colmap_camera_params(K)
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = model
        reader.camera_params = ",".join(f"{p:.12g}" for p in params)
        names = [im.image for im in group]
        if opt.features == "colmap":
            eo = pycolmap.FeatureExtractionOptions()
            eo.num_threads = opt.num_threads
            eo.use_gpu = False
            eo.sift.max_num_features = opt.max_num_features
            if opt.peak_threshold is not None:
                eo.sift.peak_threshold = opt.peak_threshold
            pycolmap.extract_features(
                str(db_path), str(image_dir), image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                reader_options=reader, extraction_options=eo, device=pycolmap.Device.cpu,
            )
        else:
            pycolmap.import_images(str(db_path), str(image_dir), camera_mode=pycolmap.CameraMode.SINGLE,
                                   image_names=names, options=reader)
    if opt.features == "prepare":
        _import_features(db_path, images, features)
    db = pycolmap.Database.open(str(db_path))
    try:
        missing = [im.image for im in images if db.read_image_with_name(im.image) is None]
    finally:
        db.close()
    if missing:
        raise WsclocError(f"COLMAP could not read {len(missing)} image(s): {', '.join(missing[:5])}")


def _import_features(db_path: Path, images: list[SfmImage], features: dict | None) -> None:
    """Write prepare's keypoints (N, 2) and SIFT descriptors (N, 128) into the database."""
    if features is None:
        raise WsclocError("features='prepare' needs prepare's features (RUN/prepare/features.npz)")
    db = pycolmap.Database.open(str(db_path))
    try:
        for im in images:
            if im.name not in features:
                raise WsclocError(f"prepare's features have no entry for frame {im.name!r}; rerun `wscloc prepare`")
            kp, desc = features[im.name]
            kp = np.asarray(kp, dtype=np.float32).reshape(-1, 2) + COLMAP_PIXEL_OFFSET
            # COLMAP keypoints (x, y, a11, a12, a21, a22): an isotropic unit-scale frame.
            kp6 = np.zeros((len(kp), 6), dtype=np.float32)
            kp6[:, :2] = kp
            kp6[:, 2] = 1.0
            kp6[:, 5] = 1.0
            image_id = db.read_image_with_name(im.image).image_id
            db.write_keypoints(image_id, kp6)
            db.write_descriptors(
                image_id,
                pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.SIFT, sift_descriptors_to_colmap(desc)),
            )
    finally:
        db.close()


def image_pairs(images: list[SfmImage], opt: SfmOptions) -> list[tuple[str, str]]:
    """Image pairs to match (COLMAP names).

    At most ``exhaustive_max_images`` images: all pairs.  More: each frame with its next
    ``sequential_overlap`` kept frames of its sequence, plus all pairs among keyframes (every
    k-th frame of each sequence, about ``keyframes`` in all), which link the sequences and
    close loops without matching every pair."""
    by_seq: dict[str, list[SfmImage]] = {}
    for im in images:
        by_seq.setdefault(im.sequence, []).append(im)
    seqs = [sorted(seq, key=lambda im: im.time_index) for seq in by_seq.values()]
    pairs: set[tuple[str, str]] = set()

    def add_all(names: list[str]) -> None:
        pairs.update((a, b) for i, a in enumerate(names) for b in names[i + 1:])

    if len(images) <= opt.exhaustive_max_images or not opt.sequence_pairs:
        add_all([im.image for im in images])
    else:
        stride = math.ceil(len(images) / max(opt.keyframes, 1))
        add_all([im.image for seq in seqs for im in seq[::stride]])
    if opt.sequence_pairs:
        for seq in seqs:
            for i, a in enumerate(seq):
                for b in seq[i + 1:i + 1 + opt.sequential_overlap]:
                    pairs.add((a.image, b.image))
    # One order per pair, whichever came first.
    unique: dict[frozenset, tuple[str, str]] = {}
    for a, b in sorted(pairs):
        unique.setdefault(frozenset((a, b)), (a, b))
    return sorted(unique.values())


def match_pairs(db_path: Path, work: Path, pairs: list[tuple[str, str]], opt: SfmOptions) -> None:
    pairs_txt = work / "pairs.txt"
    pairs_txt.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    po = pycolmap.ImportedPairingOptions()
    po.match_list_path = str(pairs_txt)
    pycolmap.match_image_pairs(
        str(db_path), matching_options=_matching_options(opt), pairing_options=po,
        verification_options=verification_options(opt), device=pycolmap.Device.cpu,
    )


def _capture_order(images: list[SfmImage]) -> dict[str, tuple[str, int]]:
    """COLMAP image name -> (sequence, position among the kept frames of that sequence)."""
    by_seq: dict[str, list[SfmImage]] = {}
    for im in images:
        by_seq.setdefault(im.sequence, []).append(im)
    order: dict[str, tuple[str, int]] = {}
    for seq, ims in by_seq.items():
        for k, im in enumerate(sorted(ims, key=lambda im: im.time_index)):
            order[im.image] = (seq, k)
    return order


def hold_out_far_pairs(db_path: Path, images: list[SfmImage], opt: SfmOptions) -> dict:
    """Take the verified geometry of pairs far apart in capture order out of the database,
    unless it is a calibrated (essential-matrix) geometry with at least ``loop_min_inliers``
    inliers.  Returns {(name_a, name_b): TwoViewGeometry} of the pairs held out, for
    `restore_far_pairs` to check against the model and put back."""
    order = _capture_order(images)
    calibrated = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
    held: dict[tuple[str, str], object] = {}
    db = pycolmap.Database.open(str(db_path))
    try:
        names = {img.image_id: img.name for img in db.read_all_images()}
        pair_ids, geoms = db.read_two_view_geometries()
        for pid, g in zip(pair_ids, geoms):
            a, b = pycolmap.pair_id_to_image_pair(pid)
            (sa, ka), (sb, kb) = order[names[a]], order[names[b]]
            if not len(g.inlier_matches):
                continue
            if sa == sb and abs(ka - kb) <= opt.near_window:
                continue
            if len(g.inlier_matches) >= opt.loop_min_inliers and (
                    g.config == calibrated or not opt.loop_require_calibrated):
                continue
            held[(names[a], names[b])] = g
            db.delete_inlier_matches(a, b)
    finally:
        db.close()
    return held


def restore_far_pairs(db_path: Path, held: dict, rec, opt: SfmOptions) -> tuple[int, int]:
    """Put held-out pairs back where the model does not contradict them.

    A pair of two frames registered in ``rec`` goes back only if at least
    ``loop_min_agreement`` of its inlier matches lie within ``loop_max_epipolar_px`` (Sampson
    distance) of the epipolar geometry of the model's two poses; a pair with a frame outside
    the model stays out unless ``loop_restore_untested`` (weak far-apart pairs are what
    repeated texture fakes).  Returns (restored, rejected)."""
    posed = {img.name: img for img in rec.images.values() if img.has_pose}
    restored = rejected = 0
    db = pycolmap.Database.open(str(db_path))
    try:
        for (na, nb), g in held.items():
            ia, ib = db.read_image_with_name(na).image_id, db.read_image_with_name(nb).image_id
            if na not in posed or nb not in posed:
                if opt.loop_restore_untested:
                    db.update_two_view_geometry(ia, ib, g)
                    restored += 1
                continue
            inl = np.asarray(g.inlier_matches, dtype=np.int64).reshape(-1, 2)
            # Everything in COLMAP's pixel convention: its keypoints with its calibration.
            ka = db.read_keypoints(ia)[inl[:, 0], :2].astype(np.float64)
            kb = db.read_keypoints(ib)[inl[:, 1], :2].astype(np.float64)
            img_a, img_b = posed[na], posed[nb]
            F = fundamental_from_poses(
                np.asarray(img_a.camera.calibration_matrix()), c2w_from_cam_from_world(img_a.cam_from_world()),
                np.asarray(img_b.camera.calibration_matrix()), c2w_from_cam_from_world(img_b.cam_from_world()),
            )
            agree = float(np.mean(sampson_distances(F, ka, kb) < opt.loop_max_epipolar_px))
            if agree < opt.loop_min_agreement:
                rejected += 1
                continue
            if db.exists_two_view_geometry(ia, ib):  # held out = emptied, not deleted
                db.update_two_view_geometry(ia, ib, g)
            else:
                db.write_two_view_geometry(ia, ib, g)
            restored += 1
    finally:
        db.close()
    return restored, rejected


def import_prepare_matches(db_path: Path, images: list[SfmImage], matches: dict | None,
                           opt: SfmOptions) -> int:
    """Add prepare's verified matches to the pairs COLMAP found too weak or
    missed: a pair whose COLMAP verification has fewer inliers than prepare's gets
    prepare's matches as its inliers (re-verified by COLMAP's two-view estimator).
    Returns how many pairs were replaced."""
    if not matches:
        return 0
    by_name = {im.name: im for im in images}
    db = pycolmap.Database.open(str(db_path))
    replaced = 0
    try:
        ids = {im.name: db.read_image_with_name(im.image).image_id for im in images}
        cams = {c.camera_id: c for c in db.read_all_cameras()}
        for (na, nb), m in matches.items():
            if na not in by_name or nb not in by_name or len(m) < opt.two_view_min_inliers:
                continue
            ia, ib = ids[na], ids[nb]
            existing = db.read_two_view_geometry(ia, ib) if db.exists_two_view_geometry(ia, ib) else None
            n_existing = 0 if existing is None else len(existing.inlier_matches)
            if n_existing >= len(m):
                continue
            kpa = db.read_keypoints(ia)[:, :2].astype(np.float64)
            kpb = db.read_keypoints(ib)[:, :2].astype(np.float64)
            m = np.asarray(m, dtype=np.int64)
            cam_a = cams[db.read_image_with_name(by_name[na].image).camera_id]
            cam_b = cams[db.read_image_with_name(by_name[nb].image).camera_id]
            vo = verification_options(opt)
            geom = pycolmap.estimate_calibrated_two_view_geometry(
                cam_a, kpa, cam_b, kpb, matches=m.astype(np.uint32), options=vo
            )
            if len(geom.inlier_matches) <= n_existing:
                continue
            if db.exists_matches(ia, ib):
                db.delete_matches(ia, ib)
            if existing is not None:
                db.delete_two_view_geometry(ia, ib)
            db.write_matches(ia, ib, m.astype(np.uint32))
            db.write_two_view_geometry(ia, ib, geom)
            replaced += 1
    finally:
        db.close()
    return replaced


def verified_matches(db_path: Path) -> dict[tuple[str, str], np.ndarray]:
    """(image name a, image name b) -> (M, 2) inlier keypoint pairs, both orders present."""
    db = pycolmap.Database.open(str(db_path))
    try:
        names = {img.image_id: img.name for img in db.read_all_images()}
        pair_ids, geoms = db.read_two_view_geometries()
    finally:
        db.close()
    out: dict[tuple[str, str], np.ndarray] = {}
    for pid, g in zip(pair_ids, geoms):
        a, b = pycolmap.pair_id_to_image_pair(pid)
        inl = np.asarray(g.inlier_matches, dtype=np.int64).reshape(-1, 2)
        if len(inl):
            out[(names[a], names[b])] = inl
            out[(names[b], names[a])] = inl[:, ::-1]
    return out
