"""The built-in synthetic scenes: a textured room seen along handheld-like camera paths, a
street walked along (``street``) and an object seen from rings (``object_scene``), with exact
poses and depth and switchable capture degradations (``wscloc synth``).

Public API::

    scene = make_scene("room", seed)                    # geometry + textures (SynthScene)
    scene.at_time(sequence, frame)                      # with that frame's transients placed
    rgb, depth = render(scene, intrinsics, c2w)         # ground-truth renderer
    cfg = preset_config("tiny", seed)                   # SynthConfig (with_overrides(...))
    synthesize(out_dir, cfg)                            # the 7-Scenes-layout dataset
"""

from .degrade import Degradations, FrameCapture, capture_frame, capture_schedule
from .generate import SynthConfig, format_pose, make_paths, preset_config, synthesize
from .renderer import render, trace
from .scene import SynthScene, make_scene
from .trajectories import PathStyle, Trajectory, make_trajectory, path_stats

__all__ = [
    "Degradations", "FrameCapture", "capture_frame", "capture_schedule", "SynthConfig",
    "format_pose", "make_paths", "preset_config", "synthesize", "render", "trace", "SynthScene",
    "make_scene", "PathStyle", "Trajectory", "make_trajectory", "path_stats",
]
