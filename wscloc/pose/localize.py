"""Localization: poses of new images from a trained regressor, in the hloc format.

Output, one line per image (the hloc / visuallocalization.net format, `wscloc.formats.hloc`)::

    name qw qx qy qz tx ty tz

with (q, t) the world-to-camera pose (cam_from_world; q unit, w >= 0) in the *label frame*
(the frame of the labels the regressor was trained on).  Beside it, FILE.json says which
frame that is and, when the kept training frames had ground truth, the Sim(3) from the label
frame to ground truth (x_gt = s R x + t, Umeyama on the training frames' camera centres),
so users can map the poses to metres; `localize_run` then also writes FILE_gt.EXT, the same
poses in ground-truth units.  Names are the image paths as given.

By default each pose is refined against the run's radiance field (`wscloc.pose.refine`);
FILE.json's "refinement" then holds, per image, the evidence (inliers, inlier ratio,
reprojection error, agreement between starts), the calibrated probability that the pose is
within 0.25 m / 2 deg, whether the answer is the refined pose or fell back to the regressor's
(and why), and the regressor's own pose (qw qx qy qz tx ty tz).

Query images (see `data.read_query_image`): RGB or RGBA; another size with the training
aspect ratio is resized with a warning; grey images, other channel layouts and other aspect
ratios are refused.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from PIL import Image, UnidentifiedImageError

from ..device import pick_device
from ..errors import WsclocError
from ..formats.common import IMAGE_SUFFIXES
from ..formats.hloc import format_hloc_line
from ..geometry import align_poses_sim3
from ..io import atomic_write_json, atomic_write_text
from ..nerf.checkpoint import latest_checkpoint
from ..run_dir import RunDir
from ..scene import natural_key
from . import data
from .models import PoseRegressor, load_model
from .refine import SUPPORT_QUANTILE, calibration_path, load_refiner, read_query
from .run_models import main_model

# PIL modes of colour images; others (I;16 depth maps, L masks) are not queries
COLOUR_MODES = ("RGB", "RGBA")


def expand_images(inputs: Sequence[str | Path]) -> tuple[list[Path], int]:
    """Image files from paths and directories, and how many files of the directories were
    skipped.  A directory gives its colour images in natural order; other files there (16-bit
    depth maps, grey masks, anything PIL cannot open) are skipped, so a dataset folder such as
    7-Scenes' (colour and depth side by side) can be given whole.  A file named explicitly is
    always taken (and refused later when it is not a colour image)."""
    out: list[Path] = []
    skipped = 0
    for item in inputs:
        p = Path(item)
        if p.is_dir():
            found = sorted((q for q in p.iterdir() if q.is_file() and q.suffix.lower() in IMAGE_SUFFIXES),
                           key=lambda q: natural_key(q.name))
            colour = [q for q in found if _is_colour(q)]
            skipped += len(found) - len(colour)
            if not colour:
                raise WsclocError(f"{p}: directory holds no colour images ({', '.join(IMAGE_SUFFIXES)}; "
                                  f"{len(found)} other image files skipped)")
            out += colour
        else:
            out.append(p)
    if not out:
        raise WsclocError("no images to localize (give image files or directories)")
    return out, skipped


def _is_colour(path: Path) -> bool:
    try:
        with Image.open(path) as im:
            return im.mode in COLOUR_MODES
    except (UnidentifiedImageError, OSError, SyntaxError):
        return False


@dataclass
class Localization:
    names: list[str]
    c2w: np.ndarray  # (N, 4, 4) float64, label frame
    meta: dict  # model.json of the regressor
    skipped: int = 0  # files of the given directories that are not colour images
    model_dir: str = ""  # the model, relative to RUN (when it came from a run)
    regressor_c2w: np.ndarray | None = None  # the regressor's own poses, when c2w holds refined ones
    refinement: dict | None = None  # the sidecar's "refinement" entry, when refined


class Localizer:
    """A trained regressor ready for batched inference."""

    def __init__(self, model: PoseRegressor, meta: dict, device: torch.device):
        self.model = model.eval()
        self.meta = meta
        self.device = device
        self.width, self.height = model.config.input_width, model.config.input_height
        self.train_size = tuple(meta.get("source_size") or ()) or None

    @classmethod
    def from_run(cls, run: str | Path | RunDir, device: str | None = None, name: str | None = None) -> "Localizer":
        """The run's model ``name`` (RUN/NAME or RUN/pose/NAME), by default its main one
        (`wscloc.pose.run_models.main_model`)."""
        run = run if isinstance(run, RunDir) else RunDir(run)
        run.check()
        dev = pick_device(device)
        chosen = main_model(run, name)
        model, meta = load_model(chosen.path, device=dev)
        frames = run.frames("train")
        meta = dict(meta, model_dir=chosen.name)
        if frames and not meta.get("source_size"):
            meta["source_size"] = [frames[0].intrinsics.width, frames[0].intrinsics.height]
        return cls(model, meta, dev)

    @torch.inference_mode()
    def localize(self, images: Sequence[str | Path], batch_size: int = 32) -> Localization:
        paths, skipped = expand_images(images)
        names = [str(p) for p in paths]
        for n in names:
            if any(c.isspace() for c in n):
                raise WsclocError(f"{n}: image names with white space cannot be written in the hloc format; rename it")
        out, resized = [], []
        for k in range(0, len(paths), batch_size):
            batch = []
            for p in paths[k:k + batch_size]:
                im, was_resized = data.read_query_image(p, self.width, self.height, self.train_size)
                batch.append(im)
                if was_resized:
                    resized.append(str(p))
            out.append(self.predict_images(batch, batch_size))
        if resized:
            w, h = self.train_size or (self.width, self.height)
            warnings.warn(
                f"{len(resized)} of {len(paths)} images are not {w}x{h} like the training images and were resized "
                f"(same aspect ratio), e.g. {resized[0]}", stacklevel=2,
            )
        return Localization(names, np.concatenate(out), self.meta, skipped, self.meta.get("model_dir", ""))

    @torch.inference_mode()
    def predict_images(self, images: Sequence[np.ndarray], batch_size: int = 32) -> np.ndarray:
        """Poses (N, 4, 4), label frame, of uint8 RGB images (any size of the training aspect)."""
        out = [np.zeros((0, 4, 4))]
        for k in range(0, len(images), batch_size):
            batch = np.stack([data.resize_rgb(im, self.width, self.height) for im in images[k:k + batch_size]])
            out.append(self.model.predict(data.to_float(data.to_tensor(batch), self.device)).cpu().numpy())
        return np.concatenate(out).astype(np.float64)


def write_hloc(path: str | Path, names: Sequence[str], c2w: np.ndarray, note: dict | None = None) -> None:
    """Write the hloc file (atomically) and, with ``note``, FILE.json beside it."""
    if len(names) != len(c2w):
        raise ValueError(f"{len(names)} names but {len(c2w)} poses")
    path = Path(path)
    text = "".join(format_hloc_line(n, p) + "\n" for n, p in zip(names, c2w))
    atomic_write_text(path, text)
    if note is not None:
        atomic_write_json(note_path(path), note)


def note_path(path: str | Path) -> Path:
    path = Path(path)
    return path.with_name(path.name + ".json")


def localization_note(meta: dict, run: RunDir | None = None) -> dict:
    note = {
        "format": "name qw qx qy qz tx ty tz: world-to-camera (cam_from_world), quaternion wxyz",
        "frame": f"the frame of the {meta.get('labels', '?')} labels the regressor was trained on (SfM labels: "
                 f"arbitrary units; label_to_ground_truth_sim3 maps them to ground truth when it is known)",
        "model": meta.get("model", {}).get("name"),
    }
    if meta.get("model_dir"):
        note["model_dir"] = meta["model_dir"]
    if run is not None:
        note["run"] = str(run.path)
    sim3 = meta.get("label_to_gt")
    if sim3:
        note["label_to_ground_truth_sim3"] = sim3
        note["how"] = "x_gt = scale * rotation @ x + translation maps camera centres; rotations R_gt = rotation @ R"
    else:
        note["label_to_ground_truth_sim3"] = None
    return note


def localize_run(run: str | Path | RunDir, images: Sequence[str | Path], out: str | Path, batch_size: int = 32,
                 device: str | None = None, name: str | None = None, refine: bool = True,
                 refine_config=None, log=lambda m: None) -> Localization:
    """Localize ``images`` with RUN's main trained regressor (or the one called ``name``: RUN/NAME
    or RUN/pose/NAME/), refine each pose against the run's radiance field unless ``refine`` is
    off (`wscloc.pose.refine`), and write ``out`` (+ out.json with, per image, the refinement's
    evidence and the regressor's own pose)."""
    run = run if isinstance(run, RunDir) else RunDir(run)
    if not images:
        raise WsclocError("no images to localize (give image files or directories)")
    localizer = Localizer.from_run(run, device=device, name=name)
    loc = localizer.localize(images, batch_size=batch_size)
    note = localization_note(loc.meta, run)
    note["refinement"] = None
    if refine and (latest_checkpoint(run.nerf_dir) is None or not run.nerf_config_json.is_file()):
        warnings.warn(f"{run.path} has no trained radiance field (`wscloc nerf {run.path}`): the poses are the "
                      f"regressor's, not refined", stacklevel=2)
    elif refine:
        loc, note["refinement"] = _refine(run, localizer, loc, refine_config, device, log)
    write_hloc(out, loc.names, loc.c2w, note)
    sim3 = loc.meta.get("label_to_gt")
    if sim3:  # the same poses in ground-truth units (metres), beside the label-frame file
        gt = align_poses_sim3(loc.c2w, sim3["scale"], np.asarray(sim3["rotation"]), np.asarray(sim3["translation"]))
        write_hloc(ground_truth_path(out), loc.names, np.asarray(gt),
                   {**note, "frame": "ground truth (metres), through label_to_ground_truth_sim3"})
    return loc


def _refine(run: RunDir, localizer: Localizer, loc: Localization, cfg, device, log) -> tuple[Localization, dict]:
    """The refined answers and the sidecar's "refinement" entry."""
    refiner = load_refiner(run, localizer, cfg, device=device, log=log)
    K = refiner.intrinsics
    answers = [refiner.refine(read_query(n, K), P) for n, P in zip(loc.names, loc.c2w)]
    c = refiner.cfg
    entry = {
        "what": "each pose placed against the run's radiance field from the regressor's pose and the kept frames "
                "most like the image (render, SIFT match, PnP); probability: the calibrated chance that the refined "
                f"pose is within {c.success_m:g} m / {c.success_deg:g} deg; below {c.min_probability:g}, or with "
                f"evidence weaker than {100 * (1 - SUPPORT_QUANTILE):.0f} % of the calibration's right placements on "
                f"{c.support_weaker} or more measures (weaker_than_calibration), the answer is the regressor's pose "
                "(refined: false, fell_back says why)",
        "calibration": str(calibration_path(run, localizer.meta.get("model_dir") or "pose").relative_to(run.path)),
        "min_probability": c.min_probability,
        "support_weaker": c.support_weaker,
        "refined": int(sum(a.refined for a in answers)),
        "images": {n: {**a.to_dict(), "regressor": [float(v) for v in format_hloc_line(n, P).split()[1:]]}
                   for n, a, P in zip(loc.names, answers, loc.c2w)},
    }
    c2w = np.stack([a.c2w for a in answers]) if answers else loc.c2w
    return Localization(loc.names, c2w, loc.meta, loc.skipped, loc.model_dir, loc.c2w, entry), entry


def ground_truth_path(path: str | Path) -> Path:
    """FILE_gt.EXT: the poses of FILE mapped to ground-truth units (written when the Sim(3) is known)."""
    path = Path(path)
    return path.with_name(f"{path.stem}_gt{path.suffix}")
