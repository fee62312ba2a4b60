"""Pose files in the hloc / visuallocalization.net format: one line per image::

    name qw qx qy qz tx ty tz

with (q, t) the world-to-camera pose (cam_from_world; q wxyz, unit, w >= 0 when written).
Blank lines are skipped; ``#`` at the start of a line or after white space starts a comment
(image names may contain ``#``).  Conventions: docs/CONVENTIONS.md.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..errors import WsclocError
from ..geometry.lie import pose_from_rt, pose_inverse
from ..geometry.rotations import matrix_to_quat_wxyz, quat_wxyz_to_matrix

_COMMENT = re.compile(r"(?:^|\s)#")
# written quaternions are unit to 1e-16; a hand-typed one with a few digits is within this
_UNIT_TOLERANCE = 1e-3


def format_hloc_line(name: str, c2w: np.ndarray) -> str:
    """``name qw qx qy qz tx ty tz`` (world-to-camera) for a camera-to-world (4, 4) pose."""
    w2c = pose_inverse(np.asarray(c2w, dtype=np.float64))
    q = matrix_to_quat_wxyz(w2c[:3, :3])
    return " ".join([name] + [repr(float(x)) for x in (*q, *w2c[:3, 3])])


def read_hloc(path: str | Path, normalise: bool = False) -> tuple[list[str], np.ndarray]:
    """Read an hloc pose file -> (names, camera-to-world (N, 4, 4) float64).

    Quaternions must be of unit norm (to 1e-3); with ``normalise`` any finite non-zero one is
    scaled to unit norm (hand-written files).  Anything malformed is a WsclocError naming the
    line."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        raise WsclocError(f"{path}: file not found") from None
    except OSError as e:
        raise WsclocError(f"{path}: cannot read ({e})") from None
    names, poses = [], []
    for lineno, line in enumerate(lines, 1):
        parts = _COMMENT.split(line, 1)[0].split()
        if not parts:
            continue
        if len(parts) != 8:
            raise WsclocError(f"{path}:{lineno}: expected 'name qw qx qy qz tx ty tz' (8 fields), got {len(parts)}")
        try:
            vals = np.array([float(x) for x in parts[1:]])
        except ValueError:
            raise WsclocError(f"{path}:{lineno}: pose values must be numbers, got {' '.join(parts[1:])!r}") from None
        q, t = vals[:4], vals[4:]
        nq = np.linalg.norm(q)
        if not np.all(np.isfinite(vals)) or (nq < 1e-9 if normalise else abs(nq - 1) > _UNIT_TOLERANCE):
            raise WsclocError(f"{path}:{lineno}: quaternion must be finite and of "
                              f"{'non-zero' if normalise else 'unit'} norm, got norm {nq:.6g}")
        names.append(parts[0])
        poses.append(pose_inverse(pose_from_rt(quat_wxyz_to_matrix(q / nq if normalise else q), t)))
    return names, np.array(poses).reshape(-1, 4, 4)
