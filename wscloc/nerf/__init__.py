"""Stage 3: WFT-NeRF, a radiance field trained jointly with per-frame sim(3) pose corrections.

Modules: ``field`` (the backend interface and the paper-faithful MLP field), ``encodings``
(positional / histogram / time encodings), ``render`` (ray sampling and volume rendering),
``poses`` (sim(3) corrections), ``sampling`` (ray batches, scene normalisation), ``train``
(the trainer) and ``api`` (rendering a trained run).  Heavy imports stay inside the modules.
"""
