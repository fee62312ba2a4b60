"""One writer per run: a lock file beside the run directory while a command writes it.

``RUN`` is locked by ``.RUN.wscloc-lock`` in RUN's parent folder, not inside RUN: `prepare`
builds the whole run in a temporary folder renamed onto RUN, so a lock inside would not exist
before RUN does and would vanish when prepare replaces it.  The file holds the writer's pid,
host, command and start time, and is made with an exclusive create, so of two commands
started together exactly one gets it.

A second writer is refused with a message naming the holder.  A lock left by a process that
died (same host, pid gone: a SIGKILL, a power cut) is taken over with a note.  A lock from
another host cannot be checked and is refused; the message says how to remove it.

The temporary names of atomic writes (`wscloc.io`) carry their writer's pid, so whoever takes
the lock removes what an interrupted writer left in and beside RUN (temporary files and
folders, an old folder set aside during a swap) and leaves a live reader's alone.

Readers (``eval``, ``render``, ``localize``, ``info``) take no lock: every stage writes its
outputs atomically with a marker file last, so a reader sees finished outputs only.  Eval
replaces RUN/eval as one folder, so it too can run beside a writer.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import socket
import time
from pathlib import Path
from typing import Callable, Iterator

from .errors import WsclocError


# ".NAME.PID.XXXXXXXX.tmp" (io's temporaries) and ".NAME.old-PID" (a folder set aside in a swap)
_LEFTOVER = re.compile(r"^\..+\.(\d+)\.[A-Za-z0-9_]+\.tmp$|^\..+\.old-(\d+)$")


def temporary_prefix(name: str) -> str:
    """The prefix of a temporary beside ``name``: it names this process."""
    return f".{name}.{os.getpid()}."


def old_name(name: str) -> str:
    """The name a folder is set aside under while its replacement is renamed into place."""
    return f".{name}.old-{os.getpid()}"


def _leftover_of_dead_writer(name: str) -> bool:
    m = _LEFTOVER.match(name)
    if not m:
        return False
    pid = int(m.group(1) or m.group(2))
    return pid != os.getpid() and not _alive(pid)


def remove_leftovers(run: str | os.PathLike) -> list[Path]:
    """Remove the temporaries and set-aside folders of dead writers in and beside ``run``;
    returns what was removed."""
    run = Path(os.path.abspath(run))
    found = []
    if run.parent.is_dir():
        found += [p for p in run.parent.iterdir() if p.name.startswith(f".{run.name}.") and _leftover_of_dead_writer(p.name)]
    for folder, dirs, files in os.walk(run):
        for name in [*dirs, *files]:
            if name.startswith(".") and _leftover_of_dead_writer(name):
                found.append(Path(folder) / name)
        dirs[:] = [d for d in dirs if not _leftover_of_dead_writer(d)]
    for p in found:
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
    return found


def lock_path(run: str | os.PathLike) -> Path:
    run = Path(os.path.abspath(run))
    return run.parent / f".{run.name}.wscloc-lock"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True


def _read_holder(path: Path) -> dict | None:
    """The holder recorded in a lock file; None when the file is gone."""
    try:
        holder = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except (OSError, ValueError):
        return {}
    return holder if isinstance(holder, dict) else {}


def _create(path: Path, run: Path, record: dict) -> bool:
    """Create ``path`` holding ``record`` unless it exists; True when this call made it.  The
    content is written first under a temporary name and hard-linked into place, so the lock
    never exists half-written."""
    tmp = path.with_name(f"{temporary_prefix(run.name)}lock.tmp")
    try:
        tmp.write_text(json.dumps(record) + "\n", encoding="utf-8")
        os.link(tmp, path)
        return True
    except FileExistsError:
        return False
    except OSError as e:
        raise WsclocError(f"{path}: cannot create the run's lock file ({e.strerror or e})") from None
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink()


def _describe(holder: dict) -> str:
    started = holder.get("started")
    when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(started)) if isinstance(started, (int, float)) else "?"
    return (f"`wscloc {holder.get('command', '?')}` (pid {holder.get('pid', '?')} on {holder.get('host', '?')}, "
            f"since {when})")


def _take_over(path: Path, holder: dict) -> None:
    """Remove a dead writer's lock.  It is renamed away first (one of several takers wins the
    rename); a taker that finds it renamed a live writer's fresh lock puts it back."""
    stale = path.with_name(f"{path.name}.stale-{os.getpid()}")
    try:
        os.replace(path, stale)
    except FileNotFoundError:
        return
    if _read_holder(stale) != holder:
        with contextlib.suppress(OSError):
            os.link(stale, path)
    with contextlib.suppress(OSError):
        stale.unlink()


def acquire(run: str | os.PathLike, command: str, note: Callable[[str], None] | None = None) -> Path:
    """Take the write lock of ``run`` for ``command``; returns the lock file.  WsclocError when
    another live process holds it."""
    path = lock_path(run)
    record = {"pid": os.getpid(), "host": socket.gethostname(), "command": command, "started": time.time()}
    try:
        path.parent.mkdir(parents=True, exist_ok=True)  # the writer would create it anyway
    except OSError as e:
        raise WsclocError(f"{path.parent}: cannot create the folder of the run ({e.strerror or e})") from None
    for _ in range(3):  # a holder may finish between our create and our read
        if _create(path, Path(os.path.abspath(run)), record):
            removed = remove_leftovers(run)
            if removed and note:
                note(f"removed {len(removed)} partial file(s) an interrupted command left in {run}: "
                     + ", ".join(p.name for p in removed[:3]) + (" ..." if len(removed) > 3 else ""))
            return path
        holder = _read_holder(path)
        if holder is None:
            continue
        pid, host = holder.get("pid"), holder.get("host")
        if host == record["host"] and isinstance(pid, int) and pid != os.getpid() and not _alive(pid):
            _take_over(path, holder)
            if note:
                note(f"took over the lock of {run} left by {_describe(holder)}, which is no longer running")
            continue
        if not holder:
            raise WsclocError(f"{path}: unreadable lock file of {run}; if no wscloc command is writing that run, "
                              "delete the file")
        raise WsclocError(
            f"{run}: another wscloc command is writing this run: {_describe(holder)}; wait for it to finish "
            f"(readers such as eval, render and localize may run beside it). If it is not running, delete {path}"
        )
    raise WsclocError(f"{path}: could not take the run's lock (it kept changing hands); try again")


def release(path: Path) -> None:
    """Remove the lock at ``path`` if this process holds it."""
    holder = _read_holder(path)
    if holder and holder.get("pid") == os.getpid() and holder.get("host") == socket.gethostname():
        with contextlib.suppress(FileNotFoundError):
            path.unlink()


@contextlib.contextmanager
def run_lock(run: str | os.PathLike, command: str, note: Callable[[str], None] | None = None) -> Iterator[Path]:
    """Hold the write lock of ``run`` for the block."""
    path = acquire(run, command, note)
    try:
        yield path
    finally:
        release(path)
