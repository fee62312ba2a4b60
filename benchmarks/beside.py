"""The field and the baseline regressor, one after the other against side by side.

`wscloc run` trains the baseline (initial labels, no view synthesis, no inter-frame loss) in a
second process beside the field, one thread each, and the field takes both threads back when
the baseline ends.  This times exactly those two stages both ways, on fresh copies of a run
whose label stage is done, the two orders alternating, with the reference matmul before each:

    python benchmarks/beside.py RUN --work WORK [--rounds 2] [--field-steps 300] [--baseline-steps 150]

RUN: e.g. a default run (`wscloc run builtin RUN`); only its prepare/ and labels/initial/ are
read.  The stages run with the standard preset, shortened to the given steps.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from nerf_speed import _matmul_gflops  # noqa: E402

from wscloc import threads  # noqa: E402
from wscloc.nerf.config import make_config  # noqa: E402
from wscloc.run_dir import RUN_JSON, RunDir  # noqa: E402
from wscloc.stages.nerf import main as nerf_main  # noqa: E402
from wscloc.stages.pose import main as pose_main  # noqa: E402
from wscloc.stages.run import POSE_RUNS, _Beside, pose_config  # noqa: E402


def fresh_copy(src: Path, dst: Path) -> RunDir:
    """A run with ``src``'s prepare stage and initial labels only."""
    shutil.rmtree(dst, ignore_errors=True)
    dst.mkdir(parents=True)
    shutil.copytree(src / "prepare", dst / "prepare")
    shutil.copy(src / RUN_JSON, dst / RUN_JSON)
    shutil.copytree(src / "labels" / "initial", dst / "labels" / "initial")
    return RunDir(dst)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path, help="a run whose label stage is done")
    ap.add_argument("--work", type=Path, required=True, help="where the copies go (replaced each round)")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--field-steps", type=int, default=300)
    ap.add_argument("--baseline-steps", type=int, default=150)
    args = ap.parse_args()
    torch.set_num_threads(2)

    def baseline():
        cfg = pose_config("posenet", "standard", POSE_RUNS["baseline"], seed=0, name="baseline")
        cfg.steps = args.baseline_steps
        return cfg

    quiet = lambda m: None  # noqa: E731
    print(f"field {args.field_steps} steps, baseline {args.baseline_steps} steps, standard preset, 2 threads")
    for rnd in range(args.rounds):
        for mode in (("serial", "beside") if rnd % 2 == 0 else ("beside", "serial")):
            run = fresh_copy(args.run, args.work / mode)
            ref = _matmul_gflops(2, 5)
            t0 = time.perf_counter()
            if mode == "serial":
                nerf_main(make_config("standard", seed=0, steps=args.field_steps), run, progress=False, log=quiet)
                t1 = time.perf_counter()
                pose_main(baseline(), run, progress=False, log=quiet)
                t2 = time.perf_counter()
                print(f"round {rnd + 1} one after the other: field {t1 - t0:.0f} s + baseline {t2 - t1:.0f} s = "
                      f"{t2 - t0:.0f} s (reference before: {ref:.0f} GFLOP/s)", flush=True)
            else:
                beside = _Beside(run, [baseline()], 1)
                threads.lend(1, beside.ended)
                try:
                    nerf_main(make_config("standard", seed=0, steps=args.field_steps), run, progress=False, log=quiet)
                    seconds = beside.wait("baseline")
                finally:
                    beside.stop()
                print(f"round {rnd + 1} beside: both done in {time.perf_counter() - t0:.0f} s (the baseline took "
                      f"{seconds:.0f} s of it; reference before: {ref:.0f} GFLOP/s)", flush=True)
            assert torch.get_num_threads() == 2


if __name__ == "__main__":  # spawned children import this module: the guard keeps them from running it
    main()
