"""Benchmark of stage 4 (WFT-Pose) on the built-in synthetic `room` scene (issue 5).

For each sparse setting (every 10th training frame = 10 %, every 5th = 20 %), PoseNet as the
paper's baseline (raw SfM labels, no view synthesis, no inter-frame loss) vs WSCLoc (refined
labels, TE-based view synthesis, inter-frame loss), median test-split errors after the one
Sim(3) from the label frame to ground truth fitted on the kept training frames.  Target:
WSCLoc at most 0.7 times the baseline's median translation and rotation errors at 10 %.

The runs are those of benchmarks/paper.py (one `wscloc run` per setting at the `standard`
preset), so with the same WORK both scripts share them:

    python benchmarks/pose.py [--work /tmp/wscloc-paper] [--every 10 5] [--preset standard]
                              [--update-docs]

Results: WORK/pose.json and, with --update-docs, the "pose" section of docs/BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import paper
from _docs import update_section


def _secs(model: dict) -> str:
    s = model.get("train_seconds")
    return "-" if not s else f"{s:.0f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data", nargs="?", default=None, help="dataset (default: the built-in synthetic room scene)")
    ap.add_argument("--work", default="/tmp/wscloc-paper")
    ap.add_argument("--every", type=int, nargs="+", default=[10, 5])
    ap.add_argument("--preset", default="standard")
    ap.add_argument("--update-docs", action="store_true")
    args = ap.parse_args(argv)

    work = Path(args.work).resolve()
    paper.main(([args.data] if args.data else []) + [
        "--work", str(work), "--every", *map(str, args.every), "--models", "posenet", "--preset", args.preset,
        "--no-ablations", "--docs", ""])
    commands = {c["what"]: c for c in json.loads((work / "paper.json").read_text())["commands"]}
    rows, results = [], {}
    for every in sorted(args.every, reverse=True):
        m = json.loads((work / f"run{every}" / "eval" / "metrics.json").read_text())
        b, w = m["models"]["pose/baseline"], m["models"]["pose/wscloc"]
        eb, ew = b["errors"], w["errors"]
        rt, rr = ew["trans_median"] / eb["trans_median"], ew["rot_median_deg"] / eb["rot_median_deg"]
        results[f"every_{every}"] = {"baseline": eb, "wscloc": ew, "ratio_translation": rt, "ratio_rotation": rr,
                                     "goal_0.7": rt <= 0.7 and rr <= 0.7}
        cov = m.get("test_coverage") or {}
        results[f"every_{every}"]["test_coverage"] = cov
        reach = (f"{cov['nearest_m']:.2f} / {cov['nearest_deg']:.1f} | {cov['retrieval_m']:.2f} / {cov['retrieval_deg']:.1f}"
                 if cov else "- | -")
        rows.append(f"| {paper.percent(every)} | {len(b.get('per_frame', []))} | {reach} | {eb['trans_median']:.3f} / "
                    f"{eb['rot_median_deg']:.2f} | {ew['trans_median']:.3f} / {ew['rot_median_deg']:.2f} | "
                    f"{rt:.2f} / {rr:.2f} | {_secs(b)} / {_secs(w)} |")
        print(f"{paper.percent(every)}: baseline {eb['trans_median']:.3f} m / {eb['rot_median_deg']:.2f} deg, WSCLoc "
              f"{ew['trans_median']:.3f} m / {ew['rot_median_deg']:.2f} deg (ratios {rt:.2f} / {rr:.2f})")
    (work / "pose.json").write_text(json.dumps(results, indent=2) + "\n")
    if args.update_docs:
        cmds = "\n".join(f"    {commands[k]['command'].replace(str(work), 'WORK')}" for k in commands
                         if k in {f"run {paper.percent(e)} posenet" for e in args.every})
        update_section("pose", "\n".join([
            "## Stage 4: PoseNet baseline vs WSCLoc (`benchmarks/pose.py`)", "",
            f"Command: `python benchmarks/pose.py --work WORK --every {' '.join(map(str, args.every))} --preset "
            f"{args.preset} --update-docs`, which runs (stages already in WORK are reused):", "", cmds, "",
            f"Machine: {paper.machine()}. Built-in `room` scene; errors are medians over the full test split "
            "(metres / degrees) after the one Sim(3) from the label frame to ground truth fitted on the kept "
            "training frames. Ratio = WSCLoc / baseline (target at 10 %: at most 0.7 in both). Reach: how far "
            "the test views are from the kept frames (ground truth, eval's `test_coverage`): median distance / "
            "angle to the nearest kept frame, and the error of the best kept pose given as the answer.", "",
            "| kept | test frames | reach: nearest kept | reach: best kept pose | PoseNet, raw SfM labels | "
            "WSCLoc (PoseNet) | ratio t / r | training s (baseline / WSCLoc; - = resumed) |",
            "| --- | --- | --- | --- | --- | --- | --- | --- |", *rows]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
