"""Every preset of wscloc, in one registry: plain data, no imports beyond the standard library.

``PRESETS[kind][name]`` is a dict of configuration overrides for one kind of config:

* ``run``: what ``wscloc run --preset NAME`` does, one section per stage.  A section may name
  a preset of its own kind with ``"preset"`` (the nerf section names a ``nerf`` preset), and
  the other keys override that preset.  Running the stages one by one with ``--preset NAME``
  gives what ``wscloc run --preset NAME`` gives.
* ``nerf``: `NerfConfig` overrides (field size, rays, steps, evaluation);
* ``sfm``: `SfmOptions` overrides;
* ``synth``: `SynthConfig` overrides of the built-in synthetic scene's capture;
* ``scene``: the built-in scenes' geometry (`ScenePreset` fields).

Use :func:`preset` (a deep copy, with a clear error for an unknown name) and
:func:`stage_preset` (a stage's overrides under a run or a stage-level name).
"""

from __future__ import annotations

import copy

from .errors import WsclocError

PRESETS: dict[str, dict[str, dict]] = {
    "run": {
        # Half the standard run's steps: a first look in a few minutes.
        "quick": dict(
            synth="room", prepare=dict(every=10),
            nerf=dict(preset="fast", steps=500, test_views=4),
            pose=dict(backbone="resnet18", pretrained="imagenet", steps=250, batch_size=16, input_width=80),
        ),
        # The default: the CPU sizes, the fast grid field and the regressor on 80 x 60 inputs.
        # Every run preset starts the backbone from torchvision's ImageNet weights, as PoseNet and
        # DFNet do (from scratch, and says so, when they are neither cached nor downloadable).
        "standard": dict(
            synth="room", prepare=dict(every=10),
            nerf=dict(preset="fast"),
            pose=dict(backbone="resnet18", pretrained="imagenet", steps=500, batch_size=16, input_width=80),
        ),
        # The paper's sizes, for a GPU.
        "paper": dict(synth="room", prepare=dict(every=10), nerf=dict(preset="paper"), pose=dict(pretrained="imagenet")),
    },
    "nerf": {
        # DFNet NeRF-H scale: 8 x 128, skip at 4, xyz 10 / dir 4 frequencies, 64 + 64 samples,
        # 1536 rays per step from one image, 1e5 steps (GPU); the paper has no match losses and no anchor.
        "paper": dict(backend="mlp", field_options=dict(depth=8, width=128, skip=4, xyz_freqs=10, dir_freqs=4),
                      n_coarse=64, n_fine=64, rays_per_step=1536, frames_per_step=1, steps=100_000,
                      match_weight=0.0, epipolar_weight=0.0, anchor_weight=0.0,
                      rotation_averaging=False, bundle_adjustment=False, checkpoint_every=5000, log_every=100),
        # The paper's MLP field at CPU size: same structure, smaller everything.
        "small": dict(backend="mlp", field_options=dict(depth=4, width=64, skip=2, xyz_freqs=8, dir_freqs=4,
                                                        colour_width=32, transient_depth=2),
                      n_coarse=32, n_fine=32, rays_per_step=1024, frames_per_step=0, steps=2000),
        # The fast grid backend at the small settings: 1000 steps of 1024 rays, minutes on a
        # 2-core CPU; what `wscloc run` uses.
        "fast": dict(backend="grid", field_options={}, n_coarse=32, n_fine=32, rays_per_step=1024,
                     frames_per_step=0, steps=1000, log_every=50, checkpoint_every=250, eval_max_frames=4,
                     eval_width=160, test_views=8),
        # For tests: seconds.
        "tiny": dict(backend="mlp", field_options=dict(depth=3, width=32, skip=0, xyz_freqs=6, dir_freqs=2,
                                                       colour_width=16, transient_depth=1),
                     n_coarse=16, n_fine=16, rays_per_step=256, frames_per_step=0, steps=200, log_every=20,
                     lr_field=1e-2, lr_field_end=1e-3, lr_rho=3e-3, lr_rho_end=3e-4, lr_phi=3e-3, lr_phi_end=3e-4,
                     checkpoint_every=100, time_freqs=4, render_chunk=2048),
    },
    "sfm": {
        # Every step beyond COLMAP's defaults on.
        "sparse": dict(preset="sparse"),
        # COLMAP's defaults (the baseline): exhaustive matching, default thresholds, intrinsics
        # refined, the largest model only.
        "colmap-defaults": dict(preset="colmap-defaults", exhaustive_max_images=10**9, sequence_pairs=False,
                                guided_matching=False, loop_filter=False, relaxed=False, two_view_tracks=False,
                                register_leftovers=False, merge_models=False, link_leftovers=False,
                                check_poses=False, refine_intrinsics=True),
    },
    "synth": {
        # Seconds to render: the fixture of the tests.  Clean images.
        "tiny": dict(preset="tiny", width=64, height=48, sequences=3, frames=10, test_sequences=[3], step_m=0.06,
                     degradations=dict(motion_blur=False, exposure=False, noise=False, rolling_shutter=False)),
        # About 7-Scenes scale: a 5 m room, 4 training + 2 test sequences of 80 frames at
        # 320 x 240, with every capture degradation on, as in real handheld captures.
        "room": dict(preset="room"),
        # Cambridge Landmarks scale: a 60-80 m street, 2 training walks and a test walk of 170
        # frames (30 m) at a walking pace (18 cm a frame: 1.8 m between frames kept at every
        # 10th), with every degradation on (4 renders a blurred frame).
        "street": dict(preset="street", sequences=3, frames=170, test_sequences=[3], step_m=0.18,
                       degradations=dict(blur_samples=4)),
        # DTU / Middlebury: 2 training rings and a test ring of 48 views round one object, from a
        # gantry: no motion blur or rolling shutter, exposure drift and sensor noise kept.
        "object": dict(preset="object", sequences=3, frames=48, test_sequences=[3],
                       degradations=dict(motion_blur=False, rolling_shutter=False)),
        # For tests: 40 x 30 pixels, a handful of clean frames of each.
        "street-tiny": dict(preset="street-tiny", width=40, height=30, sequences=3, frames=6, test_sequences=[3],
                            step_m=0.5, degradations=dict(motion_blur=False, exposure=False, noise=False,
                                                          rolling_shutter=False)),
        "object-tiny": dict(preset="object-tiny", width=40, height=30, sequences=3, frames=8, test_sequences=[3],
                            degradations=dict(motion_blur=False, exposure=False, noise=False, rolling_shutter=False)),
    },
    "scene": {
        "tiny": dict(room_size=((3.8, 4.2), (3.4, 3.8), (2.3, 2.5)), n_central=2, n_peripheral=2, texel_m=0.02,
                     posters_per_wall=(5, 8)),
        "room": dict(room_size=((4.8, 5.4), (4.0, 4.6), (2.5, 2.8)), n_central=3, n_peripheral=5, texel_m=0.005,
                     posters_per_wall=(12, 18)),
        # The other layouts name their builder (wscloc.synth.street, wscloc.synth.object_scene).
        "street": dict(layout="street", length_m=(60.0, 80.0), width_m=(12.0, 16.0), texel_m=0.03,
                       ground_texel_m=0.04, far_texel_m=0.1, pedestrians=6, carts=2, transient_frames=170.0,
                       walks=3),
        "street-tiny": dict(layout="street", length_m=(60.0, 80.0), width_m=(12.0, 16.0), texel_m=0.15,
                            ground_texel_m=0.2, far_texel_m=0.4, pedestrians=6, carts=1, transient_frames=6.0,
                            walks=3),
        "object": dict(layout="object", studio_size=(6.0, 6.0, 3.2), table_size=(1.0, 1.0, 0.75), parts=(3, 5),
                       object_texel_m=0.002, table_texel_m=0.004, studio_texel_m=0.02),
        "object-tiny": dict(layout="object", studio_size=(6.0, 6.0, 3.2), table_size=(1.0, 1.0, 0.75), parts=(3, 5),
                            object_texel_m=0.01, table_texel_m=0.02, studio_texel_m=0.1),
    },
}


def names(kind: str) -> list[str]:
    return list(PRESETS[kind])


def preset(kind: str, name: str) -> dict:
    """A deep copy of preset ``name`` of ``kind``; an unknown name is an error listing the
    known ones."""
    table = PRESETS.get(kind)
    if table is None:
        raise WsclocError(f"no presets of kind {kind!r}; kinds: {', '.join(PRESETS)}")
    if name not in table:
        raise WsclocError(f"unknown {kind} preset {name!r}; choose one of {', '.join(table)}")
    return copy.deepcopy(table[name])


def preset_names_for(stage: str) -> list[str]:
    """The names ``--preset`` of ``stage`` accepts: the run presets, then the stage's own."""
    return names("run") + [n for n in PRESETS.get(stage, {}) if n not in PRESETS["run"]]


def resolve(stage: str, name: str) -> tuple[str | None, dict]:
    """``(own preset name or None, overrides)`` of ``stage`` under preset ``name``: a run
    preset's section for that stage (whose ``"preset"`` key names a preset of the stage's own
    kind), or the stage's own preset ``name`` with no overrides."""
    if name in PRESETS["run"]:
        section = preset("run", name).get(stage, {})
        own = section.pop("preset", None)
        return own, section
    if stage in PRESETS and name in PRESETS[stage]:
        return name, {}
    preset(stage if stage in PRESETS else "run", name)  # raises, listing the known names
    raise AssertionError("unreachable")


def stage_preset(stage: str, name: str) -> dict:
    """The overrides of ``stage``'s config under preset ``name`` (see :func:`resolve`), with the
    stage's own preset merged in and recorded under ``"preset"``."""
    own, overrides = resolve(stage, name)
    if own is None:
        return overrides
    base = preset(stage, own)
    base.update(overrides)
    base["preset"] = own
    return base
