"""`run_sfm`: the reconstruction as a list of steps over one `SfmState`.

Each step is a function ``step(state) -> None`` that reads what earlier steps left in the state,
does its part when its switch in `SfmOptions` is on (and there is something left for it to do),
records an `SfmStep` and logs a line.  The package docstring says what each step is for.
"""

from __future__ import annotations

import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from .._pycolmap import import_pycolmap
from ..errors import WsclocError
from ..geometry import project_to_so3, rotation_distance
from ..geometry.camera import Intrinsics
from .checks import contradicted_poses, explain_unregistered
from .database import (
    check_images,
    create_database,
    hold_out_far_pairs,
    image_pairs,
    import_prepare_matches,
    intrinsics_from_colmap,
    match_pairs,
    restore_far_pairs,
    verified_matches,
)
from .link import add_posed_images, link_poses
from .mapping import c2w_by_image_name, map_images, pipeline_options, registered_names
from .merge import merge_models
from .options import SfmImage, SfmOptions, SfmResult, SfmStep

pycolmap = import_pycolmap()


@dataclass
class SfmState:
    """What the steps of `run_sfm` share.  Frames are keyed by their COLMAP image name
    (``SfmImage.image``) until `sfm_result` renames them to frame names."""

    images: list[SfmImage]
    image_dir: Path
    work: Path
    opt: SfmOptions
    log: Callable[[str], None]
    features: dict[str, tuple[np.ndarray, np.ndarray]] | None = None  # prepare's, for features="prepare"
    matches: dict[tuple[str, str], np.ndarray] | None = None  # prepare's verified matches
    steps: list[SfmStep] = field(default_factory=list)
    # Every verified pair before any is held out: merging tests its Sim(3) against all of them,
    # and the relative-pose step picks a frame's rotation partner among them.
    verified: dict[tuple[str, str], np.ndarray] = field(default_factory=dict)
    held: dict = field(default_factory=dict)  # far-apart pairs held out of the first mapping pass
    models: list = field(default_factory=list)  # the first pass's models, largest first
    model_sizes: list[int] = field(default_factory=list)  # their images, before later steps grow the first
    main: object = None  # the pycolmap.Reconstruction the later steps grow
    poses: dict[str, np.ndarray] = field(default_factory=dict)  # image name -> (4, 4) c2w
    merged: list[str] = field(default_factory=list)  # posed by a merge (no 3D points in `main`)
    merged_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    not_merged: dict[str, str] = field(default_factory=dict)  # image name -> why its model was not merged
    contradicted: dict[str, str] = field(default_factory=dict)  # image name -> why the pose check dropped it
    linked: list[str] = field(default_factory=list)  # posed from relative poses
    not_linked: dict[str, str] = field(default_factory=dict)  # image name -> why relative poses gave none
    # image name -> (c2w rotation, how) of frames without a pose whose rotation is known: from a
    # smaller model that was not merged, and from the relative-pose step
    merge_rotations: dict[str, tuple[np.ndarray, str]] = field(default_factory=dict)
    merge_frame: dict[str, np.ndarray] = field(default_factory=dict)  # the main model's poses they are in
    link_rotations: dict[str, tuple[np.ndarray, str]] = field(default_factory=dict)
    oriented: dict[str, tuple[np.ndarray, str]] = field(default_factory=dict)  # what `orient_unposed` trusts
    dense: dict = field(default_factory=dict)  # the relative-pose step's denser SIFT keypoints, by image name
    posed_before_link: set[str] | None = None  # None: the relative-pose step did not run
    reasons: dict[str, str] = field(default_factory=dict)  # image name -> why it has no pose

    @property
    def db_path(self) -> Path:
        return self.work / "database.db"

    @property
    def name_of(self) -> dict[str, str]:
        """COLMAP image name -> frame name."""
        return {im.image: im.name for im in self.images}

    @property
    def registered(self) -> int:
        """Images the main model has registered."""
        return self.main.num_reg_images()

    def record(self, name: str, registered: int, t0: float, detail: str) -> SfmStep:
        """Append what a step started at ``t0`` (`time.perf_counter`) did."""
        self.steps.append(SfmStep(name, registered, time.perf_counter() - t0, detail))
        return self.steps[-1]


def extract_features(state: SfmState) -> None:
    """The database: cameras, images and their features (COLMAP's SIFT or prepare's)."""
    opt = state.opt
    t0 = time.perf_counter()
    create_database(state.db_path, state.images, state.image_dir, opt, state.features)
    step = state.record("features", 0, t0, opt.features)
    state.log(f"sfm: features ({opt.features}) for {len(state.images)} images in {step.seconds:.1f} s")


def match_and_verify(state: SfmState) -> None:
    """Match and verify the chosen pairs; hold far-apart pairs out of the first mapping pass;
    with prepare's features, add its matches where COLMAP's are weaker."""
    opt, db_path = state.opt, state.db_path
    t0 = time.perf_counter()
    pairs = image_pairs(state.images, opt)
    match_pairs(db_path, state.work, pairs, opt)
    detail = f"{len(pairs)} pairs"
    if opt.merge_models or opt.link_leftovers:
        state.verified = verified_matches(db_path)
    if opt.loop_filter:
        state.held = hold_out_far_pairs(db_path, state.images, opt)
        detail += f", {len(state.held)} far-apart pairs held out"
    if opt.features == "prepare" and opt.prepare_matches:
        detail += f", {import_prepare_matches(db_path, state.images, state.matches, opt)} pairs from prepare's matches"
    step = state.record("matching", 0, t0, detail)
    state.log(f"sfm: matching {detail} in {step.seconds:.1f} s")


def map_first_pass(state: SfmState) -> None:
    """Incremental mapping: COLMAP's own initial-pair thresholds first, the relaxed ones only
    if those register too few frames.  Raises WsclocError when no model comes out."""
    opt, db_path, image_dir, work = state.opt, state.db_path, state.image_dir, state.work
    t0 = time.perf_counter()
    init_note = ""
    if opt.relaxed:
        models = map_images(db_path, image_dir, work / "models-strict", pipeline_options(opt, relaxed_init=False))
        best = models[0].num_reg_images() if models else 0
        if best < opt.strict_init_min_fraction * len(state.images):
            relaxed_models = map_images(db_path, image_dir, work / "models", pipeline_options(opt))
            if relaxed_models and relaxed_models[0].num_reg_images() > best:
                models, init_note = relaxed_models, ", relaxed initial pair"
    else:
        models = map_images(db_path, image_dir, work / "models", pipeline_options(opt))
    if not models or models[0].num_reg_images() == 0:
        raise WsclocError(
            f"COLMAP reconstructed no model from {len(state.images)} frames (no initial pair with enough "
            f"verified matches); try a smaller --every, images with more texture, or relaxed thresholds"
        )
    state.models, state.main = models, models[0]
    state.model_sizes = [m.num_reg_images() for m in models]
    sizes = state.model_sizes
    step = state.record("mapping", state.registered, t0, f"models of {sizes} images{init_note}")
    state.log(f"sfm: mapping: models of {sizes} images{init_note} in {step.seconds:.1f} s")


def check_far_pairs(state: SfmState) -> None:
    """Put back the held-out far-apart pairs that the model's poses do not contradict."""
    if not state.held:
        return
    t0 = time.perf_counter()
    restored, rejected = restore_far_pairs(state.db_path, state.held, state.main, state.opt)
    state.record("loop check", state.registered, t0,
                 f"{restored} far-apart pairs restored, {rejected} contradict the model")
    state.log(f"sfm: far-apart pairs: {restored} restored, {rejected} rejected (contradict the model)")


def register_leftovers(state: SfmState) -> None:
    """Continue mapping from the main model with relaxed registration thresholds.  Each pass
    triangulates the points of the frames it adds, which can be what the next frame needs (a
    chain of frames leaving the model's coverage): repeat while it helps."""
    opt, n_images = state.opt, len(state.images)
    if not opt.register_leftovers or state.registered >= n_images:
        return
    t0 = time.perf_counter()
    before = state.registered
    for round_ in range(opt.leftover_rounds):
        start = state.work / f"start{round_}"
        shutil.rmtree(start, ignore_errors=True)
        start.mkdir()
        state.main.write(str(start))
        cont = map_images(state.db_path, state.image_dir, state.work / f"leftovers{round_}",
                          pipeline_options(opt, leftovers=True), input_path=start)
        if not cont or cont[0].num_reg_images() <= state.registered:
            break
        state.main = cont[0]
        if state.registered == n_images:
            break
    step = state.record("leftovers", state.registered, t0, f"{state.registered - before} more frames")
    state.log(f"sfm: registering leftovers: {state.registered} registered in {step.seconds:.1f} s")


def take_main_poses(state: SfmState) -> None:
    """The main model's poses: the steps after this add to them and drop from them."""
    state.poses = c2w_by_image_name(state.main)


def merge_smaller_models(state: SfmState) -> None:
    """Poses of frames only a smaller model of the first pass has, moved into the main model's
    frame (`merge.merge_models`)."""
    opt = state.opt
    if not opt.merge_models or len(state.models) < 2 or len(state.poses) >= len(state.images):
        return
    t0 = time.perf_counter()
    added, state.merged_points, notes, state.not_merged, state.merge_rotations = merge_models(
        state.main, state.models[1:], state.verified, opt, state.name_of)
    state.merge_frame = c2w_by_image_name(state.main)
    state.merged = sorted(added)
    state.poses.update(added)
    detail = f"{len(added)} poses from smaller models" + "".join(f"; {n}" for n in notes)
    state.record("merge", len(state.poses), t0, detail)
    state.log(f"sfm: merging models: {len(added)} more poses")
    for n in notes:
        state.log(f"sfm:   {n}")


def check_poses(state: SfmState) -> None:
    """Drop registered poses that contradict their verified matches (`checks.contradicted_poses`)."""
    if not state.opt.check_poses or len(state.poses) <= 2:
        return
    t0 = time.perf_counter()
    state.contradicted = contradicted_poses(state.db_path, state.poses, state.main, state.opt)
    for n in state.contradicted:
        state.poses.pop(n)
    state.merged = [n for n in state.merged if n not in state.contradicted]
    state.record("pose check", len(state.poses), t0,
                 f"{len(state.contradicted)} registered poses contradict their matches")
    state.log(f"sfm: pose check: {len(state.contradicted)} registered poses contradict their verified matches, "
              f"dropped")


def _link_round(state: SfmState, round_: int, notes: list[str]) -> bool:
    """One round of the relative-pose step: pose the frames it can (`link.link_poses`), then
    COLMAP triangulates their matches and registers what follows from the new points (the rest
    of a chain of frames).  False when there was nothing left to pose or nothing was posed."""
    opt, db_path, image_dir, work = state.opt, state.db_path, state.image_dir, state.work
    missing = [im.image for im in state.images if im.image not in state.poses]
    if not missing:
        return False
    linked, state.not_linked, rotated = link_poses(db_path, image_dir, state.main, state.images, missing,
                                                   state.verified, opt, state.dense, state.name_of)
    state.link_rotations.update(rotated)
    if not linked:
        return False
    add_posed_images(state.main, db_path, {n: c2w for n, (c2w, _) in linked.items()})
    tri = work / f"linked{round_}"
    shutil.rmtree(tri, ignore_errors=True)
    tri.mkdir()
    po = pipeline_options(opt, leftovers=True)
    state.main = pycolmap.triangulate_points(state.main, str(db_path), str(image_dir), str(tri), clear_points=False,
                                             options=po)
    cont = map_images(db_path, image_dir, work / f"linked-leftovers{round_}", po, input_path=tri)
    if cont and cont[0].num_reg_images() >= state.registered:
        state.main = cont[0]
    registered = registered_names(state.main)
    name_of = state.name_of
    for n, (_, how) in linked.items():
        if n in registered:
            state.linked.append(n)
            notes.append(f"{name_of[n]}: {how}")
    state.poses.update(c2w_by_image_name(state.main))
    return True


def link_leftovers(state: SfmState) -> None:
    """Pose the frames still without one (or dropped by the pose check) from relative poses,
    in rounds (`_link_round`)."""
    opt = state.opt
    if not opt.link_leftovers or len(state.poses) >= len(state.images):
        return
    t0 = time.perf_counter()
    state.posed_before_link = set(state.poses)
    notes: list[str] = []
    # Frames the pose check dropped leave the model, so they can be posed afresh.
    for n in state.contradicted:
        img = state.main.find_image_with_name(n)
        if img is not None and img.has_pose:
            state.main.deregister_frame(img.frame_id)
    for round_ in range(opt.leftover_rounds):
        if not _link_round(state, round_, notes):
            break
    in_model = registered_names(state.main)
    state.merged = [n for n in state.merged if n not in in_model]
    detail = (f"{len(state.linked)} frames posed from relative poses, "
              f"{len(state.poses) - len(state.posed_before_link)} in all")
    state.record("link", len(state.poses), t0, detail + "".join(f"; {n}" for n in notes))
    state.log(f"sfm: relative poses: {detail}")
    for n in notes:
        state.log(f"sfm:   {n}")


def check_linked_poses(state: SfmState) -> None:
    """The frames the relative-pose step added must fit their verified matches too."""
    before = state.posed_before_link
    if before is None or not state.opt.check_poses or len(state.poses) <= len(before):
        return
    again = contradicted_poses(state.db_path, state.poses, state.main, state.opt)
    new_here = {n: why for n, why in again.items() if n not in before}
    for n in new_here:
        state.poses.pop(n)
    state.linked = [n for n in state.linked if n not in new_here]
    state.contradicted = {**{n: w for n, w in state.contradicted.items() if n not in state.poses}, **new_here}
    state.log(f"sfm: pose check after them: {len(new_here)} contradict their verified matches, dropped")


def explain_unposed(state: SfmState) -> None:
    """Why each frame still without a pose has none: what the database and the model show
    (`checks.explain_unregistered`), the merge's and the relative-pose step's reasons added."""
    missing = [im.image for im in state.images if im.image not in state.poses and im.image not in state.contradicted]
    reasons = explain_unregistered(state.db_path, state.main, missing, state.opt, merged=state.merged) if missing else {}
    for n in missing:
        if n in state.not_merged:
            reasons[n] += f"; {state.not_merged[n]}"
    reasons.update(state.contradicted)
    for n in reasons:
        if n in state.not_linked:
            reasons[n] += f"; relative poses: {state.not_linked[n]}"
    state.reasons = reasons


def orient_unposed(state: SfmState) -> None:
    """The frames still without a pose whose rotation is known (``state.oriented``: image name
    -> (c2w rotation, how)): a smaller model's where one exists (bundle-adjusted), else the
    relative-pose step's.  Where both exist they must agree within
    ``orient_max_disagreement_deg``, else neither is trusted and the frame is left out (the
    reason is added to its explanation, so this step comes after `explain_unposed`)."""
    opt = state.opt
    if not opt.orient_unplaced:
        return
    # the main model's frame may have turned since the merge (the relative-pose step maps on):
    # the merge's rotations follow the turn of the frames registered then and now
    now = {n: c2w for n, c2w in state.poses.items() if n in state.merge_frame}
    turn = project_to_so3(sum(now[n][:3, :3] @ state.merge_frame[n][:3, :3].T for n in now)) if now else np.eye(3)
    for n in [im.image for im in state.images if im.image not in state.poses]:
        merged, linked = state.merge_rotations.get(n), state.link_rotations.get(n)
        if merged is not None:
            merged = (turn @ merged[0], merged[1])
        if merged is not None and linked is not None:
            off = rotation_distance(merged[0], linked[0], degrees=True)
            if off > opt.orient_max_disagreement_deg:
                state.reasons[n] = (state.reasons.get(n, "") + f"; its rotations from {merged[1]} and from "
                                    f"{linked[1]} disagree by {off:.1f} deg: none is used")
                continue
            state.oriented[n] = (merged[0], f"{merged[1]}; agrees with {linked[1]} to {off:.2f} deg")
        elif merged is not None or linked is not None:
            state.oriented[n] = merged or linked


STEPS: tuple[Callable[[SfmState], None], ...] = (
    extract_features,
    match_and_verify,
    map_first_pass,
    check_far_pairs,
    register_leftovers,
    take_main_poses,
    merge_smaller_models,
    check_poses,
    link_leftovers,
    check_linked_poses,
    explain_unposed,
    orient_unposed,
)


def sfm_result(state: SfmState) -> SfmResult:
    """The result under frame names: poses, the intrinsics used (COLMAP's, refined if asked,
    for frames in the model; the given ones for merged frames), the model's points plus the
    merged models' (grey, no error), and the reasons."""
    main, name_of = state.main, state.name_of
    template = {im.name: im.intrinsics for im in state.images}
    cams = {cid: cam for cid, cam in main.cameras.items()}
    intrinsics: dict[str, Intrinsics] = {}
    for img in main.images.values():
        if img.has_pose and img.name in name_of and img.name in state.poses:
            n = name_of[img.name]
            intrinsics[n] = intrinsics_from_colmap(cams[img.camera_id], template[n])
    for n_img in state.merged:
        n = name_of[n_img]
        intrinsics[n] = template[n]
    pts = list(main.points3D.values())
    xyz = np.array([p.xyz for p in pts], dtype=np.float64).reshape(-1, 3)
    rgb = np.array([p.color for p in pts], dtype=np.uint8).reshape(-1, 3)
    err = np.array([p.error for p in pts], dtype=np.float64).reshape(-1)
    merged_points = state.merged_points
    if len(merged_points):
        xyz = np.concatenate([xyz, merged_points])
        rgb = np.concatenate([rgb, np.full((len(merged_points), 3), 128, np.uint8)])
        err = np.concatenate([err, np.full(len(merged_points), np.nan)])
    return SfmResult(
        poses={name_of[k]: v for k, v in state.poses.items() if k in name_of},
        intrinsics=intrinsics,
        points_xyz=xyz, points_rgb=rgb, points_error=err,
        unregistered={name_of[k]: v for k, v in state.reasons.items()},
        merged=[name_of[k] for k in state.merged],
        linked=[name_of[k] for k in state.linked if k in state.poses],
        oriented={name_of[k]: v for k, v in state.oriented.items() if k in name_of},
        steps=state.steps, model_sizes=state.model_sizes,
    )


def _quiet_colmap() -> None:
    # COLMAP logs every step at INFO through glog; keep warnings and errors only.
    pycolmap.logging.minloglevel = 1


def run_sfm(
    images: list[SfmImage],
    image_dir: str | os.PathLike,
    work_dir: str | os.PathLike,
    options: SfmOptions | None = None,
    features: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
    matches: dict[tuple[str, str], np.ndarray] | None = None,
    log: Callable[[str], None] | None = None,
) -> SfmResult:
    """Reconstruct ``images`` (found under ``image_dir``) with COLMAP, through `STEPS`.

    features: frame name -> (keypoints (N, 2) xy, descriptors (N, 128)), needed for
    ``features="prepare"``; matches: (name_a, name_b) -> (M, 2) keypoint index pairs into
    those features (prepare's verified matches).  ``work_dir`` receives the
    database and the intermediate models (delete it afterwards if not needed).
    Raises WsclocError when COLMAP builds no model at all.
    """
    opt = options or SfmOptions()
    image_dir, work = Path(image_dir), Path(work_dir)
    if not images:
        raise WsclocError("no images to reconstruct")
    check_images(images, image_dir)
    work.mkdir(parents=True, exist_ok=True)
    _quiet_colmap()
    pycolmap.set_random_seed(opt.seed)
    state = SfmState(images, image_dir, work, opt, log or (lambda s: None), features, matches)
    if state.db_path.exists():
        state.db_path.unlink()
    for step in STEPS:
        step(state)
    return sfm_result(state)
