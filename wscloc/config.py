"""Configuration: dataclass configs, strict loading, ``--set a.b=v`` overrides, the command
line built from the configs, and the one preset registry.

Every stage has a dataclass config (``PrepareConfig``, ``LabelConfig``, ``NerfConfig``,
``PoseTrainConfig``, ``EvalConfig``); its defaults are the only defaults.  A stage's command
line is generated from its config by :func:`add_config_options` with a table of
:class:`Option` rows (the flag, the dotted config key it sets, its help), so a flag cannot
disagree with the config it fills.  Every stage also takes ``--preset NAME`` (a section of
:data:`wscloc.presets.PRESETS`) and ``--set KEY=VALUE`` for any key, nested keys dotted.

This module must stay light: the command line imports it to build ``wscloc --help``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import typing
from dataclasses import dataclass
from typing import Any

from .errors import WsclocError
from .presets import preset_names_for, stage_preset


def parse_value(text: str) -> Any:
    """A ``--set`` value: JSON when it parses (numbers, true / false, null, lists, objects),
    else the text itself (so ``--set backend=grid`` needs no quotes)."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def parse_sets(items: list[str] | None) -> dict[str, Any]:
    """``["a.b=1", "c=x"]`` -> ``{"a.b": 1, "c": "x"}``."""
    out: dict[str, Any] = {}
    for item in items or []:
        if "=" not in item:
            raise WsclocError(f"--set expects KEY=VALUE, got {item!r}")
        key, value = item.split("=", 1)
        out[key.strip()] = parse_value(value.strip())
    return out


def _field_types(cls) -> dict[str, Any]:
    try:
        return typing.get_type_hints(cls)
    except Exception:  # an annotation that does not resolve: fall back to no nesting
        return {}


def _nested_class(cls, name: str):
    """The dataclass type of field ``name`` of ``cls`` when it is one (for nested configs)."""
    hint = _field_types(cls).get(name)
    for candidate in (hint, *typing.get_args(hint)):
        if isinstance(candidate, type) and dataclasses.is_dataclass(candidate):
            return candidate
    return None


def config_from_dict(cls, data: dict, where: str = "configuration"):
    """``cls(**data)`` with nested dataclass fields built from dicts; an unknown key is an
    error that names it and the known ones (a typo must not be silently ignored)."""
    if not isinstance(data, dict):
        raise WsclocError(f"{where}: expected an object of settings, got {type(data).__name__}")
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise WsclocError(f"{where}: unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    kwargs = {}
    for key, value in data.items():
        sub = _nested_class(cls, key)
        kwargs[key] = config_from_dict(sub, value, f"{where}.{key}") if sub and isinstance(value, dict) else value
    try:
        return cls(**kwargs)
    except TypeError as e:
        raise WsclocError(f"{where}: {e}") from None


def nest(flat: dict[str, Any]) -> dict:
    """``{"a.b": 1, "c": 2}`` -> ``{"a": {"b": 1}, "c": 2}``."""
    out: dict = {}
    for key, value in flat.items():
        parts = key.split(".")
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise WsclocError(f"--set {key}: {p} is a value, not a group of settings")
        node[parts[-1]] = value
    return out


def merge(base: dict, overrides: dict) -> dict:
    """Deep merge of plain dicts: nested dicts merge, everything else replaces."""
    out = dict(base)
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = value
    return out


def with_overrides(config, overrides: dict[str, Any], where: str = "configuration"):
    """A copy of a dataclass config with (dotted or nested) overrides applied, validated like
    a freshly built one."""
    return config_from_dict(type(config), merge(dataclasses.asdict(config), nest(overrides)), where)


# -- the command line ------------------------------------------------------------------------


@dataclass(frozen=True)
class Option:
    """One command-line flag of a stage: ``flag`` sets config key ``key`` (dotted for nested
    configs).  ``const`` makes it a switch that sets that value; ``type`` is taken from the
    config's default when not given."""

    flag: str
    key: str
    help: str = ""
    type: Any = None
    const: Any = None  # a switch's value; None: the flag takes a value
    choices: tuple | None = None
    metavar: str | None = None
    nargs: str | None = None


def value_at(config, key: str) -> Any:
    """The value of dotted ``key`` in a (nested) dataclass config."""
    obj = config
    for part in key.split("."):
        obj = obj[part] if isinstance(obj, dict) else getattr(obj, part)
    return obj


def add_config_options(parser: argparse.ArgumentParser, cls, options: list[Option]) -> None:
    """Add ``options`` to ``parser``; each help text ends with the config's default."""
    defaults = cls()
    for opt in options:
        dest = "cfg:" + opt.key
        if opt.const is not None:
            parser.add_argument(opt.flag, dest=dest, action="store_const", const=opt.const, default=None,
                                help=opt.help)
            continue
        default = value_at(defaults, opt.key)
        kind = opt.type or (type(default) if default is not None and not isinstance(default, bool) else str)
        text = opt.help
        if default is not None and "default" not in text:
            text = f"{text} (default {default})" if text else f"default {default}"
        metavar = None if opt.choices else (opt.metavar or opt.flag.lstrip("-").upper().replace("-", "_"))
        parser.add_argument(opt.flag, dest=dest, type=kind, default=None, choices=opt.choices, metavar=metavar,
                            nargs=opt.nargs, help=text.replace("%", "%%"))


def add_stage_options(parser: argparse.ArgumentParser, presets: list[str] | None = None,
                      default_preset: str | None = None,
                      overwrite_help: str | None = "discard this stage's outputs and start over") -> None:
    """The options every stage has, with the same names: --preset, --set, --overwrite,
    --quiet."""
    if presets:
        parser.add_argument("--preset", choices=presets, default=default_preset,
                            help=f"settings preset (default {default_preset})")
    parser.add_argument("--set", action="append", metavar="KEY=VALUE", default=None,
                        help="override any configuration key (JSON value), nested keys dotted, e.g. "
                             "--set steps=500 --set field_options.width=128; repeatable")
    if overwrite_help is not None:  # None: a stage whose outputs are always rebuilt
        parser.add_argument("--overwrite", action="store_true", help=overwrite_help)
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def add_torch_threads(parser: argparse.ArgumentParser) -> None:
    """``--threads N`` of the stages that compute with torch (see :func:`apply_torch_threads`)."""
    parser.add_argument("--threads", type=int, default=0,
                        help="torch CPU threads (0 = torch's default; use 1 when other jobs share the cores)")


def add_training_processes(parser: argparse.ArgumentParser) -> None:
    """``--threads N`` and ``--nproc N`` of the stages that train data-parallel (`wscloc.distributed`)."""
    add_torch_threads(parser)
    parser.add_argument("--nproc", type=int, default=1,
                        help="train with N processes on this machine (one per GPU; gloo on CPUs): starts the "
                             "command under torchrun (default: 1, one process)")


def apply_torch_threads(args: argparse.Namespace) -> None:
    if getattr(args, "threads", 0):
        import torch  # only the stages that compute with torch get here; the parser stays light

        torch.set_num_threads(args.threads)


def overrides_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """The dotted config keys that the user's flags set, then ``--set`` (which wins)."""
    flat = {k[4:]: v for k, v in vars(args).items() if k.startswith("cfg:") and v is not None}
    flat.update(parse_sets(getattr(args, "set", None)))
    return flat


def config_from_args(cls, args: argparse.Namespace, base: dict | None = None, where: str = "configuration"):
    """The config of one command: ``base`` (a preset's section), then the flags, then --set."""
    return config_from_dict(cls, merge(base or {}, nest(overrides_from_args(args))), where)


@dataclass(frozen=True)
class StageCommand:
    """How one stage appears on the command line (its one-line help is in ``wscloc.cli``): the
    parser is generated from ``config`` (the config class) and ``options``; ``run`` builds the
    config from the parsed arguments and calls the stage's ``main``.  ``preset_kind``: the
    stage whose presets ``--preset`` selects (with the run presets), None for none."""

    name: str
    description: str
    config: Any
    options: tuple
    run: Any  # (args) -> int
    positionals: tuple = (("run", dict(metavar="RUN", help="run directory")),)
    preset_kind: str | None = None
    default_preset: str | None = None
    overwrite_help: str | None = "discard this stage's outputs and start over"
    extra: Any = None  # (parser) -> None: options that are not config keys

    def register(self, sub) -> argparse.ArgumentParser:
        p = sub.add_parser(self.name, description=self.description)
        for name, kw in self.positionals:
            p.add_argument(name, **kw)
        add_config_options(p, self.config, list(self.options))
        presets = None
        if self.preset_kind:
            presets = preset_names_for(self.preset_kind)
        add_stage_options(p, presets, self.default_preset, self.overwrite_help)
        if self.extra is not None:
            self.extra(p)
        p.set_defaults(func=self.run)
        return p


def stage_config(cls, args: argparse.Namespace, base: dict | None = None, stage: str | None = None):
    """The config one stage command runs with: the preset's overrides (``args.preset`` of
    ``stage``'s presets, when the stage has presets), then ``base``, then the flags, then
    --set."""
    start: dict = {}
    if stage and getattr(args, "preset", None):
        start = stage_preset(stage, args.preset)
    return config_from_args(cls, args, merge(start, base or {}), where=f"{stage or 'stage'} configuration")
