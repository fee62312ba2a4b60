"""Torch CPU threads lent to work running beside this process, in a process of its own.

On a few cores a second process at one thread does more per core than one process at two:
the default run's field trains 1.3x and its regressor 1.2x more per core that way (2-core
machine, both at once).  `wscloc run` uses that: the baseline regressor, which needs no
radiance field, trains in a second process while this one trains the field, each with part
of the threads, and this process takes them all back as soon as the other one ends.

OpenMP keeps a thread count per calling thread, so only this process's main thread can take
them back: long loops (field training, regressor training, view rendering) call `reclaim`
between steps; it costs one check of the other process.
"""

from __future__ import annotations

from typing import Callable

import torch

_lent: tuple[Callable[[], bool], int] | None = None  # (whether the other work has ended, threads to take back)


def lend(keep: int, ended: Callable[[], bool]) -> None:
    """Run this process on ``keep`` threads until ``ended()`` is true; then `reclaim` gives it
    back the threads it has now."""
    global _lent
    if _lent is None:
        _lent = (ended, torch.get_num_threads())
    torch.set_num_threads(max(1, keep))


def reclaim(now: bool = False) -> bool:
    """Take the lent threads back if the work beside has ended (or ``now``); True when it did."""
    global _lent
    if _lent is None:
        return False
    ended, threads = _lent
    if not (now or ended()):
        return False
    _lent = None
    torch.set_num_threads(threads)
    return True


def lent() -> bool:
    """Whether some of this process's threads are lent out."""
    return _lent is not None
