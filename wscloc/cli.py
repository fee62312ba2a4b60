"""The ``wscloc`` command line.  It only parses arguments and calls the stage functions.

Each command lives in a module whose ``register(subparsers)`` adds its parser (the stages
generate theirs from their config, `wscloc.config.StageCommand`) and sets ``func``.  Only the
module of the command being run is imported, so ``wscloc --help`` stays fast while the stage
modules import torch, OpenCV and COLMAP at their top like any other module.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import signal
import subprocess
import sys
import threading

from . import __version__
from .errors import WsclocError, os_error_text
from .lock import run_lock

# (command, module that registers it, one-line help), in the order of `wscloc --help`.
COMMANDS = [
    ("synth", "wscloc.synth.command", "built-in synthetic scene with exact ground truth (7-Scenes layout)"),
    ("info", "wscloc.formats.command", "what a dataset holds, as the loaders see it"),
    ("convert", "wscloc.formats.command", "convert a dataset between formats"),
    ("prepare", "wscloc.stages.prepare", "stage 1: sparse subset, time codes, histograms, matches"),
    ("label", "wscloc.stages.label", "stage 2: weak pose labels of the kept frames -> RUN/labels/initial/ (COLMAP text)"),
    ("nerf", "wscloc.stages.nerf", "stage 3: WFT-NeRF with sim(3) pose refinement -> RUN/labels/refined, RUN/nerf"),
    ("render", "wscloc.stages.render", "images and depth from the trained radiance field"),
    ("pose", "wscloc.stages.pose", "stage 4: WFT-Pose, train a pose regressor -> RUN/pose/"),
    ("localize", "wscloc.stages.localize", "poses of new images with the trained regressor, hloc format"),
    ("eval", "wscloc.stages.eval", "test-split errors of every trained pose model, label quality, PSNR -> RUN/eval/ "
                                   "(+ report)"),
    ("run", "wscloc.stages.run", "all stages: prepare, label, nerf, pose, eval (no DATA: the built-in synthetic scene)"),
]
HELP = {name: text for name, _, text in COMMANDS}
# Commands that write a run directory (args.run): one at a time per run (`wscloc.lock`);
# `run` takes the lock of each run it writes itself (its RUN can default, and it can be several).
# eval, render and localize only read finished outputs (eval replaces RUN/eval atomically).
RUN_WRITERS = ("prepare", "label", "nerf", "pose")
# Commands that train data-parallel under torchrun (`wscloc.distributed`, their --nproc).
PARALLEL_TRAINERS = ("nerf", "pose")


class _OneCommand:
    """Stands in for argparse's subparsers action while one module registers: the chosen
    command gets its real parser (with the help line of :data:`COMMANDS`); any other command
    that module registers is ignored."""

    def __init__(self, sub, chosen: str):
        self._sub, self._chosen = sub, chosen

    def add_parser(self, name: str, **kwargs):
        if name != self._chosen:
            return argparse.ArgumentParser(add_help=False)
        kwargs["help"] = HELP[name]
        return self._sub.add_parser(name, **kwargs)


def _chosen_command(argv: list[str]) -> str | None:
    for token in argv:
        if not token.startswith("-"):
            return token if token in HELP else None
    return None


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser for ``argv``: every command listed, the one ``argv`` names fully built (all
    of them fully built when ``argv`` is None, e.g. for documentation)."""
    parser = argparse.ArgumentParser(
        prog="wscloc",
        description="Weakly-supervised, sparse-view camera relocalization via radiance fields (WSCLoc).",
    )
    parser.add_argument("--version", action="version", version=f"wscloc {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    chosen = _chosen_command(argv) if argv is not None else None
    for name, module, text in COMMANDS:
        if argv is None or name == chosen:
            importlib.import_module(module).register(_OneCommand(sub, name))
        else:
            sub.add_parser(name, help=text, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv:
        argv = ["run"]  # with no arguments: the whole job on the built-in scene
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    if int(os.environ.get("WORLD_SIZE", "1")) > 1 and args.command not in PARALLEL_TRAINERS:
        print(f"wscloc {args.command}: error: under torchrun only {' and '.join(PARALLEL_TRAINERS)} train in "
              f"parallel; run {args.command} as one process", file=sys.stderr)
        return 2
    if getattr(args, "nproc", 1) > 1 and "WORLD_SIZE" not in os.environ:
        return _launch_torchrun(argv, args.nproc)
    previous = _sigterm_as_interrupt()
    try:
        with _write_lock(args):
            rc = args.func(args)
    except WsclocError as e:
        print(f"wscloc {args.command}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # input or output the system refused: the path and its reason, no traceback
        print(f"wscloc {args.command}: error: {os_error_text(e)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"wscloc {args.command}: interrupted; finished outputs are kept, rerun to resume", file=sys.stderr)
        return 130
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    return int(rc or 0)


def _launch_torchrun(argv: list[str], nproc: int) -> int:
    """The command again as ``nproc`` processes on this machine under torchrun; its exit status."""
    rest = [a for k, a in enumerate(argv) if a != "--nproc" and not a.startswith("--nproc=")
            and not (k > 0 and argv[k - 1] == "--nproc")]
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}",
           "-m", "wscloc", *rest]
    try:
        return subprocess.call(cmd)
    except KeyboardInterrupt:  # torchrun passes the interrupt on to the processes it started
        return 130


def _write_lock(args):
    """The run's write lock for a command that writes one (under torchrun: rank 0's); nothing
    for the others."""
    if args.command not in RUN_WRITERS or os.environ.get("RANK", "0") != "0":
        return contextlib.nullcontext()
    return run_lock(args.run, args.command,
                    note=lambda m: print(f"wscloc {args.command}: note: {m}", file=sys.stderr))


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
