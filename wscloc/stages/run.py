"""`wscloc run [DATA] [RUN] [--preset quick|standard|paper] [--scene NAME]`: every stage in order.

prepare -> label -> nerf -> pose (baseline and WSCLoc) -> eval.  With no DATA the built-in
synthetic scene (`room`, or the synth preset ``--scene`` names: `street`, `object`) is
placed beside RUN first, as ``RUN.scene/``: linked from the user's cache, where it is generated
once per version and seed (``wscloc.synth.cache``).

The baseline regressors need neither the refined labels nor the field: on the CPU with two or
more torch threads they train in a second process beside the field (`_Beside`), with half the
threads, which this process takes back when they end (`wscloc.threads`); ``--serial`` trains
them in turn instead.

A stage whose outputs are complete is skipped: every stage writes its outputs atomically and
its last file marks it finished (prepare: ``prepare/frames.json``; label:
``labels/initial/labels.json``; nerf: ``labels/refined/labels.json``; pose:
``model.json``).  An interrupted stage resumes from its own checkpoints when rerun (nerf and
pose save them periodically).  Eval always runs again: it is cheap and reads the others.

Presets (``wscloc.presets``, kind ``run``) set each stage's configuration; explicit flags
(``--every``, ``--init``) win.  Each stage runs with the config its own command would build
for the same ``--preset``, so running the stages one by one gives the same run.

`wscloc run A B C [--jobs N]` runs every stage on each dataset into its own NAME-run
(`plan_runs`), one after another or N at once in processes of their own (`run_scenes`, each
scene's output in NAME-run.log), and ends with one table over them (`scenes_table`); a scene
that fails is reported there and the others go on.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import re
import sys
import time
import traceback
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import torch

from .. import threads
from ..config import apply_torch_threads, with_overrides
from ..dense_reference import REFERENCES
from ..device import pick_device
from ..distributed import launched_world_size
from ..errors import WsclocError
from ..io import read_json
from ..lock import run_lock
from ..pose.config import PoseTrainConfig
from ..pose.models import model_class
from ..presets import names as preset_names
from ..presets import preset, stage_preset
from ..run_dir import RUN_JSON, RunDir
from ..nerf.config import make_config
from ..synth import preset_config
from ..synth.cache import builtin_scene
from .eval import EvalConfig, format_summary
from .eval import main as eval_main
from .label import LabelConfig
from .label import main as label_main
from .nerf import main as nerf_main
from .pose import main as pose_main
from .pose import preset_overrides
from .prepare import PrepareConfig
from .prepare import main as prepare_main

BUILTIN = "builtin"  # DATA naming the built-in synthetic scene

# The two pose models every run trains per regressor: the paper's baseline (the regressor on
# raw SfM labels, no synthesis, no inter-frame loss) and WSCLoc.
POSE_RUNS = {
    "baseline": dict(labels="initial", rvs=False, interframe=False),
    "wscloc": dict(labels="refined", rvs=True, interframe=True),
}


def pose_run_name(model: str, run: str) -> str:
    """RUN/pose/NAME of one pose model: "baseline" / "wscloc" for PoseNet (the default model),
    "MODEL-baseline" / "MODEL-wscloc" for any other, so several regressors share a run."""
    return run if model == "posenet" else f"{model}-{run}"


DEFAULT_RUN = "wscloc-run"  # the built-in scene's run; a dataset's default run is named after it
# `prepare` settings `wscloc run` takes from its own flags; a finished run must have used them
PREPARE_FLAGS = ("every", "fov_deg", "focal_px", "fps", "num_frames", "max_frames", "holdout_every")


def default_run_name(data: str | None) -> str:
    """RUN when none is given: wscloc-run for the built-in scene, else NAME-run after the
    dataset (its folder, the video's file name, a transforms.json's folder), so the demo and
    a user's scene never share a run directory."""
    if data is None or data == BUILTIN:
        return DEFAULT_RUN
    p = Path(data).expanduser().resolve()
    name = p.parent.name if p.is_file() and p.suffix.lower() == ".json" else (p.stem if p.is_file() else p.name)
    return f"{re.sub(r'[^A-Za-z0-9._-]+', '_', name).strip('._') or 'data'}-run"


@dataclass
class RunOptions:
    data: str | None = None
    run: str | None = None  # None: default_run_name(data)
    preset: str = "standard"
    every: int | None = None
    prepare: dict = field(default_factory=dict)  # other prepare settings given as flags (PREPARE_FLAGS)
    init: str = "sfm"
    models: tuple[str, ...] = ("posenet",)
    backbone: str | None = None  # None: the preset's (PoseNet) or the model's default
    seed: int = 0
    device: str | None = None
    progress: bool = True
    reference: str | None = None  # eval's --reference (dense: a dense-SfM reference)
    scene: str | None = None  # the built-in scene's synth preset; None: the run preset's (room)
    background: str | None = None  # the field's background; None: sky for an open built-in scene, else none
    # train the pose models that need no field (the baselines) in a second process beside the
    # field, on the CPU with 2 or more threads; False: every stage in turn
    beside: bool = True


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _stage(name: str, done: bool, fn, timings: dict) -> None:
    if done:
        _log(f"run: {name}: complete, skipped")
        timings[name] = 0.0
        return
    threads.reclaim()
    _log(f"run: {name} ...")
    t0 = time.perf_counter()
    fn()
    timings[name] = time.perf_counter() - t0
    _log(f"run: {name}: done in {timings[name]:.0f} s")


def builtin_scene_path(run: Path) -> Path:
    return run.with_name(run.name + ".scene")


def check_data(data: Path, prepare_cfg: PrepareConfig | None = None) -> None:
    """Fail before any work when DATA cannot be read (unknown format, missing files)."""
    if not data.exists():
        raise WsclocError(f"{data}: dataset not found (for the built-in scene in a chosen run directory: "
                          f"`wscloc run builtin RUN`)")
    scene = with_overrides(prepare_cfg or PrepareConfig(), {"data": str(data)}).load_scene()
    if not scene.train:
        raise WsclocError(f"{data}: the dataset has no training frames")


def run_all(opts: RunOptions) -> dict:
    preset("run", opts.preset)  # an unknown preset stops here, before any work
    for model in opts.models:  # so does an unknown model name
        model_class(model)
    run_path = Path(opts.run or default_run_name(opts.data))
    run = RunDir(run_path)
    prepare_cfg = PrepareConfig(**stage_preset("prepare", opts.preset))
    flags = {k: v for k, v in {**opts.prepare, "every": opts.every}.items() if v is not None}
    unknown = sorted(set(flags) - set(PREPARE_FLAGS))
    if unknown:
        raise WsclocError(f"run: prepare settings {', '.join(unknown)} are not run flags; known: {', '.join(PREPARE_FLAGS)}")
    if flags:
        prepare_cfg = with_overrides(prepare_cfg, flags)
    timings: dict[str, float] = {}
    t_stages = time.perf_counter()

    if opts.data is None or opts.data == BUILTIN:
        data = builtin_scene_path(run_path)
        _stage("synth", _synthesized(data, opts), lambda: _synth(data, opts), timings)
    elif opts.scene:
        raise WsclocError(f"--scene {opts.scene} names a built-in scene, but DATA is {opts.data}; "
                          f"use `wscloc run {BUILTIN} RUN --scene {opts.scene}`")
    else:
        data = Path(opts.data)
    if run.finished("prepare"):
        run.check_same_data(data)  # a rerun on other data must not reuse this run's results
    else:
        check_data(data, prepare_cfg)  # before any work: an unreadable DATA stops here
    prepare_cfg = with_overrides(prepare_cfg, {"data": str(data)})

    def prepared() -> bool:
        if not run.finished("prepare"):
            return False
        had = read_json(run.prepare_config_json)
        for key in PREPARE_FLAGS:
            if key in had and had[key] != getattr(prepare_cfg, key):
                flag = "--" + key.replace("_", "-")
                raise WsclocError(f"{run_path} was prepared with {flag} {had[key]}, not {getattr(prepare_cfg, key)}; "
                                  f"use another RUN directory")
        return True

    _stage("prepare", prepared(), lambda: prepare_main(prepare_cfg, run, progress=opts.progress), timings)
    label_cfg = LabelConfig(**{**stage_preset("label", opts.preset), "init": opts.init, "seed": opts.seed})
    _stage("label", run.finished("label"), lambda: label_main(label_cfg, run, progress=opts.progress), timings)
    pose_runs = [(model, pose_run_name(model, kind), switches) for model in opts.models
                 for kind, switches in POSE_RUNS.items()]
    beside = _start_beside(run, opts, pose_runs)
    try:
        _stage("nerf", run.finished("nerf"), lambda: _nerf(run, opts), timings)
        for model, name, switches in pose_runs:
            if beside is not None and name in beside.names:
                timings[f"pose ({name})"] = beside.wait(name)
                continue
            _stage(f"pose ({name})", run.finished("pose", name),
                   lambda model=model, name=name, switches=switches: _pose(run, model, name, switches, opts),
                   timings)
    finally:
        if beside is not None:
            beside.stop()
    result: dict = {}
    _stage("eval", False, lambda: result.update(metrics=_eval(run, opts.reference)), timings)
    metrics = result["metrics"]
    # the stages beside the others overlapped them: the total is the wall time of the stages
    timings["total"] = time.perf_counter() - t_stages
    if metrics.get("failed"):
        _log(f"run: finished without a report: {metrics['failed']}")
        return metrics
    print(summary_table(metrics, timings, beside.names if beside is not None else ()))
    return metrics


def _needs_no_field(switches: dict) -> bool:
    """A pose model trained on the initial labels without view synthesis or the inter-frame
    loss (a baseline) reads nothing the field stage writes."""
    return switches.get("labels") == "initial" and not switches.get("rvs") and not switches.get("interframe")


def _start_beside(run: RunDir, opts: RunOptions, pose_runs: list) -> "_Beside | None":
    """Start the unfinished pose models that need no field in a second process when other
    stages are left to run beside them, on the CPU with two or more threads; None otherwise."""
    todo = [job for job in pose_runs if not run.finished("pose", job[1])]
    alone = [job for job in todo if _needs_no_field(job[2])]
    others_left = not run.finished("nerf") or len(alone) < len(todo)
    n = torch.get_num_threads()
    if (not opts.beside or not alone or not others_left or n < 2 or launched_world_size() > 1
            or pick_device(opts.device).type != "cpu"):
        return None
    beside = _Beside(run, [_pose_config(model, name, switches, opts) for model, name, switches in alone], n // 2)
    threads.lend(n - n // 2, beside.ended)
    _log(f"run: {', '.join(f'pose ({name})' for name in beside.names)} ... beside the other stages, in a process "
         f"of its own ({n // 2} of {n} torch threads; `--serial`: one stage at a time)")
    return beside


def _train_beside(run_path: str, configs: list[PoseTrainConfig], n_threads: int, results) -> None:
    """The second process of `_Beside`: train the pose models of ``configs`` in turn, one
    (name, seconds, error or None) on ``results`` each."""
    torch.set_num_threads(n_threads)
    run = RunDir(run_path)
    for cfg in configs:
        name = cfg.name
        t0 = time.perf_counter()
        try:
            pose_main(cfg, run, log=lambda m, name=name: _log(f"[{name}] {m}"), progress=False)
        except WsclocError as e:
            results.put((name, time.perf_counter() - t0, str(e)))
            return
        except BaseException as e:  # a bug or an interrupt: the run says what, with where
            results.put((name, time.perf_counter() - t0, f"{type(e).__name__}: {e}\n{traceback.format_exc()}"))
            raise
        results.put((name, time.perf_counter() - t0, None))


class _Beside:
    """Pose models training in a second (spawned) process while this one goes on."""

    def __init__(self, run: RunDir, configs: list[PoseTrainConfig], n_threads: int):
        ctx = multiprocessing.get_context("spawn")  # not fork: a forked child inherits torch's thread pools
        self.names = [cfg.name for cfg in configs]
        self._results = ctx.SimpleQueue()
        self._got: dict[str, tuple[float, str | None]] = {}
        self._process = ctx.Process(target=_train_beside, args=(str(run.path), configs, n_threads, self._results),
                                    name="wscloc-beside")
        self._process.start()

    def ended(self) -> bool:
        return not self._process.is_alive()

    def wait(self, name: str) -> float:
        """Seconds model ``name`` took, once it is trained; its error as a WsclocError."""
        t0 = time.perf_counter()
        while name not in self._got:
            if not self._results.empty():
                n, seconds, error = self._results.get()
                self._got[n] = (seconds, error)
            elif self.ended() and self._results.empty():
                raise WsclocError(f"run: pose ({name}): its process ended without finishing it (exit code "
                                  f"{self._process.exitcode})")
            else:
                time.sleep(0.2)
        seconds, error = self._got[name]
        if error is not None:
            raise WsclocError(f"run: pose ({name}), trained beside the other stages: {error}")
        _log(f"run: pose ({name}): done in {seconds:.0f} s, beside the other stages "
             f"(waited {time.perf_counter() - t0:.0f} s for it)")
        return seconds

    def stop(self) -> None:
        """End the second process if it still runs (this one failed) and take its threads back."""
        if self._process.is_alive():
            self._process.terminate()
        self._process.join()
        threads.reclaim(now=True)


def _builtin_preset(opts: RunOptions) -> str:
    return opts.scene or preset("run", opts.preset).get("synth", "room")


def _synthesized(data: Path, opts: RunOptions) -> bool:
    """Whether the built-in scene is there already; one made from another preset is an error."""
    if not (data / "synth.json").is_file():
        return False
    had = read_json(data / "synth.json").get("config", {}).get("preset")
    want = preset_config(_builtin_preset(opts)).preset
    if had != want:
        raise WsclocError(f"{data} holds the built-in scene {had!r}, not {want!r}; use another RUN directory")
    return True


def _synth(out: Path, opts: RunOptions) -> None:
    builtin_scene(preset_config(_builtin_preset(opts), opts.seed), out, progress=opts.progress, log=_log)


def _background(opts: RunOptions) -> str | None:
    """The field's background: the user's, or sky for an open built-in scene (a street: rays
    that leave the volume see the sky, which no density can stand for)."""
    if opts.background or opts.data not in (None, BUILTIN):
        return opts.background
    scene = preset("scene", preset_config(_builtin_preset(opts)).preset)
    return "sky" if scene.get("layout") == "street" else None


def _nerf(run: RunDir, opts: RunOptions) -> None:
    overrides = {"seed": opts.seed, **({"device": opts.device} if opts.device else {})}
    background = _background(opts)
    if background:
        overrides["background"] = background
    nerf_main(make_config(opts.preset, **overrides), run, progress=opts.progress, log=_log)


def pose_config(model: str, preset_name: str, switches: dict, backbone: str | None = None, **kw) -> PoseTrainConfig:
    """PoseTrainConfig of one pose model of a run preset (`wscloc pose --preset` gives the same)."""
    cfg = PoseTrainConfig(model=model, **preset_overrides(preset_name, model), **switches, **kw)
    if backbone:
        cfg.backbone = backbone
    return cfg


def _pose_config(model: str, name: str, switches: dict, opts: RunOptions) -> PoseTrainConfig:
    return pose_config(model, opts.preset, switches, opts.backbone, seed=opts.seed, device=opts.device, name=name)


def _pose(run: RunDir, model: str, name: str, switches: dict, opts: RunOptions) -> None:
    pose_main(_pose_config(model, name, switches, opts), run, log=_log, progress=opts.progress)


def _eval(run: RunDir, reference: str | None = None) -> dict:
    """The evaluation; once the models are trained a failure here must not fail the run: it is
    reported with the command that redoes it, and the trained models stay usable.  A reference
    that cannot be built leaves the evaluation without it."""
    try:
        try:
            return eval_main(EvalConfig(reference=reference), run)
        except WsclocError as e:
            if reference is None:
                raise
            _log(f"run: eval: no {reference} reference ({e}); evaluating without it")
            return eval_main(EvalConfig(), run)
    except WsclocError as e:
        _log(f"run: eval: {e}")
        return {"failed": f"the evaluation stopped ({e}); the trained models are in {run.path / 'pose'} and "
                          f"`wscloc localize {run.path} PHOTO --out FILE` uses them; retry the report with "
                          f"`wscloc eval {run.path}`"}


def summary_table(metrics: dict, timings: dict, beside=()) -> str:
    """The table `wscloc run` ends with: eval's summary plus where the time went (``beside``:
    the pose models that trained beside the other stages)."""
    beside_names = {f"pose ({name})" for name in beside}
    spent = ", ".join(f"{k} {v:.0f} s" + (" beside the others" if k in beside_names else "")
                      for k, v in timings.items() if k != "total" and v)
    return f"\nWSCLoc run summary\n{format_summary(metrics)}\ntime: {timings.get('total', 0):.0f} s ({spent})"


# -- several scenes ---------------------------------------------------------------------------


def _is_dataset(path: str) -> bool:
    """Whether a positional argument names a dataset: the built-in scene, or a path that exists
    and is neither a run directory nor an empty folder (both can be a RUN)."""
    if path == BUILTIN:
        return True
    p = Path(path)
    if not p.exists():
        return False
    return not (p.is_dir() and ((p / RUN_JSON).is_file() or not any(p.iterdir())))


def plan_runs(paths: list[str]) -> list[tuple[str | None, str | None]]:
    """(DATA, RUN) of each scene the positional arguments name: none (the built-in scene),
    DATA, DATA RUN, or several datasets, each into its default NAME-run.  Two arguments are
    DATA RUN unless the second is a dataset too."""
    if len(paths) <= 1:
        return [(paths[0] if paths else None, None)]
    if len(paths) == 2 and not _is_dataset(paths[1]):
        return [(paths[0], paths[1])]
    missing = [p for p in paths if not _is_dataset(p)]
    if missing:
        raise WsclocError(f"run: {', '.join(missing)}: no such dataset (several arguments are several datasets, "
                          f"each into its own NAME-run; one dataset into a chosen run directory: `wscloc run DATA RUN`)")
    seen: dict[str, str] = {}
    for p in paths:
        run = default_run_name(p)
        if run in seen:
            raise WsclocError(f"run: {seen[run]} and {p} would both run into {run}; run them one at a time, "
                              f"each with its own RUN (`wscloc run DATA RUN`)")
        seen[run] = p
    return [(p, None) for p in paths]


def scene_log_path(opts: RunOptions) -> Path:
    """Where a scene run in a process of its own writes its output: RUN.log beside RUN."""
    run = Path(opts.run or default_run_name(opts.data))
    return run.with_name(run.name + ".log")


@contextlib.contextmanager
def _output_to(path: Path | None):
    """This process's stdout and stderr (its file descriptors, so torch's and COLMAP's too)
    appended to ``path`` for the block; unchanged for None."""
    if path is None:
        yield
        return
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    try:
        with open(path, "ab") as f:
            os.dup2(f.fileno(), 1)
            os.dup2(f.fileno(), 2)
            yield
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        for fd, target in zip(saved, (1, 2)):
            os.dup2(fd, target)
            os.close(fd)


def _lock_note(message: str) -> None:
    _log(f"wscloc run: note: {message}")


def run_scene(opts: RunOptions, log_file: Path | None = None) -> dict:
    """One scene under its run's write lock: a row of `scenes_table` (data, run, seconds, and
    eval's metrics or the error that stopped it; a failure is reported, not raised)."""
    run = opts.run or default_run_name(opts.data)
    row: dict = {"data": opts.data or BUILTIN, "run": run}
    t0 = time.perf_counter()
    try:
        with _output_to(log_file), run_lock(run, "run", note=_lock_note):
            row["metrics"] = run_all(replace(opts, run=run))
    except WsclocError as e:
        row["error"] = str(e)
    except OSError as e:
        row["error"] = f"{e.filename or ''}: {e.strerror or e}"
    row["seconds"] = time.perf_counter() - t0
    return row


def run_scenes(scenes: list[RunOptions], jobs: int = 1, runner: Callable | None = None,
               threads: int = 0) -> list[dict]:
    """Every scene (``runner(opts[, log_file])`` each, default `run_scene`), one after another,
    or up to ``jobs`` at once in processes of their own with ``threads`` torch threads each (0:
    an equal share of the cores), each writing its output to `scene_log_path`; the rows in the
    order of ``scenes``."""
    runner = runner or run_scene
    if jobs <= 1 or len(scenes) == 1:
        return [runner(o) for o in scenes]
    jobs = min(jobs, len(scenes))
    threads = threads or max(1, (os.cpu_count() or 1) // jobs)
    # spawn, not fork: a forked child would inherit the parent's torch and OpenMP threads
    with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"),
                             initializer=torch.set_num_threads, initargs=(threads,)) as pool:
        futures = []
        for o in scenes:
            _log(f"run: {o.data or BUILTIN}: started, output in {scene_log_path(o)}")
            futures.append(pool.submit(runner, replace(o, progress=False), scene_log_path(o)))
        return [f.result() for f in futures]


def scenes_table(rows: list[dict]) -> str:
    """The table over several scenes: per scene its run, median label error before and after
    WFT-NeRF, each model's median test error and the time; then the failures and the reports."""
    models: list[str] = []
    for r in rows:
        models += [m for m in (r.get("metrics") or {}).get("models", {}) if m not in models]
    head = ("scene", "run", "labels med t: initial -> refined", *[f"{m} med t / r(deg)" for m in models], "time")
    table, notes = [head], []
    for r in rows:
        m = r.get("metrics") or {}
        failed = r.get("error") or m.get("failed")
        lab = m.get("labels", {})
        e0, e1 = (lab.get(k, {}).get("errors") or {} for k in ("initial", "refined"))
        labels = " -> ".join(f"{e['trans_median']:.4g}" for e in (e0, e1) if e) or "-"
        cells = []
        for name in models:
            e = m.get("models", {}).get(name, {}).get("errors")
            cells.append(f"{e['trans_median']:.4g} / {e['rot_median_deg']:.3g}" if e else "-")
        table.append((r["data"], r["run"], "failed" if failed else labels, *cells, f"{r.get('seconds', 0):.0f} s"))
        notes.append(f"{r['data']}: {failed}" if failed else f"{r['data']}: report {m.get('report', '-')}")
    widths = [max(len(str(row[i])) for row in table) for i in range(len(head))]
    lines = [f"\nWSCLoc runs: {len(rows)} scenes, {sum(1 for r in rows if not (r.get('error') or (r.get('metrics') or {}).get('failed')))} finished"]
    lines += ["  " + "  ".join(str(c).ljust(w) for c, w in zip(row, widths)).rstrip() for row in table]
    return "\n".join(lines + notes)


def _command(args) -> int:
    apply_torch_threads(args)
    opts = RunOptions(
        preset=args.preset, every=args.every, init=args.init,
        prepare={k: getattr(args, k) for k in PREPARE_FLAGS if k != "every"},
        models=tuple(args.model), backbone=args.backbone,
        seed=args.seed, device=args.device, progress=not args.quiet, reference=args.reference,
        scene=args.scene, background=args.background, beside=not args.serial,
    )
    plans = plan_runs(args.paths)
    if len(plans) == 1:
        data, run = plans[0]
        run = run or default_run_name(data)
        with run_lock(run, "run", note=_lock_note):
            run_all(replace(opts, data=data, run=run))
        return 0
    rows = run_scenes([replace(opts, data=data, run=run) for data, run in plans], args.jobs, threads=args.threads)
    print(scenes_table(rows))
    return 2 if any(r.get("error") or (r.get("metrics") or {}).get("failed") for r in rows) else 0


def register(sub) -> None:
    p = sub.add_parser(
        "run", description=(
            "Run every stage in order on DATA into RUN, skipping stages whose outputs are complete and resuming "
            "an interrupted one. With no DATA, the built-in synthetic room scene (exact ground truth) is generated "
            "as RUN.scene/. Trains two pose regressors: 'baseline' (raw SfM labels, no view synthesis, no "
            "inter-frame loss) and 'wscloc' (refined labels, view synthesis, inter-frame loss), and ends with a "
            "table and the report's path. Presets: quick (a few minutes), standard (default, about 10 minutes on "
            "2 CPU cores for the built-in scene), paper (the paper's sizes; GPU)."
        ),
    )
    p.add_argument("paths", metavar="DATA", nargs="*", default=[],
                   help=f"a dataset (folder, COLMAP project, transforms.json or video file), or '{BUILTIN}' for the "
                        f"built-in synthetic scene (the default); then the run directory (default: {DEFAULT_RUN} for "
                        f"the built-in scene, NAME-run for a dataset NAME). Several datasets: each into its own "
                        f"NAME-run, with a table over all of them at the end")
    p.add_argument("--jobs", type=int, default=1, metavar="N",
                   help="several datasets: run N of them at once, each in a process of its own writing its output "
                        "to NAME-run.log, with --threads torch threads (default: its share of the cores) (default: "
                        "1, one after another)")
    p.add_argument("--preset", choices=preset_names("run"), default="standard", help="stage settings (default: standard)")
    p.add_argument("--every", type=int, default=None, metavar="K", help="keep every K-th training frame (default 10)")
    p.add_argument("--fov-deg", type=float, default=None, metavar="DEG",
                   help="photos / video: horizontal field of view (default: EXIF focal, else a 60 degree guess that "
                        "SfM refines)")
    p.add_argument("--focal-px", type=float, default=None, metavar="PX", help="photos / video: focal length in pixels")
    p.add_argument("--fps", type=float, default=None, help="video: frames kept per second of video")
    p.add_argument("--num-frames", type=int, default=None, metavar="N",
                   help="video: keep about N frames over the clip (default 100)")
    p.add_argument("--max-frames", type=int, default=None, metavar="N", help="video: keep at most N frames")
    p.add_argument("--holdout-every", type=int, default=None, metavar="K",
                   help="data without a test split: hold out the frame midway between kept frames in every K-th gap "
                        "(default 1; 0: none)")
    p.add_argument("--init", choices=("sfm", "input", "gt", "noisy"), default="sfm",
                   help="initial labels (default: sfm, COLMAP on the kept frames)")
    p.add_argument("--model", nargs="+", default=["posenet"], metavar="MODEL",
                   help="pose regressor(s): posenet, dfnet or both (default posenet); models other than PoseNet "
                        "train as RUN/pose/MODEL-baseline and RUN/pose/MODEL-wscloc")
    p.add_argument("--backbone", default=None,
                   help="backbone of the pose regressor(s) (default: the preset's for PoseNet, the model's own otherwise)")
    p.add_argument("--reference", choices=REFERENCES, default=None,
                   help="evaluate against a dense-SfM reference of every frame of the run (data without ground "
                        "truth: a photo folder, a video), built once into RUN/reference/dense/")
    p.add_argument("--scene", choices=preset_names("synth"), default=None,
                   help="the built-in synthetic scene, when DATA is builtin or left out (default: room)")
    p.add_argument("--background", choices=("none", "sky"), default=None,
                   help="the radiance field's background: sky, a learned colour behind the volume, for outdoor "
                        "scenes (default: sky for the built-in street, else none)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default=None, help="torch device (default: cuda when available, else cpu)")
    p.add_argument("--threads", type=int, default=0,
                   help="torch CPU threads (0 = torch's default; use 1 when other jobs share the cores)")
    p.add_argument("--serial", action="store_true",
                   help="one stage at a time (default: on the CPU with 2 or more threads, the baseline regressor "
                        "trains beside the radiance field in a second process)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_command)
