"""The WFT-NeRF model: a field backend plus the conditioning codes (histogram appearance and
transient embeddings, time encoding) and the per-frame code table of the training frames.

Everything a render needs except the camera poses lives here, so a checkpoint's ``model.*``
tensors and the config rebuild it exactly (the rendering API loads it without the trainer).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from .background import SkyBackground
from .encodings import HistogramEmbedding, TimeEncoding
from .field import FieldSpec, RadianceField, build_field

HIST_BINS = 10


class WFTNeRF(nn.Module):
    """field: a RadianceField; histograms (F, 10) int percentages and tau (F,) time
    coordinates of the training frames (buffers)."""

    def __init__(self, field: RadianceField, appearance: HistogramEmbedding, transient: HistogramEmbedding | None,
                 time: TimeEncoding, histograms: np.ndarray, tau: np.ndarray):
        super().__init__()
        self.field = field
        self.appearance = appearance
        self.transient = transient
        self.time = time
        self.register_buffer("histograms", torch.as_tensor(np.asarray(histograms), dtype=torch.long).reshape(-1, HIST_BINS))
        self.register_buffer("tau", torch.as_tensor(np.asarray(tau), dtype=torch.float32).reshape(-1))
        self.appearance.mark_seen(self.histograms)
        if self.transient is not None:
            self.transient.mark_seen(self.histograms)

    @property
    def num_frames(self) -> int:
        return self.histograms.shape[0]

    def codes(self, histograms: torch.Tensor, tau: torch.Tensor, snap_to_seen: bool = False):
        """Codes for histograms (B, 10) and time coordinates (B,): appearance (B, A),
        transient (B, T), time (B, E)."""
        app = self.appearance(histograms, snap_to_seen=snap_to_seen)
        if self.transient is not None:
            trn = self.transient(histograms, snap_to_seen=snap_to_seen)
        else:
            trn = app.new_zeros(app.shape[0], 0)
        return app, trn, self.time(tau.to(app.dtype))

    def frame_codes(self, idx: torch.Tensor | None = None):
        """Codes of training frames ``idx`` (B,) (all when None)."""
        h = self.histograms if idx is None else self.histograms[idx]
        t = self.tau if idx is None else self.tau[idx]
        return self.codes(h, t)


def build_model(cfg, histograms: np.ndarray, tau: np.ndarray) -> WFTNeRF:
    """WFTNeRF for a :class:`wscloc.nerf.config.NerfConfig` and the training frames' histograms
    (F, 10) and time coordinates (F,)."""
    n = len(tau)
    time = TimeEncoding(cfg.time_encoding, cfg.time_freqs, num_frames=n)
    appearance = HistogramEmbedding(HIST_BINS, cfg.appearance_per_bin, cfg.embedding_vocab)
    transient = HistogramEmbedding(HIST_BINS, cfg.transient_per_bin, cfg.embedding_vocab) if cfg.transient else None
    spec = FieldSpec(
        appearance_dim=appearance.dim, transient_dim=transient.dim if transient is not None else 0,
        time_dim=time.dim, transient=cfg.transient, coarse_to_fine=cfg.coarse_to_fine,
        c2f_range=(cfg.c2f_start, cfg.c2f_end),
    )
    field = build_field(cfg.backend, spec, cfg.field_options)
    if cfg.background == "sky":
        field.background = SkyBackground(appearance.dim)
    return WFTNeRF(field, appearance, transient, time, histograms, tau)
