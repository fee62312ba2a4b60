"""`wscloc run [DATA] [RUN] [--preset quick|standard|paper] [--scene NAME]`: every stage in order.

prepare -> label -> nerf -> pose (baseline and WSCLoc) -> eval.  With no DATA the built-in
synthetic scene (`room`, or the synth preset ``--scene`` names: `street`, `object`) is
generated first (beside RUN, as ``RUN.scene/``).

A stage whose outputs are complete is skipped: every stage writes its outputs atomically and
its last file marks it finished (prepare: ``prepare/frames.json``; label:
``labels/initial/labels.json``; nerf: ``labels/refined/labels.json``; pose:
``model.json``).  An interrupted stage resumes from its own checkpoints when rerun (nerf and
pose save them periodically).  Eval always runs again: it is cheap and reads the others.

Presets (``wscloc.presets``, kind ``run``) set each stage's configuration; explicit flags
(``--every``, ``--init``) win.  Each stage runs with the config its own command would build
for the same ``--preset``, so running the stages one by one gives the same run.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path

from ..config import apply_torch_threads, with_overrides
from ..errors import WsclocError
from ..formats import load_scene
from ..io import read_json
from ..pose.config import PoseTrainConfig
from ..pose.models import model_class
from ..presets import names as preset_names
from ..presets import preset, stage_preset
from ..run_dir import RunDir
from ..nerf.config import make_config
from ..synth import preset_config, synthesize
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


@dataclass
class RunOptions:
    data: str | None = None
    run: str = "wscloc-run"
    preset: str = "standard"
    every: int | None = None
    init: str = "sfm"
    models: tuple[str, ...] = ("posenet",)
    backbone: str | None = None  # None: the preset's (PoseNet) or the model's default
    seed: int = 0
    device: str | None = None
    progress: bool = True
    scene: str | None = None  # the built-in scene's synth preset; None: the run preset's (room)


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _stage(name: str, done: bool, fn, timings: dict) -> None:
    if done:
        _log(f"run: {name}: complete, skipped")
        timings[name] = 0.0
        return
    _log(f"run: {name} ...")
    t0 = time.perf_counter()
    fn()
    timings[name] = time.perf_counter() - t0
    _log(f"run: {name}: done in {timings[name]:.0f} s")


def builtin_scene_path(run: Path) -> Path:
    return run.with_name(run.name + ".scene")


def check_data(data: Path) -> None:
    """Fail before any work when DATA cannot be read (unknown format, missing files)."""
    if not data.exists():
        raise WsclocError(f"{data}: dataset not found (for the built-in scene in a chosen run directory: "
                          f"`wscloc run builtin RUN`)")
    scene = load_scene(data)
    if not scene.train:
        raise WsclocError(f"{data}: the dataset has no training frames")


def run_all(opts: RunOptions) -> dict:
    preset("run", opts.preset)  # an unknown preset stops here, before any work
    for model in opts.models:  # so does an unknown model name
        model_class(model)
    run_path = Path(opts.run)
    run = RunDir(run_path)
    prepare_cfg = PrepareConfig(**stage_preset("prepare", opts.preset))
    if opts.every:
        prepare_cfg = with_overrides(prepare_cfg, {"every": opts.every})
    timings: dict[str, float] = {}

    if opts.data is None or opts.data == BUILTIN:
        data = builtin_scene_path(run_path)
        _stage("synth", _synthesized(data, opts), lambda: _synth(data, opts), timings)
    elif opts.scene:
        raise WsclocError(f"--scene {opts.scene} names a built-in scene, but DATA is {opts.data}; "
                          f"use `wscloc run {BUILTIN} RUN --scene {opts.scene}`")
    else:
        data = Path(opts.data)
    if not run.finished("prepare"):
        check_data(data)  # before any work: an unreadable DATA stops here
    prepare_cfg = with_overrides(prepare_cfg, {"data": str(data)})

    def prepared() -> bool:
        if not run.finished("prepare"):
            return False
        run.check()
        had = read_json(run.prepare_config_json).get("every")
        if had != prepare_cfg.every:
            raise WsclocError(f"{run_path} was prepared with --every {had}, not {prepare_cfg.every}; "
                              f"use another RUN directory")
        return True

    _stage("prepare", prepared(), lambda: prepare_main(prepare_cfg, run, progress=opts.progress), timings)
    label_cfg = LabelConfig(**{**stage_preset("label", opts.preset), "init": opts.init, "seed": opts.seed})
    _stage("label", run.finished("label"), lambda: label_main(label_cfg, run, progress=opts.progress), timings)
    _stage("nerf", run.finished("nerf"), lambda: _nerf(run, opts), timings)
    for model in opts.models:
        for kind, switches in POSE_RUNS.items():
            name = pose_run_name(model, kind)
            _stage(f"pose ({name})", run.finished("pose", name),
                   lambda model=model, name=name, switches=switches: _pose(run, model, name, switches, opts),
                   timings)
    result: dict = {}
    _stage("eval", False, lambda: result.update(metrics=_eval(run)), timings)
    metrics = result["metrics"]
    timings["total"] = sum(timings.values())
    print(summary_table(metrics, timings))
    return metrics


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
    synthesize(out, preset_config(_builtin_preset(opts), opts.seed), progress=opts.progress)


def _nerf(run: RunDir, opts: RunOptions) -> None:
    overrides = {"seed": opts.seed, **({"device": opts.device} if opts.device else {})}
    nerf_main(make_config(opts.preset, **overrides), run, progress=opts.progress, log=_log)


def pose_config(model: str, preset_name: str, switches: dict, backbone: str | None = None, **kw) -> PoseTrainConfig:
    """PoseTrainConfig of one pose model of a run preset (`wscloc pose --preset` gives the same)."""
    cfg = PoseTrainConfig(model=model, **preset_overrides(preset_name, model), **switches, **kw)
    if backbone:
        cfg.backbone = backbone
    return cfg


def _pose(run: RunDir, model: str, name: str, switches: dict, opts: RunOptions) -> None:
    cfg = pose_config(model, opts.preset, switches, opts.backbone, seed=opts.seed, device=opts.device, name=name)
    pose_main(cfg, run, log=_log, progress=opts.progress)


def _eval(run: RunDir) -> dict:
    return eval_main(EvalConfig(), run)


def summary_table(metrics: dict, timings: dict) -> str:
    """The table `wscloc run` ends with: eval's summary plus where the time went."""
    spent = ", ".join(f"{k} {v:.0f} s" for k, v in timings.items() if k != "total" and v)
    return f"\nWSCLoc run summary\n{format_summary(metrics)}\ntime: {timings.get('total', 0):.0f} s ({spent})"


def _command(args) -> int:
    apply_torch_threads(args)
    opts = RunOptions(
        data=args.data, run=args.run, preset=args.preset, every=args.every, init=args.init,
        models=tuple(args.model), backbone=args.backbone,
        seed=args.seed, device=args.device, progress=not args.quiet, scene=args.scene,
    )
    run_all(opts)
    return 0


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
    p.add_argument("data", metavar="DATA", nargs="?", default=None,
                   help=f"dataset, or '{BUILTIN}' for the built-in synthetic scene (the default)")
    p.add_argument("run", metavar="RUN", nargs="?", default="wscloc-run", help="run directory (default: wscloc-run)")
    p.add_argument("--preset", choices=preset_names("run"), default="standard", help="stage settings (default: standard)")
    p.add_argument("--every", type=int, default=None, metavar="K", help="keep every K-th training frame (default 10)")
    p.add_argument("--init", choices=("sfm", "input", "gt", "noisy"), default="sfm",
                   help="initial labels (default: sfm, COLMAP on the kept frames)")
    p.add_argument("--model", nargs="+", default=["posenet"], metavar="MODEL",
                   help="pose regressor(s): posenet, dfnet or both (default posenet); models other than PoseNet "
                        "train as RUN/pose/MODEL-baseline and RUN/pose/MODEL-wscloc")
    p.add_argument("--backbone", default=None,
                   help="backbone of the pose regressor(s) (default: the preset's for PoseNet, the model's own otherwise)")
    p.add_argument("--scene", choices=preset_names("synth"), default=None,
                   help="the built-in synthetic scene, when DATA is builtin or left out (default: room)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default=None, help="torch device (default: cuda when available, else cpu)")
    p.add_argument("--threads", type=int, default=0,
                   help="torch CPU threads (0 = torch's default; use 1 when other jobs share the cores)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_command)
