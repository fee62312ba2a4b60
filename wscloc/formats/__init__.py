"""Dataset formats: readers into a `wscloc.scene.Scene`, writers out of one.

Public API (imported lazily, so ``wscloc --help`` does not pay for numpy/scipy/pycolmap):
load_scene, detect_format, write_scene, READERS, WRITERS (from .scenes), and the COLMAP text
model helpers write_colmap_text, read_colmap_poses, read_colmap_flags (from .colmap).
Format details: each module's docstring and docs/FORMATS.md.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "load_scene": "scenes",
    "detect_format": "scenes",
    "write_scene": "scenes",
    "READERS": "scenes",
    "WRITERS": "scenes",
    "write_colmap_text": "colmap",
    "read_colmap_poses": "colmap",
    "read_colmap_flags": "colmap",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
