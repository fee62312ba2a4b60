"""The configuration machinery: strict loading, dotted overrides, the parsers generated from
the stage configs, and the one preset registry."""

from __future__ import annotations

import pytest

from wscloc import presets
from wscloc.cli import build_parser
from wscloc.config import config_from_dict, nest, parse_sets, with_overrides
from wscloc.errors import WsclocError
from wscloc.features import SiftConfig
from wscloc.nerf.config import make_config
from wscloc.pose.config import PoseTrainConfig, RVSConfig
from wscloc.stages.label import LabelConfig
from wscloc.stages.prepare import PrepareConfig


def parse(argv):
    return build_parser(argv).parse_args(argv)


def test_unknown_keys_are_errors_that_name_them():
    with pytest.raises(WsclocError, match="unknown key.*evrey"):
        config_from_dict(PrepareConfig, {"evrey": 5})
    with pytest.raises(WsclocError, match=r"sift: unknown key.*max_kp"):
        config_from_dict(PrepareConfig, {"sift": {"max_kp": 5}})
    with pytest.raises(WsclocError, match="unknown key.*stepz"):
        PoseTrainConfig.from_dict({"stepz": 3})  # was dropped silently
    with pytest.raises(WsclocError, match="unknown key.*learning_rate"):
        make_config("tiny", learning_rate=1.0)


def test_nested_configs_load_from_dicts_and_dotted_overrides():
    cfg = config_from_dict(PoseTrainConfig, {"steps": 7, "rvs_config": {"rotation_deg": 3.0}})
    assert cfg.steps == 7 and cfg.rvs_config == RVSConfig(rotation_deg=3.0)
    assert nest({"a.b": 1, "c": 2}) == {"a": {"b": 1}, "c": 2}
    assert parse_sets(["steps=500", "backbone=resnet18", "norm=null", "x.y=[1, 2]"]) == {
        "steps": 500, "backbone": "resnet18", "norm": None, "x.y": [1, 2]}
    out = with_overrides(PrepareConfig(every=5), {"sift.max_keypoints": 100, "pairs": "all"})
    assert out.every == 5 and out.pairs == "all" and out.sift == SiftConfig(max_keypoints=100)
    with pytest.raises(WsclocError, match="--every must be a positive integer"):
        with_overrides(PrepareConfig(), {"every": 0})  # validated like a fresh config


def test_flags_and_set_reach_the_stage_configs():
    from wscloc.stages import label as label_stage
    from wscloc.stages import nerf as nerf_stage

    args = parse(["prepare", "D", "R", "--every", "10", "--no-mutual", "--max-keypoints", "500",
                  "--set", "match.ratio=0.7"])
    captured = {}
    from wscloc.stages import prepare as prepare_stage

    original = prepare_stage.main
    prepare_stage.main = lambda config, run, **kw: captured.update(cfg=config, run=run, **kw)
    try:
        args.func(args)
    finally:
        prepare_stage.main = original
    cfg = captured["cfg"]
    assert (cfg.data, cfg.every, cfg.sift.max_keypoints, cfg.match.mutual, cfg.match.ratio) == ("D", 10, 500, False, 0.7)
    assert captured["run"] == "R" and captured["overwrite"] is False

    largs = parse(["label", "R", "--init", "noisy", "--noise-t", "0.3", "--set", "seed=4"])
    from wscloc.config import stage_config

    lcfg = stage_config(LabelConfig, largs, stage="label")
    assert (lcfg.init, lcfg.noise_t, lcfg.seed, lcfg.noise_r) == ("noisy", 0.3, 4, LabelConfig.noise_r)
    assert label_stage.COMMAND.name == "label"

    ncfg = nerf_stage._config(parse(["nerf", "R", "--preset", "tiny", "--no-c2f", "--steps", "9",
                                     "--set", "field_options.width=48"]))
    assert (ncfg.preset, ncfg.coarse_to_fine, ncfg.steps, ncfg.field_options["width"]) == ("tiny", False, 9, 48)
    assert ncfg.field_options["depth"] == make_config("tiny").field_options["depth"]  # merged, not replaced
    # the preset's MLP field options do not follow a switch to the grid backend
    assert nerf_stage._config(parse(["nerf", "R", "--preset", "tiny", "--backend", "grid"])).field_options == {}


def test_presets_live_in_one_registry():
    assert presets.names("run") == ["quick", "standard", "paper"]
    assert presets.stage_preset("nerf", "quick") == {**presets.preset("nerf", "fast"), "steps": 500,
                                                    "test_views": 4, "preset": "fast"}
    # the paper's pose sizes are the defaults; its backbones start from ImageNet weights
    assert presets.stage_preset("pose", "paper") == {"pretrained": "imagenet"}
    p = presets.preset("nerf", "fast")
    p["steps"] = 1
    assert presets.preset("nerf", "fast")["steps"] == 1000  # a copy each time
    with pytest.raises(WsclocError, match="unknown sfm preset 'fast'.*sparse, colmap-defaults"):
        presets.preset("sfm", "fast")
    assert make_config("paper").backend == "mlp" and make_config("paper").match_weight == 0.0
