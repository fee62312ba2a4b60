"""A dense-SfM reference for a run whose dataset has no ground truth (`wscloc eval --reference
dense`), the protocol of the paper's Table 3: COLMAP with its own defaults (the ``colmap-defaults``
SfM preset: exhaustive matching, intrinsics refined) on every frame of the run, the kept training
frames and the evaluation frames together, so each sparse-view result is compared with what SfM
makes of the denser set.

The model is built once into RUN/reference/dense/ (a COLMAP text model plus reference.json) and
reused.  Its poses stand in for ground truth: in the reference's own arbitrary units, and with
its own errors (a rotationally symmetric object can fool it too), so the report calls them a
reference, never ground truth.  Reference poses off the capture's continuous path (a stretch
placed on the wrong side of the object: `wscloc.geometry.continuity`) are left out.
"""

from __future__ import annotations

import shutil
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Callable

import numpy as np

from .errors import WsclocError
from .formats.colmap import find_model, read_colmap_poses, write_colmap_text
from .geometry.continuity import untrusted_frames
from .io import atomic_directory, atomic_write_json, read_json
from .run_dir import RunDir, RunFrame
from .sfm import SfmImage, SfmOptions, run_sfm

REFERENCE_JSON = "reference.json"
DENSE = "dense"
REFERENCES = (DENSE,)


def build_dense_reference(run: RunDir, log: Callable[[str], None], threads: int = -1) -> dict[str, np.ndarray]:
    """Frame name -> reference c2w (4, 4) for the frames the dense model registered; built into
    RUN/reference/dense/ unless it is there already."""
    out = run.reference_dir(DENSE)
    if not (out / REFERENCE_JSON).is_file():
        frames = run.frames()
        images = [SfmImage(f.name, f.image, f.sequence, f.time_index, f.intrinsics) for f in frames]
        log(f"eval: building the dense-SfM reference of all {len(frames)} frames (COLMAP defaults) in {out}")
        work = Path(tempfile.mkdtemp(prefix="wscloc-reference-"))
        try:
            res = run_sfm(images, run.images_dir, work, SfmOptions.from_preset("colmap-defaults", num_threads=threads),
                          log=log)
        finally:
            shutil.rmtree(work, ignore_errors=True)
        untrusted = untrusted_frames(frames, res.poses)
        for name, why in untrusted.items():
            log(f"eval: reference pose of {name} not used: {why}")
        with atomic_directory(out, overwrite=True) as tmp:
            write_colmap_text(tmp, [(f.name, res.intrinsics[f.name], res.poses[f.name]) for f in frames
                                    if f.name in res.poses], res.points_xyz, colors=res.points_rgb)
            atomic_write_json(tmp / REFERENCE_JSON, {
                "kind": DENSE, "how": "COLMAP defaults (SfM preset colmap-defaults) on every frame of the run",
                "frames": len(frames), "registered": len(res.poses), "unregistered": res.unregistered,
                "untrusted": untrusted})
    if find_model(out) is None:
        raise WsclocError(f"{out}: the dense-SfM reference holds no model; remove the folder to rebuild it")
    # The reference checks itself as the labels do: poses off the capture's continuous path
    # would pass as truth and make right answers look wrong.
    untrusted = read_json(out / REFERENCE_JSON).get("untrusted", {})
    return {name: c2w for name, (_, c2w) in read_colmap_poses(out).items() if name not in untrusted}


def with_reference(frames: list[RunFrame], poses: dict[str, np.ndarray]) -> list[RunFrame]:
    """The frames with the reference poses in place of ground truth (None where it has none)."""
    return [replace(f, gt_c2w=poses.get(f.name)) for f in frames]


def reference_summary(run: RunDir, kind: str) -> dict:
    """reference.json of RUN/reference/KIND/."""
    return read_json(run.reference_dir(kind) / REFERENCE_JSON)
