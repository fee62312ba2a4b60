"""The ``wscloc`` command line.  It only parses arguments and calls the stage functions.

Each command lives in its own module with a ``register(subparsers)`` function that adds its
parser and sets ``func``; modules keep heavy imports (torch, cv2, pycolmap) inside their
functions so ``wscloc --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
import threading

from . import __version__
from .errors import WsclocError

# Order here is the order in `wscloc --help`.
COMMAND_MODULES = [
    "wscloc.synth.command",
    "wscloc.formats.command",
    "wscloc.stages.prepare",
    "wscloc.stages.label",
    "wscloc.stages.nerf",
    "wscloc.stages.pose",
    "wscloc.stages.eval",
    "wscloc.stages.run",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="wscloc",
        description="Weakly-supervised, sparse-view camera relocalization via radiance fields (WSCLoc).",
    )
    parser.add_argument("--version", action="version", version=f"wscloc {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for mod in COMMAND_MODULES:
        importlib.import_module(mod).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else argv
    if not argv:
        argv = ["run"]  # with no arguments: the whole job on the built-in scene
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    previous = _sigterm_as_interrupt()
    try:
        rc = args.func(args)
    except WsclocError as e:
        print(f"wscloc {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"wscloc {args.command}: interrupted; finished outputs are kept, rerun to resume", file=sys.stderr)
        return 130
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    return int(rc or 0)


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


def _sigterm_as_interrupt():
    """SIGTERM (`kill`, a job scheduler's stop) ends a command like Ctrl-C: finished outputs
    kept, the current stage resumable.  Returns the previous handler (None when not set)."""
    if threading.current_thread() is not threading.main_thread():
        return None
    previous = signal.getsignal(signal.SIGTERM)
    signal.signal(signal.SIGTERM, _raise_interrupt)
    return signal.SIG_DFL if previous is None else previous


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
