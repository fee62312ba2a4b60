"""Dataset formats: readers into a `wscloc.scene.Scene`, writers out of one.

Public API:
load_scene, detect_format, write_scene, READERS, WRITERS (from .scenes), and the COLMAP text
model helpers write_colmap_text, read_colmap_poses, read_colmap_flags (from .colmap).
Format details: each module's docstring and docs/FORMATS.md.
"""

from __future__ import annotations

from .colmap import read_colmap_flags, read_colmap_poses, write_colmap_text
from .scenes import READERS, WRITERS, detect_format, load_scene, write_scene

__all__ = ["load_scene", "detect_format", "write_scene", "READERS", "WRITERS", "write_colmap_text",
           "read_colmap_poses", "read_colmap_flags"]
