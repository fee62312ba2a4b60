"""The settings of a WFT-NeRF training run (:class:`NerfConfig`, saved as RUN/nerf/config.json)
built from a preset of ``wscloc.presets`` by :func:`make_config`.

Light on purpose: no torch or other heavy import, so the command line can build its options
from these dataclasses without loading the trainer.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from .. import presets
from ..config import config_from_dict
from ..errors import WsclocError

# What `wscloc nerf` trains without --preset: the NeRF of the default `wscloc run`.
DEFAULT_PRESET = "standard"


@dataclass
class NerfConfig:
    """Everything that defines a WFT-NeRF training run (saved as RUN/nerf/config.json)."""

    preset: str = "fast"  # the NeRF preset it started from (a record: make_config applies presets)
    backend: str = "mlp"  # "mlp" (paper-faithful) or a registered fast backend
    field_options: dict = field(default_factory=dict)  # backend constructor options
    # conditioning
    appearance_per_bin: int = 5  # 10 bins x 5 = 50-d appearance code (DFNet NeRF-H)
    transient_per_bin: int = 2  # 10 bins x 2 = 20-d transient code
    embedding_vocab: int = 1000
    time_encoding: str = "sinusoidal"  # sinusoidal | learned | none (ablation: none)
    time_freqs: int = 8
    transient: bool = True  # ablation: False = no transient head
    coarse_to_fine: bool = True  # ablation: False = full positional encoding from step 0
    c2f_start: float = 0.1  # BARF: alpha rises 0 -> L over progress 0.1 -> 0.5
    c2f_end: float = 0.5
    # "sky": a learned colour behind the volume for rays that leave the scene (outdoor scenes
    # with sky, wscloc.nerf.background); "none": every ray ends on the field's own surfaces.
    background: str = "none"
    # rays and samples
    n_coarse: int = 64
    n_fine: int = 64
    rays_per_step: int = 1536
    frames_per_step: int = 0  # 0 = every training frame in every step
    keypoint_fraction: float = 0.5  # share of rays at matched SIFT keypoints
    uniform_rays: bool = False  # ablation: uniform rays only
    near: float | None = None  # normalised z-depth overrides (None = derived)
    far: float | None = None
    # optimisation
    steps: int = 2000
    lr_field: float = 1e-3  # paper: 1e-3
    lr_field_end: float = 1e-4
    # Pose rates decay 10x (BARF decays 100x over 2e5 steps; our runs are short).
    lr_rho: float = 1e-3  # translation part of sim(3), normalised units per step (Adam)
    lr_rho_end: float = 1e-4
    lr_phi: float = 1e-3  # rotation part, radians
    lr_phi_end: float = 1e-4
    lr_sigma: float = 3e-4  # log scale
    lr_sigma_end: float = 3e-5
    pose_start: float = 0.1  # progress at which pose updates begin (when coarse-to-fine starts)
    use_scale: bool = True  # ablation: False = SE(3) corrections only
    gauge: str = "mean"  # mean | first | prior | none (see wscloc.nerf.poses)
    prior_weight: float = 0.0
    # Beyond the paper: a pull of the SfM-registered frames toward their labels, anchor_weight *
    # the mean over them of the squared image motion of their corrections (Trainer.anchor_loss).
    # Bundle adjustment has already fitted those poses to every 2D-3D observation, and at sparse
    # views the field's photometric pull moved them off: without it the registered frames ended
    # 1.5x (room), 3x (object) and 4x (street) worse than SfM's.  Interpolated, completed and
    # given labels (the data's own, noisy ones) are free.  The paper preset sets 0.
    anchor_weight: float = 1000.0
    # The same pull for given labels (your own poses, noisy ones), on their camera centres only:
    # for input poses you trust more than the images' evidence.  Measured at 100 from labels
    # 0.1 m / 5 deg off: the street's translations 0.055 m instead of 0.18 (the field's optimum
    # there lies 0.13 m along the view from the truth), the room's 0.055 instead of 0.014 (its
    # images place the cameras better than the labels did).  No weight suits both, so 0.
    given_weight: float = 0.0
    # Beyond the paper: the rotations of given labels (the data's own, noisy ones) start from the
    # robust average of the relative rotations of prepare's verified pairs
    # (wscloc.geometry.rotation_averaging), camera centres kept.  Along the street, from labels
    # 5 deg off, the joint optimisation turned the rotation error into a translation error (0.10 m
    # -> 0.35 m); the average is 0.7 deg off from 5 deg and 15 deg alike.  SfM-registered frames
    # are held and fix the gauge.  The paper preset sets False.
    rotation_averaging: bool = True
    # Beyond the paper: then the given labels are bundle-adjusted on those matches, chained into
    # tracks, with a prior at each labelled camera centre (wscloc.sfm.adjust); the frames it
    # places are held by the anchor like SfM's.  From labels 0.1 m / 5 deg off, the street's
    # translations were made worse by the field alone (0.10 -> 0.18 m; with it 0.048 m): the
    # field cannot fix a camera's position along its view, the points its matches see can
    # (docs/BENCHMARKS.md, "Noisy labels, bundle-adjusted first").  The paper preset sets False.
    bundle_adjustment: bool = True
    correction_side: str = "left"  # P = Exp(xi) P0 (paper) | "right": P = P0 Exp(xi)
    beta_min: float = 0.1
    transient_weight: float = 0.01
    coarse_weight: float = 1.0
    # Beyond the paper (off by default): reprojection loss of the matched keypoint rays -- the
    # rendered depth at a keypoint, back-projected and projected into the matched frame, should
    # land on the match (Huber, pixels).  Constrains the sparse-view poses geometrically.
    match_weight: float = 0.01  # the paper preset sets 0 (ablation flag --no-match)
    match_huber_px: float = 2.0
    # Beyond the paper: the epipolar (Sampson) error of every verified match of prepare (adjacent
    # frames, other pairs, across sequences) under the current poses, in pixels (Huber).  It needs
    # no rendered depth, and it ties sequences together.  It starts with the pose updates: from
    # step 0 it would move the translations before anything constrains their lengths.  The paper
    # preset sets 0 (ablation flag --no-epipolar).
    epipolar_weight: float = 0.05
    epipolar_huber_px: float = 1.0
    regularization_weight: float = 0.0  # weight of the field's own prior (grid backend: total variation)
    # Frames whose initial label was interpolated (SfM did not register them) train no rays
    # until render-and-match places them; it is tried at these fractions of training, once
    # the coarse-to-fine encoding is complete (earlier renders are too blurred for SIFT).  A
    # frame still unplaced at the end is dropped from the refined labels, with the reason.
    # []: never tried (they stay out of training and are dropped).
    complete_at: list = field(default_factory=lambda: [0.7])
    complete_width: int = 320  # render-and-match works at most this wide
    complete_min_inliers: int = 15  # PnP inliers a placement needs
    max_shift: float = 0.5  # corrections past these are logged, once per frame (normalised units / deg / log scale)
    max_rotation_deg: float = 30.0
    max_log_scale: float = 0.7
    seed: int = 0
    # evaluation and bookkeeping (not part of the training trajectory)
    log_every: int = 50
    checkpoint_every: int = 500
    eval_max_frames: int = 8
    eval_width: int = 0  # PSNR evaluations render at most this wide (images area-downsampled; 0: full size)
    keep_checkpoints: int = 2
    test_pose_steps: int = 0  # test-time pose optimisation steps per test view (BARF)
    render_chunk: int = 4096
    test_views: int = 20  # test views rendered for the test-view PSNR (0: all)
    device: str = "auto"

    # keys that may change between a checkpoint and its resume
    BOOKKEEPING = ("log_every", "checkpoint_every", "eval_max_frames", "eval_width", "keep_checkpoints",
                   "test_pose_steps", "render_chunk", "test_views", "device")
    # Keys a config.json may hold that no setting reads any more.  They are bookkeeping (never
    # in trajectory_dict, which a resume compares), so dropping them cannot change a run.
    IGNORED = ("eval_every",)

    def __post_init__(self) -> None:
        if self.background not in ("none", "sky"):
            raise WsclocError(f"NeRF configuration: background must be 'none' or 'sky', got {self.background!r}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "NerfConfig":
        return config_from_dict(cls, {k: v for k, v in d.items() if k not in cls.IGNORED}, "NeRF configuration")

    def trajectory_dict(self) -> dict:
        """The keys that determine the training trajectory (checked on resume)."""
        return {k: v for k, v in self.to_dict().items() if k not in self.BOOKKEEPING}


def make_config(preset: str = DEFAULT_PRESET, **overrides) -> NerfConfig:
    """The config of a preset with keyword overrides (``field_options`` entries merge into the
    preset's).  ``preset``: a NeRF preset (``wscloc.presets``, kind ``nerf``) or a run preset,
    whose nerf section names a NeRF preset and overrides some of its keys."""
    preset, section = presets.resolve("nerf", preset)
    overrides = {**section, **overrides}
    d = presets.preset("nerf", preset)
    # the preset's field options belong to its backend: another backend starts from its defaults
    same_backend = overrides.get("backend", d.get("backend", "mlp")) == d.get("backend", "mlp")
    fo = dict(d.get("field_options", {})) if same_backend else {}
    fo.update(overrides.pop("field_options", {}) or {})
    d.update(overrides)
    d["field_options"] = fo
    d["preset"] = preset
    return NerfConfig.from_dict(d)
