"""The paper's experiments as one command, on the built-in `room` scene or any dataset.

For each sparse setting (every K-th training frame: K = 1, 5, 10 give 100 / 20 / 10 %), one run
directory WORK/runK made by `wscloc run` at a preset (default `standard`):

* prepare, COLMAP labels (`--init sfm`), WFT-NeRF, then for each regressor (PoseNet, DFNet) the
  baseline (raw SfM labels, no view synthesis, no inter-frame loss) and WSCLoc (refined labels,
  TE-based view synthesis, inter-frame loss), evaluated on the full test split
  (WORK/runK/eval/metrics.json);
* at the sparsest setting, the ablations of the paper's Table 5: WFT-NeRF without the scale
  part of the corrections (SC), without time encoding (TE) and without both, each in its own
  run directory WORK/runK-nerf-VARIANT (test-view PSNR, label error); WFT-Pose (PoseNet) on the
  refined labels with neither, only one and both of TE-based RVS and the inter-frame loss
  (WORK/runK/pose/posenet-*, evaluated with the others).

Tables in the layout of the paper's Tables 1-5 go to ``--docs`` (default docs/RESULTS.md) with
the commands, the machine, the run times and, for every number, the metrics.json it comes
from.  Work is reused: a run's finished stages are skipped (delete WORK/runK to recompute).

    python benchmarks/paper.py [DATA] [--work /tmp/wscloc-paper] [--every 1 5 10]
                               [--models posenet dfnet] [--preset standard] [--no-ablations]
                               [--dfnet-backbone BACKBONE] [--docs docs/RESULTS.md]

DATA: a dataset path (7-Scenes scene, Cambridge scene, COLMAP project, transforms.json, ...);
without it the built-in synthetic `room` scene is generated in WORK/room.scene (shared by all
settings).  DFNet runs on its own VGG-16 (several seconds per step on a 2-core CPU);
`--dfnet-backbone` puts DFNet's head and loss on another torchvision backbone, and those rows
say so ("DFNet (ResNet-18)").
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
NERF_ABLATIONS = {  # Table 5, left half: name -> (SC, TE, `wscloc nerf` switches)
    "no-scale-no-time": (False, False, ["--no-scale", "--no-time"]),
    "no-time": (True, False, ["--no-time"]),
    "no-scale": (False, True, ["--no-scale"]),
}
POSE_ABLATIONS = {  # Table 5, right half (PoseNet on the refined labels): name -> (RVS, IF, switches)
    "posenet-refined": (False, False, ["--no-rvs", "--no-if"]),
    "posenet-rvs": (True, False, ["--no-if"]),
    "posenet-if": (False, True, ["--no-rvs"]),
}
TITLES = {"posenet": "PoseNet", "dfnet": "DFNet"}


def wscloc(*args: str) -> list[str]:
    return [sys.executable, "-m", "wscloc.cli", *args]


class Log:
    def __init__(self) -> None:
        self.commands: list[dict] = []
        self.earlier: list[dict] = []

    def all_commands(self) -> list[dict]:
        """Each command run on this WORK once, with the longest of its times: the invocation that
        ran its stages (a command run again mostly reuses finished stages)."""
        longest: dict[str, dict] = {}
        for c in self.earlier + self.commands:
            if c["command"] not in longest or c["seconds"] > longest[c["command"]]["seconds"]:
                longest[c["command"]] = c
        return list(longest.values())

    def sh(self, cmd: list[str], what: str) -> float:
        shown = shlex.join(["wscloc", *cmd[3:]] if cmd[:3] == wscloc() else cmd)
        print(f"$ {shown}", flush=True)
        t = time.perf_counter()
        r = subprocess.run(cmd)
        dt = time.perf_counter() - t
        if r.returncode:
            raise SystemExit(f"paper.py: {what} failed (exit {r.returncode}): {shown}")
        self.commands.append({"what": what, "command": shown, "seconds": round(dt, 1)})
        print(f"  ({what}: {dt:.0f} s)", flush=True)
        return dt


def preset_cli(preset: str) -> tuple[list[str], list[str]]:
    """`wscloc nerf` and `wscloc pose` arguments equal to a `wscloc run` preset's settings: every
    stage takes the run presets."""
    return ["--preset", preset], ["--preset", preset]


def read_json(path: Path) -> dict:
    return json.loads(path.read_text())


def dense_label_errors(run: Path, dense: Path, kind: str) -> dict | None:
    """The paper's Table 3 measure: errors of the ``kind`` labels of ``run``'s kept frames
    against the labels SfM gives with every training frame (``dense``'s initial labels), after
    one Sim(3) (Umeyama on camera centres) fitted on the frames both have that SfM registered in
    both (an interpolated guess can be a metre off and would tilt the fit, as in label quality),
    errors over every frame both have."""
    from wscloc.geometry import align_poses_sim3, pose_errors, umeyama
    from wscloc.metrics import FIT_STATUSES, label_status, summarize_errors
    from wscloc.pose.data import load_labels
    from wscloc.run_dir import RunDir

    try:
        est = load_labels(RunDir(run), kind)
        ref = load_labels(RunDir(dense), "initial")
        ref_status = label_status(RunDir(dense).labels_dir("initial"))
        own_status = label_status(RunDir(run).labels_dir("initial"))  # the refined labels keep these frames' status
    except Exception:
        return None
    names = sorted(n for n in est if n in ref and ref_status.get(n, "given") in FIT_STATUSES)
    fit = np.array([own_status.get(n, "given") in FIT_STATUSES for n in names], dtype=bool)
    if fit.sum() < 3:
        return None
    a, b = np.stack([est[n] for n in names]), np.stack([ref[n] for n in names])
    s, R, t = umeyama(a[fit, :3, 3], b[fit, :3, 3])
    te, re = pose_errors(align_poses_sim3(a, s, R, t), b)
    # In metres when the dense model's own Sim(3) to ground truth is known, else in its units.
    quality = RunDir(dense).labels_dir("initial") / "quality.json"
    to_m = ((read_json(quality).get("alignment") or {}).get("scale") if quality.is_file() else None) or 1.0
    return summarize_errors(te * to_m, re)


def fmt(e: dict | None, t_key="trans_median", r_key="rot_median_deg", digits=3) -> str:
    if not e or e.get(t_key) is None:
        return "-"
    return f"{e[t_key]:.{digits}f} / {e[r_key]:.2f}"


def fmt_labels(e: dict | None) -> str:
    """A label-quality summary of nerf/metrics.json, from this or an older run."""
    from wscloc.metrics import read_error_summary

    return fmt(read_error_summary(e))


def percent(every: int) -> str:
    return f"{round(100 / every)} %"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data", nargs="?", default=None, help="dataset (default: the built-in synthetic room scene)")
    ap.add_argument("--work", default="/tmp/wscloc-paper")
    ap.add_argument("--every", type=int, nargs="+", default=[1, 5, 10])
    ap.add_argument("--models", nargs="+", default=["posenet", "dfnet"], choices=sorted(TITLES))
    ap.add_argument("--preset", default="standard", help="`wscloc run` preset (default standard)")
    ap.add_argument("--dfnet-backbone", default=None,
                    help="DFNet on another backbone than its own VGG-16 (e.g. resnet18, lighter on a CPU); its rows "
                         "are then labelled 'DFNet (ResNet-18)', not DFNet")
    ap.add_argument("--no-ablations", action="store_true")
    ap.add_argument("--docs", default=str(ROOT / "docs" / "RESULTS.md"), help="Markdown output ('' = none)")
    args = ap.parse_args(argv)

    from wscloc.presets import names

    if args.preset not in names("run"):
        raise SystemExit(f"paper.py: unknown preset {args.preset!r}; choose one of {', '.join(names('run'))}")
    work = Path(args.work).resolve()
    work.mkdir(parents=True, exist_ok=True)
    data = args.data or "builtin"
    log = Log()
    previous = work / "paper.json"  # commands of earlier invocations on this WORK (their times stay listed)
    if previous.is_file():
        log.earlier = read_json(previous).get("commands", [])
    nerf_args, pose_args = preset_cli(args.preset)
    everies = sorted(set(args.every))
    t_start = time.perf_counter()

    def run_dir(every: int) -> Path:
        return work / f"run{every}"

    # 1. the main runs: one `wscloc run` per regressor (the second reuses the first's stages)
    if data == "builtin":  # the scene `wscloc run` makes, once for every setting
        scene = work / "room.scene"
        if not (scene / "synth.json").is_file():
            log.sh(wscloc("synth", str(scene), "--preset", "room", "--quiet"), "synth room")
        data = str(scene)
    for every in everies:
        for model in args.models:
            cmd = ["run", data, str(run_dir(every)), "--preset", args.preset, "--every", str(every), "--model", model,
                   "--quiet"]
            if model == "dfnet" and args.dfnet_backbone:
                cmd += ["--backbone", args.dfnet_backbone]
            log.sh(wscloc(*cmd), f"run {percent(every)} {model}")

    # 2. the ablations (Table 5) at the sparsest setting
    sparse = run_dir(everies[-1])
    nerf_ablations: dict[str, dict] = {}
    if not args.no_ablations:
        for name, (_, _, switches) in NERF_ABLATIONS.items():
            run = work / f"{sparse.name}-nerf-{name}"
            if not (run / "labels" / "initial" / "labels.json").is_file():
                shutil.rmtree(run, ignore_errors=True)
                run.mkdir(parents=True)
                for part in ("run.json", "prepare", "labels/initial"):
                    src, dst = sparse / part, run / part
                    if src.exists():
                        dst.parent.mkdir(parents=True, exist_ok=True)
                        (shutil.copytree if src.is_dir() else shutil.copy2)(src, dst)
            if not (run / "nerf" / "metrics.json").is_file():
                log.sh(wscloc("nerf", str(run), *nerf_args, *switches, "--quiet"), f"nerf ablation {name}")
            nerf_ablations[name] = read_json(run / "nerf" / "metrics.json")
        for name, (_, _, switches) in POSE_ABLATIONS.items():
            if not (sparse / "pose" / name / "model.json").is_file():
                log.sh(wscloc("pose", str(sparse), "--name", name, "--model", "posenet", *pose_args, *switches,
                              "--quiet"), f"pose ablation {name}")
        log.sh(wscloc("eval", str(sparse)), f"eval {percent(everies[-1])} with the ablations")

    metrics = {every: read_json(run_dir(every) / "eval" / "metrics.json") for every in everies}
    nerf_metrics = {every: read_json(run_dir(every) / "nerf" / "metrics.json") for every in everies}
    total_s = time.perf_counter() - t_start
    result = {"settings": vars(args), "nerf_args": nerf_args, "pose_args": pose_args, "commands": log.all_commands(),
              "seconds": round(total_s, 1), "machine": machine()}
    (work / "paper.json").write_text(json.dumps(result, indent=2) + "\n")
    text = results_markdown(args, work, everies, metrics, nerf_metrics, nerf_ablations, log, total_s)
    print(text)
    if args.docs:
        out = Path(args.docs)
        tmp = out.with_name(out.name + ".tmp")
        tmp.write_text(text)
        os.replace(tmp, out)
        print(f"written: {out}")
    return 0


def machine() -> str:
    import torch

    dev = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    return (f"{platform.machine()}, {os.cpu_count()} cores, {dev}, Python {platform.python_version()}, "
            f"torch {torch.__version__}")


def weights_phrase(weights: str) -> str:
    """A model's initial backbone weights (model.json's record) as a table says it."""
    if weights.startswith("imagenet"):
        return "ImageNet weights"
    if weights.startswith("file "):
        return f"weights from {Path(weights[5:]).name}"
    return "from scratch"


def results_markdown(args, work: Path, everies, metrics, nerf_metrics, nerf_ablations, log: Log, total_s) -> str:
    from wscloc.pose.run_models import BACKBONE_TITLES

    rel = lambda p: str(Path(p).relative_to(work))  # noqa: E731
    dataset = "room (built-in)" if not args.data else Path(args.data).name
    L = ["# Results: the paper's experiments", "",
         f"Dataset: {dataset}. Preset: `{args.preset}`. Machine: {machine()}. Wall time of the last "
         f"invocation: {total_s / 60:.0f} min (stages already done in WORK are reused; the run-time table at the end "
         f"lists every command that produced them).", "",
         "Command (WORK = the `--work` folder):", "",
         "    python benchmarks/paper.py " + shlex.join(
             ([args.data] if args.data else []) + ["--work", "WORK", "--every", *map(str, everies), "--models",
                                                   *args.models, "--preset", args.preset]
             + (["--dfnet-backbone", args.dfnet_backbone] if "dfnet" in args.models and args.dfnet_backbone else [])
             + (["--no-ablations"] if args.no_ablations else [])), "",
         "Errors are medians over the full test split, translation in metres / rotation in degrees, after the "
         "one Sim(3) from the label frame to ground truth estimated on the kept training frames (never on test "
         "frames). Every number comes from the metrics.json named under its table (paths relative to WORK). "
         "How to read these numbers, and what limits them: docs/BENCHMARKS.md.", ""]

    # Tables 1, 2, 4: baseline vs WSCLoc per regressor and sparsity
    L += [f"## Tables 1, 2 and 4: relocalization, regressor on raw SfM labels vs WSCLoc", "",
          f"| % imgs | method | {dataset} (median m / deg) | mean m / deg | under 0.25 m / 2 deg | training (s) |",
          "| --- | --- | --- | --- | --- | --- |"]
    sources = []
    for every in everies:
        m = metrics[every]
        for model in TITLES:  # every regressor this WORK has results for (earlier invocations included)
            for kind in ("baseline", "wscloc"):
                name = kind if model == "posenet" else f"{model}-{kind}"
                e = m["models"].get(f"pose/{name}")
                if not e:
                    continue
                arch = TITLES[model]
                if model == "dfnet" and e.get("backbone") not in (None, "vgg16"):  # not the paper's DFNet
                    arch = f"DFNet ({BACKBONE_TITLES.get(e['backbone'], e['backbone'])})"
                title = arch if kind == "baseline" else f"WSCLoc ({arch})"
                if model == "posenet" and e.get("backbone"):
                    title += f" [{e['backbone']}]"
                if e.get("weights"):
                    title += ", " + weights_phrase(e["weights"])
                under = next((f"{100 * t['fraction']:.0f} %" for t in e.get("thresholds", [])
                              if t["translation"] == 0.25 and t["rotation_deg"] == 2), "-")
                secs = e.get("train_seconds")
                L.append(f"| {percent(every)} | {title} | {fmt(e.get('errors'))} | "
                         f"{fmt(e.get('errors'), 'trans_mean', 'rot_mean_deg')} | {under} | "
                         f"{'-' if secs is None else f'{secs:.0f}'} |")
                r = (m.get("refinement") or {}).get(f"pose/{name}")
                if r and r.get("errors"):  # the same model refined against the radiance field
                    under = next((f"{100 * t['fraction']:.0f} %" for t in r.get("thresholds", [])
                                  if t["translation"] == 0.25 and t["rotation_deg"] == 2), "-")
                    L.append(f"| {percent(every)} | {title} + refinement | {fmt(r['errors'])} | "
                             f"{fmt(r['errors'], 'trans_mean', 'rot_mean_deg')} | {under} | - |")
        sources.append(f"{percent(every)}: `{rel(work / f'run{every}' / 'eval' / 'metrics.json')}` (models[pose/NAME].errors)")
    reach = [f"{percent(every)}: {c['nearest_m']:.2f} m / {c['nearest_deg']:.1f} deg from the nearest kept frame, "
             f"the best kept pose as the answer {c['retrieval_m']:.2f} m / {c['retrieval_deg']:.1f} deg"
             for every in everies if (c := metrics[every].get("test_coverage"))]
    if reach:
        L += ["", "Reach of the test split (median over test views, ground truth; eval's test_coverage): "
              + "; ".join(reach) + "."]
    L += ["", "Sources: " + "; ".join(sources) + ".", ""]

    # Table 3: labels
    dense = work / "run1" if 1 in everies else None
    L += ["## Table 3: pose labels of the kept frames, SfM vs WFT-NeRF", "",
          "Median translation (m) / rotation (deg) of the labels after one Sim(3): against ground truth, and (the "
          "paper's measure) against the labels SfM gives with every training frame (100 %), when that run is in "
          "the plan (fitted on the frames SfM registered in both; in metres through the dense model's Sim(3) to "
          "ground truth when it has one, else in its units).", "",
          "| % imgs | labelled / kept | SfM vs GT | WFT-NeRF vs GT | SfM vs dense SfM | WFT-NeRF vs dense SfM |",
          "| --- | --- | --- | --- | --- | --- |"]
    for every in everies:
        lab = metrics[every].get("labels", {})
        ini, ref = lab.get("initial") or {}, lab.get("refined") or {}
        run = work / f"run{every}"
        dsfm = dense_label_errors(run, dense, "initial") if dense and every != 1 else None
        dref = dense_label_errors(run, dense, "refined") if dense and every != 1 else None
        kept = metrics[every].get("train_frames")
        count = (ini.get("errors") or {}).get("count")
        L.append(f"| {percent(every)} | {count if count is not None else '-'} / {kept} | {fmt(ini.get('errors'))} | "
                 f"{fmt(ref.get('errors'))} | {fmt(dsfm)} | {fmt(dref)} |")
    L += ["", "Sources: `runK/eval/metrics.json` (labels.initial.errors, labels.refined.errors); the dense-SfM "
          "columns are computed by benchmarks/paper.py from `runK/labels/*/` and `run1/labels/initial/`.", ""]

    # Table 5: ablations
    if not args.no_ablations:
        sparse = everies[-1]
        m = metrics[sparse]
        L += [f"## Table 5: ablations at {percent(sparse)}", "",
              "WFT-NeRF (left): scale part of the sim(3) corrections (SC) and explicit time encoding (TE), "
              "test-view PSNR (test frames rendered at their ground-truth poses mapped into the label frame) and the "
              "refined label error. WFT-Pose (right): PoseNet on the refined labels with TE-based view synthesis "
              "(RVS) and the inter-frame loss (IF), median test error.", "",
              "| SC | TE | test PSNR (dB) | train PSNR (dB) | refined labels m / deg | | RVS | IF | PoseNet m / deg |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        rows_n = [(sc, te, nerf_ablations[n], f"{sparse}-nerf-{n}") for n, (sc, te, _) in NERF_ABLATIONS.items()]
        rows_n.append((True, True, nerf_metrics[sparse], f"{sparse}"))
        rows_p = [(rv, iff, m["models"].get(f"pose/{n}")) for n, (rv, iff, _) in POSE_ABLATIONS.items()]
        rows_p.append((True, True, m["models"].get("pose/wscloc")))
        ck = lambda b: "x" if b else ""  # noqa: E731
        for (sc, te, nm, _), (rv, iff, pm) in zip(rows_n, rows_p):
            tv = (nm.get("test_views") or {}).get("psnr_mean")
            trv = (nm.get("train_views") or {}).get("psnr_mean")
            ref = (nm.get("label_quality") or {}).get("refined")
            L.append(f"| {ck(sc)} | {ck(te)} | {'-' if tv is None else f'{tv:.2f}'} | "
                     f"{'-' if trv is None else f'{trv:.2f}'} | {fmt_labels(ref)} | | {ck(rv)} | {ck(iff)} | "
                     f"{fmt((pm or {}).get('errors'))} |")
        L += ["", f"Sources: `run{sparse}-nerf-VARIANT/nerf/metrics.json` and `run{sparse}/nerf/metrics.json` "
              f"(test_views.psnr_mean, train_views.psnr_mean, label_quality.refined); "
              f"`run{sparse}/eval/metrics.json` (models[pose/posenet-refined], pose/posenet-rvs, pose/posenet-if, pose/wscloc).", ""]

    # run times
    L += ["## Run times", "", "Wall time of the invocation that ran each command's stages (later invocations reuse "
          "them).", "", "| what | command | seconds |", "| --- | --- | --- |"]
    for c in log.all_commands():
        L.append(f"| {c['what']} | `{c['command'].replace(str(work), 'WORK')}` | {c['seconds']:.0f} |")
    if not log.all_commands():
        L.append("| (everything reused from WORK) | | |")
    return "\n".join(L) + "\n"


if __name__ == "__main__":
    sys.exit(main())
