"""The torch device behind every ``--device`` option."""

from __future__ import annotations

import torch

from .errors import WsclocError


def pick_device(name: str | None = "auto") -> torch.device:
    """The device for a ``--device`` value: None, "" and "auto" mean CUDA when it is available,
    else the CPU; any other value is a torch device name ("cpu", "cuda", "cuda:1", ...).  A
    name torch does not know, or CUDA on a machine without it, is a WsclocError naming the
    value."""
    if name in (None, "", "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(name)
    except RuntimeError as e:
        raise WsclocError(f"--device {name!r}: {e}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise WsclocError(f"--device {name!r}: CUDA is not available on this machine")
    return dev
