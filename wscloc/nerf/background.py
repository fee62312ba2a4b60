"""A learned background behind the field's volume: the colour of a ray that leaves the scene.

Outdoor scenes have sky: no surface, no depth, on every ray that leaves the street.  Without a
background, the field must paint the sky on the walls of its volume (floaters at the far
bound, in the way of every later render-and-match and depth).  The background is a small MLP
of the world ray direction (a few frequencies) and the frame's appearance code (the sky's
exposure changes with the frame's), composited behind the static field:
rgb += (1 - opacity) * background(direction, appearance).  Depth is untouched: a background
pixel has low opacity, so its depth is NaN, as for any empty ray.
"""

from __future__ import annotations

import torch
from torch import nn

from .encodings import PositionalEncoding
from .render import RenderOutput


class SkyBackground(nn.Module):
    def __init__(self, appearance_dim: int, width: int = 64, freqs: int = 4):
        super().__init__()
        self.encode = PositionalEncoding(3, freqs)
        self.mlp = nn.Sequential(nn.Linear(self.encode.out_dim + appearance_dim, width), nn.ReLU(),
                                 nn.Linear(width, width), nn.ReLU(), nn.Linear(width, 3))

    def forward(self, unit_dirs: torch.Tensor, appearance: torch.Tensor) -> torch.Tensor:
        """(R, 3) unit world directions, (R, A) appearance codes -> (R, 3) colour in [0, 1]."""
        x = torch.cat([self.encode(unit_dirs), appearance.to(unit_dirs.dtype)], -1)
        return torch.sigmoid(self.mlp(x))


def composite_background(out: RenderOutput, colour: torch.Tensor) -> RenderOutput:
    """Put ``colour`` (R, 3) behind every colour of ``out`` by its opacity (in place)."""
    behind = (1.0 - out.opacity.clamp(0.0, 1.0))[:, None] * colour.to(out.rgb.dtype)
    same = out.rgb_static is out.rgb
    out.rgb = out.rgb + behind
    if out.rgb_static is not None:
        out.rgb_static = out.rgb if same else out.rgb_static + behind
    if out.rgb_coarse is not None and out.opacity_coarse is not None:
        out.rgb_coarse = out.rgb_coarse + (1.0 - out.opacity_coarse.clamp(0.0, 1.0))[:, None] * colour.to(out.rgb.dtype)
    return out
