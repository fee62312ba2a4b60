"""The built-in scenes, generated once and shared by every run that asks for them.

A scene is generated once per (wscloc version, synth format, configuration: preset and seed
included) into the user's cache (``wscloc.io.cache_root()/synth/PRESET-seedN-KEY/``) and then
linked (hard links; copied where the run is on another file system) into each run's
``RUN.scene/``.  The cached folder is written atomically (generated in a temporary folder,
then renamed), so two runs generating the same scene at once both end with a complete one.
Its manifest (``cache-manifest.json``: every file's name, size and SHA-256) is checked before
each use; a folder that fails the check is generated again, with a one-line note.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Callable

from .. import __version__
from ..errors import WsclocError
from ..io import atomic_directory, atomic_write_json, cache_root, read_json
from ..lock import remove_leftovers
from .generate import SYNTH_FORMAT_VERSION, SynthConfig, synthesize

MANIFEST = "cache-manifest.json"
MANIFEST_FORMAT = "wscloc-synth-cache"


def cache_dir(cfg: SynthConfig) -> Path:
    """Where the scene of ``cfg`` is cached: named after its preset and seed, keyed by
    everything that determines its bytes."""
    identity = {"wscloc": __version__, "synth_format": SYNTH_FORMAT_VERSION, "config": cfg.to_dict()}
    key = hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:16]
    return cache_root() / "synth" / f"{cfg.preset}-seed{cfg.seed}-{key}"


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _scene_files(folder: Path) -> list[str]:
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file() and p.name != MANIFEST)


def make_manifest(folder: Path) -> dict:
    files = {name: {"size": (folder / name).stat().st_size, "sha256": _sha256(folder / name)}
             for name in _scene_files(folder)}
    return {"format": MANIFEST_FORMAT, "files": files}


def problem(folder: Path) -> str | None:
    """What is wrong with the cached scene in ``folder`` (None: it matches its manifest)."""
    try:
        manifest = read_json(folder / MANIFEST)
        files = manifest["files"]
    except (WsclocError, KeyError, TypeError):
        return f"no readable {MANIFEST}"
    if manifest.get("format") != MANIFEST_FORMAT or not isinstance(files, dict):
        return f"{MANIFEST} is not a scene manifest"
    extra = sorted(set(_scene_files(folder)) - set(files))
    if extra:
        return f"{extra[0]} is not in its manifest"
    for name, want in files.items():
        path = folder / name
        if not path.is_file():
            return f"{name} is missing"
        if path.stat().st_size != want.get("size"):
            return f"{name} has {path.stat().st_size} bytes, the manifest says {want.get('size')}"
        if _sha256(path) != want.get("sha256"):
            return f"{name} differs from the manifest's hash"
    return None


def cached_scene(cfg: SynthConfig, *, progress: bool = True, log: Callable[[str], None] = print) -> Path:
    """The cached folder of the scene of ``cfg``, generated now unless a complete one is
    there; a damaged one is generated again (``log`` says why)."""
    folder = cache_dir(cfg)
    remove_leftovers(folder.parent)  # what a killed generator left (its temporaries are nested)
    found = folder.exists()
    if found:
        wrong = problem(folder)
        if wrong is None:
            return folder
        log(f"synth cache: {folder}: {wrong}; generating the scene again")
    try:
        with atomic_directory(folder, overwrite=found) as tmp:
            synthesize(tmp, cfg, progress=progress)
            atomic_write_json(tmp / MANIFEST, make_manifest(tmp))
    except (WsclocError, OSError):
        # another run may have put the same scene in place first: use it if it is whole
        if folder.exists() and problem(folder) is None:
            return folder
        raise
    return folder


def link_scene(source: Path, out: Path) -> None:
    """``out`` (which must not exist, or be empty) as a copy of the cached scene ``source``:
    hard links, or copies where a link cannot be made; written atomically."""
    with atomic_directory(out) as tmp:
        for name in read_json(source / MANIFEST)["files"]:
            target = tmp / name
            target.parent.mkdir(parents=True, exist_ok=True)
            try:
                os.link(source / name, target)
            except OSError:  # another file system, or links not allowed
                shutil.copy2(source / name, target)


def _writable(folder: Path) -> bool:
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return False
    return os.access(folder, os.W_OK | os.X_OK)


def builtin_scene(cfg: SynthConfig, out: Path, *, progress: bool = True, log: Callable[[str], None] = print) -> None:
    """Write the built-in scene of ``cfg`` into ``out`` from the cache (generated first when
    the cache lacks it); where the cache cannot be written, generated into ``out`` directly."""
    folder = cache_dir(cfg)
    if not folder.is_dir() and not _writable(folder.parent):
        log(f"synth cache: cannot write {folder.parent}; generating the scene into {out} only "
            f"(set WSCLOC_CACHE to a writable folder to keep it for later runs)")
        synthesize(out, cfg, progress=progress)
        return
    link_scene(cached_scene(cfg, progress=progress, log=log), Path(out))
