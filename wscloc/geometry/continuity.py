"""A self-check of poses along a capture: a camera carried through a scene cannot turn half a
circle, or leap many times its usual stride, between two neighbouring frames.

SfM on a rotationally symmetric object or a repetitive facade can place a whole stretch of a
sequence on the wrong side of the scene.  Each pair of views in that stretch still fits its
matches, so no reprojection check sees it, but where the stretch meets the rest the camera
path jumps.  `pose_breaks` finds such jumps; `untrusted_frames` marks every frame outside the
largest jump-free stretch of its sequence.

A jump is judged against the sequence's own motion (its median turn and stride per time step),
so a slow walk and a fast orbit are treated alike.  A turn must also exceed an absolute angle,
so a hand-held capture that turns quickly but smoothly is not flagged.  A sequence that turns
more than `MAX_MEDIAN_TURN_DEG` per step is not judged: between views that far apart a wrongly
placed stretch looks like ordinary motion, and an unordered photo collection has no path.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .rotations import rotation_distance

# A turn between neighbouring frames counts as a jump beyond this many times the sequence's
# median turn per time step, and beyond this many degrees in any case.
TURN_RATIO = 4.0
MIN_JUMP_TURN_DEG = 45.0
# A stride (camera-centre step per time step) this many times the median one is a jump.
STRIDE_RATIO = 10.0
# Too few steps give no sound median motion; a sequence that turns more than this per step is
# too coarse (or unordered) to judge: a stretch on the wrong side looks like ordinary motion.
MIN_STEPS = 4
MAX_MEDIAN_TURN_DEG = 30.0


@dataclass(frozen=True)
class PoseBreak:
    """A jump of the camera path between two neighbouring frames of one sequence."""

    sequence: str
    before: str
    after: str
    turn_deg: float
    stride_ratio: float  # this step's stride / the sequence's median stride, per time step

    def describe(self) -> str:
        return (f"the camera path jumps between {self.before} and {self.after}: it turns {self.turn_deg:.0f} deg "
                f"and moves {self.stride_ratio:.1f}x its median stride")


def _by_sequence(frames) -> dict[str, list]:
    seqs: dict[str, list] = {}
    for f in frames:
        seqs.setdefault(f.sequence, []).append(f)
    for seq in seqs.values():
        seq.sort(key=lambda f: f.time_index)
    return seqs


@dataclass(frozen=True)
class _Motion:
    """A sequence's usual motion per time step: the median turn (deg) and stride."""

    turn: float
    stride: float


def _step(a: np.ndarray, b: np.ndarray, gap: float) -> tuple[float, float]:
    """Turn (deg) between two poses, and the stride per time step between them."""
    turn = float(rotation_distance(a[:3, :3], b[:3, :3], degrees=True))
    return turn, float(np.linalg.norm(b[:3, 3] - a[:3, 3])) / max(gap, 1e-9)


def _jump(turn: float, stride: float, gap: float, usual: _Motion) -> tuple[bool, float]:
    ratio = stride / usual.stride if usual.stride > 0 else 0.0
    sharp = turn > max(MIN_JUMP_TURN_DEG, TURN_RATIO * usual.turn * gap)
    return sharp or ratio > STRIDE_RATIO, ratio


@dataclass
class _Path:
    """The posed frames of a sequence in time order, their poses, each step's turn (deg), stride
    (per time step) and time gap, and the sequence's usual motion (None when the sequence
    cannot be judged: too few steps, or too coarse)."""

    frames: list
    c2w: list
    turns: list
    strides: list
    gaps: list
    usual: _Motion | None


def _path(seq: list, poses: dict[str, np.ndarray]) -> _Path:
    posed = [f for f in seq if f.name in poses]
    c2w = [np.asarray(poses[f.name], dtype=np.float64) for f in posed]
    gaps = [float(b.time_index - a.time_index) for a, b in zip(posed, posed[1:])]
    steps = [_step(c2w[i], c2w[i + 1], gaps[i]) for i in range(len(gaps))]
    turns, strides = [t for t, _ in steps], [s for _, s in steps]
    usual = None
    if len(posed) >= MIN_STEPS + 1:
        usual = _Motion(float(np.median(np.array(turns) / np.maximum(gaps, 1e-9))), float(np.median(strides)))
        usual = usual if usual.turn <= MAX_MEDIAN_TURN_DEG else None
    return _Path(posed, c2w, turns, strides, gaps, usual)


def _path_breaks(path: _Path) -> list[PoseBreak]:
    if path.usual is None:
        return []
    out = []
    for i, (turn, stride, gap) in enumerate(zip(path.turns, path.strides, path.gaps)):
        jump, ratio = _jump(turn, stride, gap, path.usual)
        if jump:
            a, b = path.frames[i], path.frames[i + 1]
            out.append(PoseBreak(a.sequence, a.name, b.name, turn, ratio))
    return out


def pose_breaks(frames, poses: dict[str, np.ndarray]) -> list[PoseBreak]:
    """The jumps of the camera path, per sequence in time order.

    frames: anything with ``name``, ``sequence`` and ``time_index`` (a run's frames); poses:
    name -> c2w (4, 4) for the frames that have one (the others are skipped, so a jump is
    judged between neighbouring posed frames)."""
    return [b for seq in _by_sequence(frames).values() for b in _path_breaks(_path(seq, poses))]


def untrusted_frames(frames, poses: dict[str, np.ndarray]) -> dict[str, str]:
    """Frame name -> why its pose is not trusted.

    Per sequence, the breaks cut the posed frames into stretches.  The longest stretch is
    trusted (ties: the earlier one); working outwards from it, a further stretch is trusted
    too when the step across the gap to the trusted frames, taken as one motion over the
    time between them, is no jump (the stretch beyond a wrongly placed one is often right)."""
    out: dict[str, str] = {}
    for seq in _by_sequence(frames).values():
        path = _path(seq, poses)
        breaks = _path_breaks(path)
        if not breaks:
            continue
        posed, c2w, usual = path.frames, path.c2w, path.usual
        cuts = {b.after: b for b in breaks}
        stretches: list[list[int]] = [[]]
        for i, f in enumerate(posed):
            if f.name in cuts and stretches[-1]:
                stretches.append([])
            stretches[-1].append(i)
        k = max(range(len(stretches)), key=lambda j: (len(stretches[j]), -j))
        trusted = [k]

        def joins(a: int, b: int) -> bool:  # no jump from posed frame a to b
            gap = posed[b].time_index - posed[a].time_index
            turn, stride = _step(c2w[a], c2w[b], abs(gap))
            return not _jump(turn, stride, abs(gap), usual)[0]

        last = stretches[k][-1]
        for j in range(k + 1, len(stretches)):
            if joins(last, stretches[j][0]):
                trusted.append(j)
                last = stretches[j][-1]
        first = stretches[k][0]
        for j in range(k - 1, -1, -1):
            if joins(stretches[j][-1], first):
                trusted.append(j)
                first = stretches[j][0]
        span = f"{posed[stretches[k][0]].name} to {posed[stretches[k][-1]].name}"
        for j, stretch in enumerate(stretches):
            if j in trusted:
                continue
            # the break on this stretch's side towards the longest one
            edge = cuts[posed[stretches[j + 1][0]].name] if j < k else cuts[posed[stretch[0]].name]
            for i in stretch:
                out[posed[i].name] = (f"off the capture's path: {edge.describe()}, and the longest consistent "
                                      f"stretch of its sequence is {span}")
    return out
