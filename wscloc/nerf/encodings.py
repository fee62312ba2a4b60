"""Encodings of WFT-NeRF's inputs: positions and directions (with the coarse-to-fine schedule),
the histogram appearance / transient codes (DFNet NeRF-H) and the explicit time encoding.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from ..scene import natural_key


def coarse_to_fine_weights(alpha: float | None, num_freqs: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """BARF weights of the ``num_freqs`` frequency bands (or grid levels) at annealing
    parameter ``alpha`` in [0, num_freqs]:  w_j = (1 - cos(pi * clamp(alpha - j, 0, 1))) / 2.

    ``alpha=None`` means full bandwidth (all ones).  Returns (num_freqs,).
    """
    if alpha is None:
        return torch.ones(num_freqs, device=device, dtype=dtype)
    j = torch.arange(num_freqs, device=device, dtype=dtype)
    return (1.0 - torch.cos(math.pi * torch.clamp(alpha - j, 0.0, 1.0))) / 2.0


def c2f_alpha(progress: float | None, num_levels: int, start: float, end: float) -> float | None:
    """alpha rising linearly from 0 at ``progress=start`` to ``num_levels`` at ``progress=end``;
    ``None`` (full bandwidth) for ``progress=None``."""
    if progress is None:
        return None
    frac = (float(progress) - start) / max(end - start, 1e-12)
    return min(max(frac, 0.0), 1.0) * num_levels


class PositionalEncoding(nn.Module):
    """gamma(x) = [x, w_0 sin(pi x), w_0 cos(pi x), ..., w_{L-1} sin(2^{L-1} pi x), ...].

    (N, D) -> (N, D * (1 + 2L)).  The raw input is always passed unweighted; band j is
    weighted by the coarse-to-fine weight w_j(alpha).  Frequencies are 2^j * pi because the
    scene is normalised to [-1, 1]^3 (the lowest band has one period over the cube).
    """

    def __init__(self, in_dim: int, num_freqs: int):
        super().__init__()
        self.in_dim = in_dim
        self.num_freqs = num_freqs
        self.register_buffer("freqs", (2.0 ** torch.arange(num_freqs, dtype=torch.float32)) * math.pi, persistent=False)

    @property
    def out_dim(self) -> int:
        return self.in_dim * (1 + 2 * self.num_freqs)

    def forward(self, x: torch.Tensor, alpha: float | None = None) -> torch.Tensor:
        if self.num_freqs == 0:
            return x
        xf = x[..., None, :] * self.freqs.to(x.dtype)[:, None]  # (N, L, D)
        w = coarse_to_fine_weights(alpha, self.num_freqs, x.device, x.dtype)[:, None]
        enc = torch.cat([torch.sin(xf) * w, torch.cos(xf) * w], -1)  # (N, L, 2D)
        return torch.cat([x, enc.flatten(-2)], -1)


class HistogramEmbedding(nn.Module):
    """DFNet NeRF-H histogram code: a 10-bin luminance histogram of integer percentages
    (0..100) indexes a *shared* embedding table (``vocab`` x ``per_bin``); the 10 rows are
    concatenated, giving a ``bins * per_bin``-d code (10 x 5 = 50-d appearance, 10 x 2 = 20-d
    transient).  DFNet's table has 1000 rows; only rows 0..100 are ever used.

    ``seen`` (a buffer) records which rows were used by training frames; ``snap_to_seen``
    replaces an unseen index by the nearest seen one, so a new image's code is made of trained
    rows instead of untrained (random) ones.
    """

    def __init__(self, bins: int = 10, per_bin: int = 5, vocab: int = 1000):
        super().__init__()
        self.bins, self.per_bin, self.vocab = bins, per_bin, vocab
        self.table = nn.Embedding(vocab, per_bin)
        nn.init.normal_(self.table.weight, std=0.1)
        self.register_buffer("seen", torch.zeros(vocab, dtype=torch.bool))

    @property
    def dim(self) -> int:
        return self.bins * self.per_bin

    def mark_seen(self, histograms: torch.Tensor) -> None:
        self.seen[histograms.reshape(-1).long().clamp(0, self.vocab - 1)] = True

    def snap(self, histograms: torch.Tensor) -> torch.Tensor:
        """Indices (..., bins) mapped to the nearest seen row (unchanged if none is seen)."""
        seen_idx = torch.nonzero(self.seen).flatten()
        if seen_idx.numel() == 0:
            return histograms
        h = histograms.long()
        nearest = torch.argmin((h[..., None] - seen_idx).abs(), dim=-1)
        return seen_idx[nearest]

    def forward(self, histograms: torch.Tensor, snap_to_seen: bool = False) -> torch.Tensor:
        """(B, bins) integer percentages -> (B, bins * per_bin)."""
        if histograms.shape[-1] != self.bins:
            raise ValueError(f"histograms must have {self.bins} bins, got shape {tuple(histograms.shape)}")
        h = self.snap(histograms) if snap_to_seen else histograms.long()
        return self.table(h.clamp(0, self.vocab - 1)).flatten(-2)


class TimeEncoding(nn.Module):
    """Explicit per-frame time encoding (paper III-A, "Explicit time encoding").

    Each training frame has a time coordinate tau in [0, 1] (:func:`time_coordinates`: frames
    ordered by sequence then time index, so adjacent captures have adjacent tau).  Modes:

    * ``"sinusoidal"`` (default): [sin(2^k pi tau), cos(2^k pi tau)], k = 0..F-1 -> 2F-d.
      Fixed, smooth in tau, so nearby frames get nearby codes and an interpolated tau (a new
      view between two frames) is meaningful; it adds no per-frame free parameters that could
      absorb pose error.
    * ``"learned"``: one learned 2F-d code per training frame (NeRF-W style latent), linear
      interpolation between frames for a fractional frame position.
    * ``"none"``: 0-d (the no-time-encoding ablation).
    """

    def __init__(self, mode: str = "sinusoidal", num_freqs: int = 8, num_frames: int = 0):
        super().__init__()
        if mode not in ("sinusoidal", "learned", "none"):
            raise ValueError(f"time encoding must be sinusoidal, learned or none, got {mode!r}")
        self.mode, self.num_freqs, self.num_frames = mode, num_freqs, num_frames
        self.register_buffer("freqs", (2.0 ** torch.arange(num_freqs, dtype=torch.float32)) * math.pi, persistent=False)
        if mode == "learned":
            self.codes = nn.Parameter(torch.zeros(max(num_frames, 1), 2 * num_freqs))
            nn.init.normal_(self.codes, std=0.01)
        else:
            self.codes = None

    @property
    def dim(self) -> int:
        return 0 if self.mode == "none" else 2 * self.num_freqs

    def forward(self, tau: torch.Tensor) -> torch.Tensor:
        """tau: (B,) in [0, 1] -> (B, dim)."""
        if self.mode == "none":
            return tau.new_zeros(tau.shape + (0,))
        if self.mode == "sinusoidal":
            a = tau[..., None] * self.freqs.to(tau.dtype)
            return torch.cat([torch.sin(a), torch.cos(a)], -1)
        # learned: tau * (num_frames - 1) is a (fractional) frame position
        pos = tau.clamp(0, 1) * max(self.num_frames - 1, 0)
        lo = pos.floor().long().clamp(0, max(self.num_frames - 1, 0))
        hi = (lo + 1).clamp(max=max(self.num_frames - 1, 0))
        w = (pos - lo.to(pos.dtype))[..., None]
        return self.codes[lo] * (1 - w) + self.codes[hi] * w


def time_coordinates(sequences: list[str], time_indices: list[int]) -> list[float]:
    """tau in [0, 1] for each training frame: frames are ranked by (sequence order, time
    index), and the rank is spread evenly over [0, 1].  Rank (not the raw index) is used so
    the code resolution matches the number of kept frames at any subsampling.

    With the learned mode tau * (n - 1) is the frame's rank exactly.
    """
    order = sorted(range(len(sequences)), key=lambda i: (natural_key(sequences[i]), time_indices[i]))
    n = len(order)
    tau = [0.0] * n
    for rank, i in enumerate(order):
        tau[i] = rank / (n - 1) if n > 1 else 0.0
    return tau
