"""Structure-from-motion on sparse views, through pycolmap (COLMAP 4.x).

`run_sfm` reconstructs the kept training frames of a run and returns their camera-to-world
poses, the sparse points and, for each frame it could not register, the reason as far as
COLMAP's database and model expose it.

Two presets (`SfmOptions.from_preset`), the second a switch per step so each can be measured:

* ``colmap-defaults``: what a user gets from COLMAP out of the box (SIFT extraction,
  exhaustive matching, incremental mapping with default thresholds, intrinsics refined,
  largest model), given our known intrinsics as the camera prior.  The baseline.
* ``sparse`` (default): the same tools set up for few, wide-baseline, degraded views:

  1. pairs: all pairs when the set is small (``exhaustive_max_images``), always each kept
     frame with its next ``sequential_overlap`` kept frames of its sequence;
  2. loop filter: repeated texture produces wrong but "verified" two-view geometry between
     frames far apart in capture order.  Such pairs are held out of the first mapping pass
     unless strong (an essential-matrix geometry with ``loop_min_inliers``); after it, a
     held-out pair goes back only if the model's poses of its two frames fit its matches
     (epipolar check);
  3. relaxed two-view, initial-pair and registration thresholds, intrinsics fixed;
  4. leftovers: a second mapping pass continues from the largest model with more relaxed
     registration thresholds, so frames left out or put in other models are registered;
  5. merging: a smaller model is aligned to the largest with one Sim(3) (LO-RANSAC on 3D-3D
     correspondences from shared frames and verified matches) or, where they share too few
     3D points, anchored on a frame both registered with the scale from a 1-D search over the
     epipolar fit of its frames' matches with other main frames; accepted only if its moved
     frames then fit their verified matches with the main model's frames;
  6. pose check: a registered frame whose verified matches with the other registered
     frames mostly contradict its pose (epipolar check), or whose centre lies far outside
     all others, is a wrong registration and is dropped (reported with the reason);
  7. relative poses: a frame still without a pose (or dropped by the pose check) gets the
     rotation of its essential matrix with its best-matched registered frame and the position
     where the rays towards it from that frame and from a second one meet (the second
     direction fitted under the known rotation to a denser SIFT pass), if those rays fix it
     well enough given their uncertainties; COLMAP then triangulates its matches, registers
     what follows from them and bundle-adjusts, and the pose check runs again on them;
  8. optional (``features="prepare"``): import prepare's own SIFT features and its verified
     matches instead of extracting COLMAP's.

Frames left without a pose are reported with the reason as far as COLMAP's database and
model show it (`explain_unregistered`).

Modules: ``options`` (`SfmOptions` and its presets, `SfmImage`, `SfmStep`, `SfmResult`; light),
``database`` (COLMAP's conventions, the database, pairs, matching, the loop filter),
``mapping`` (incremental mapping, reading a model), ``merge`` (step 5), ``checks`` (step 6
and the reasons), ``link`` (step 7), ``pipeline`` (`run_sfm`: the steps over one `SfmState`).
The two-view geometry they use is `wscloc.geometry.twoview`.

Public API:
run_sfm (from .pipeline), SfmOptions, SfmImage, SfmStep, SfmResult (from .options).
"""

from __future__ import annotations

from .options import SfmImage, SfmOptions, SfmResult, SfmStep
from .pipeline import run_sfm

__all__ = ["run_sfm", "SfmOptions", "SfmImage", "SfmStep", "SfmResult"]
