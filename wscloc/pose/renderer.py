"""What WFT-Pose needs from the frozen radiance field: a small protocol.

Random view synthesis renders colour images at new poses; the inter-frame loss renders depth
at a few pixels, differentiably with respect to the camera pose.  Anything with these two
methods works: the trained WFT-NeRF of a run (:func:`load_renderer`), or in tests an exact
analytic scene.

Conventions: poses are camera-to-world (B, 4, 4) in the frame of the labels the field was
trained with (RUN/labels/refined), OpenCV camera axes; depth is z-depth (distance along the
optical axis, as `geometry.camera.pixel_to_ray` uses) in label units, NaN where nothing was
hit.  ``frames`` names training frames: the field uses that frame's time code and appearance
code (TE-based RVS renders each synthetic view with its source frame's codes).
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol, Sequence, runtime_checkable

import torch

from ..errors import WsclocError
from ..geometry.camera import Intrinsics
from ..nerf import api as nerf_api
from ..nerf.checkpoint import latest_checkpoint
from ..run_dir import RunDir


@runtime_checkable
class Renderer(Protocol):
    def render_rgb(self, c2w: torch.Tensor, intrinsics: Intrinsics, frames: Sequence[str]) -> torch.Tensor:
        """Colour images (B, H, W, 3) float in [0, 1] at poses c2w (B, 4, 4), image size and
        pinhole of ``intrinsics``, with the codes of training frames ``frames`` (B names).
        No gradient needed."""
        ...

    def render_depth_at(
        self, c2w: torch.Tensor, uv: torch.Tensor, intrinsics: Sequence[Intrinsics], frames: Sequence[str]
    ) -> torch.Tensor:
        """z-depth (B, M) at pixels uv (B, M, 2) of cameras c2w (B, 4, 4) with pinholes
        ``intrinsics`` (B), codes of ``frames`` (B names).  Differentiable with respect to c2w."""
        ...


def load_renderer(run, device: torch.device | str = "cpu") -> Renderer:
    """The frozen WFT-NeRF of a run (RUN/nerf/) as a :class:`Renderer`."""
    run = run if isinstance(run, RunDir) else RunDir(run)
    nerf_dir = run.nerf_dir
    if not Path(nerf_dir).is_dir():
        raise WsclocError(
            f"{nerf_dir}: no trained radiance field; run `wscloc nerf {run.path}` first, "
            f"or train without it (`--no-rvs --no-if`)"
        )
    renderer = nerf_api.load_pose_renderer(run, device=device)
    if not getattr(renderer, "identity", ""):
        # which field rendered a cached view, and how: the latest checkpoint's name, size and
        # time, so a retrained radiance field never reuses views rendered by the old one, and
        # the image renders' sampling (``wscloc.nerf.proposal``), so neither does another sampler
        last = latest_checkpoint(nerf_dir)
        if last is not None:
            st = last.stat()
            occ = getattr(renderer.nerf.model.field, "occupancy", None)
            sampling = "" if occ is None else \
                f":{occ.cfg.proposal_resolution}/{occ.cfg.inference_proposals}/{occ.cfg.inference_samples}"
            renderer.identity = f"{last.name}:{st.st_size}:{st.st_mtime_ns}{sampling}"
    return renderer
