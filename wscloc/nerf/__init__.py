"""Stage 3: WFT-NeRF, a radiance field trained jointly with per-frame sim(3) pose corrections.

Modules: ``config`` (:class:`NerfConfig` and its presets; light, no torch), ``data`` (the
training frames in memory), ``field`` (the backend interface and the paper-faithful MLP
field), ``grid_field`` (the fast grid backend), ``encodings`` (positional / histogram / time
encodings), ``render`` (ray sampling and volume rendering), ``occupancy`` (empty-space
skipping for the grid backend, and the renderer a field wants), ``losses`` (the training
losses), ``poses`` (sim(3) corrections), ``sampling`` (ray batches, scene normalisation),
``model`` (field + codes), ``trainer`` (the joint optimisation), ``checkpoint`` (saving and
resuming it), ``stage`` (the run-directory stage behind ``wscloc nerf``) and ``api``
(rendering a trained run).  This package file imports none of them, so ``config`` stays light.

Choices where the paper is silent or ambiguous:

* Time encoding: sinusoidal in a time coordinate tau in [0, 1] (frames ranked by sequence
  then time index), 2 x 8 dims; fixed, so it adds no per-frame free parameters that could
  absorb pose error, and an interpolated tau is meaningful for new views.  ``learned``
  (a per-frame code) and ``none`` are switches.  Only the colour branches see it.
* Appearance: DFNet NeRF-H histogram codes (10 bins x 5 = 50-d, x 2 = 20-d transient) from a
  shared 1000-row table; a new image's unseen percentages snap to the nearest trained row.
* Corrections: P_i = Exp(xi_i) P0_i in normalised scene coordinates (left, the paper's form;
  ``correction_side="right"`` gives BARF's camera-frame form).  Gauge: the part of the
  corrections that is a global similarity is projected out after every step
  (``gauge="mean"``, default); freezing the first frame (``"first"``) is an option but the
  other frames then drift together on our test scenes.
* Scale: samples are placed in camera units, so a frame's sim(3) scale scales its depth range
  and sample spacing; rendered depth is world z-depth (see ``render``).
* Beyond the paper (switch ``--no-match``, off in the ``paper`` preset): a reprojection loss
  on the matched SIFT keypoint rays (rendered depth, back-projected, projected into the
  matched adjacent frame).  Without it, photometric refinement from sparse views moved our
  test scenes' labels little or made them worse; with it the labels improve (tests).
* Beyond the paper (switch ``--no-epipolar``, off in the ``paper`` preset): the Sampson
  epipolar error of every verified match prepare wrote (adjacent frames, other pairs within
  and across sequences) under the current poses.  It needs no depth and ties sequences
  together; the reprojection loss, which trusts the rendered depth, stays on adjacent pairs.
"""
