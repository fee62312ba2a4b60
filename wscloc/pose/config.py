"""Configuration of WFT-Pose (plain dataclasses, no torch import: the command line builds its
options from these defaults)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from ..config import config_from_dict
from ..errors import WsclocError

LABEL_KINDS = ("initial", "refined")
# what a PoseNet head regresses for the rotation: a quaternion (4 values), the 6D representation
# (two columns, Gram-Schmidt; Zhou et al. 2019) or a 3x3 matrix projected by SVD (DFNet's)
ROTATIONS = ("quaternion", "6d", "svd")
# how the translation and rotation terms of the pose loss are combined: a fixed beta, or weights
# learned with the network (homoscedastic uncertainty, PoseNet's later version)
LOSS_WEIGHTINGS = ("fixed", "learned")


@dataclass
class RVSConfig:
    translation_m: float = 0.2  # per-axis uniform range of the camera-centre shift, metres
    rotation_deg: float = 10.0  # per-axis uniform range of the rotation, degrees
    views_per_frame: int | None = None  # None: the run's --every (x5 at 20 %, x10 at 10 %)
    refresh_epochs: int = 20  # redraw the views every this many epochs (DFNet: 20)
    units_per_metre: float | None = None  # label units per metre; None: Sim(3) to GT or heuristic
    assumed_spread_m: float = 2.0  # heuristic: RMS spread of the training cameras, metres
    render_batch: int = 4  # views rendered per renderer call
    seed: int = 0

    def __post_init__(self) -> None:
        if self.translation_m < 0 or self.rotation_deg < 0:
            raise WsclocError(f"view synthesis ranges must be >= 0, got {self.translation_m} m / {self.rotation_deg} deg")
        if self.views_per_frame is not None and self.views_per_frame < 0:
            raise WsclocError(f"views per frame must be >= 0, got {self.views_per_frame}")
        if self.refresh_epochs < 1:
            raise WsclocError(f"refresh period must be >= 1 epoch, got {self.refresh_epochs}")



# Configuration keys that do not change what is trained (a resume may change them).
# (``name`` is where the model goes, not what it is.)
NON_SEMANTIC = {"device", "val_every", "checkpoint_every", "log_every", "name"}


@dataclass
class PoseTrainConfig:
    """Configuration of `wscloc pose` (saved to RUN/pose/config.json)."""

    model: str = "posenet"
    name: str | None = None  # RUN/pose/NAME/; None: RUN/pose/
    backbone: str | None = None  # None: the model's default (posenet resnet34, dfnet vgg16)
    # initial backbone weights: imagenet (torchvision's, from torch's hub cache), none, or a local
    # state-dict file; the run presets choose imagenet
    pretrained: str = "none"
    norm: str | None = None  # backbone normalisation: batch | group; None: batch when weights were loaded, else group
    input_width: int | None = None  # None: the working resolution, at most 160 pixels wide
    input_height: int | None = None  # None: from input_width and the frames' aspect ratio
    labels: str = "refined"  # initial (weak SfM labels) or refined (WFT-NeRF)
    # frames the label stage interpolated (SfM did not register them) are left out unless True:
    # their guesses can be far off, and WFT-NeRF does not always pull them in (on the built-in
    # room at 10 % four such frames stay 0.2-1.3 m off after refinement)
    use_interpolated: bool | None = None
    rvs: bool = True  # TE-based random view synthesis
    interframe: bool = True  # inter-frame geometric loss
    steps: int = 3000
    batch_size: int = 16
    lr: float = 3e-4
    lr_final: float = 0.05  # cosine decay to lr * lr_final
    weight_decay: float = 1e-5
    # global gradient-norm limit (0: none): the inter-frame loss differentiates rendered depth at
    # the predicted poses, and while those are still far off one step's gradient can be orders
    # of magnitude above the pose loss's; unclipped, it wrecked Adam's moments and the run
    grad_clip: float = 1.0
    rotation_weight: float = 1.0  # posenet beta (normalised translations)
    rotation: str | None = None  # one of ROTATIONS; None: the model's own (posenet quaternion, dfnet svd)
    loss_weighting: str = "fixed"  # one of LOSS_WEIGHTINGS (posenet)
    hidden_dim: int = 1024
    dropout: float = 0.3
    if_pairs: int = 2  # frame pairs per step
    if_matches: int = 256  # matches sampled per pair per step
    if_min_matches: int = 8  # pairs with fewer verified matches are not used
    # The inter-frame loss is a regulariser of the relative pose of consecutive predictions:
    # started once the pose loss has brought the predictions near the labels (before that the
    # depth rendered at far-off predicted poses says little), and weighted well below the pose
    # loss.  On the room at 10 % (300 steps) weights 1 / 0.1 from 20 % of the steps kept the
    # pose loss from falling at all (1.2 vs 0.37 without the loss).
    if_point_weight: float = 0.1
    if_kl_weight: float = 0.01
    if_start: float = 0.5  # fraction of the steps before the inter-frame loss starts
    val_fraction: float = 0.1  # of the kept, labelled training frames (0: no validation)
    val_every: int = 250
    checkpoint_every: int = 250
    log_every: int = 10
    seed: int = 0
    device: str | None = None  # None: cuda when available, else cpu
    rvs_config: RVSConfig = field(default_factory=RVSConfig)

    def __post_init__(self) -> None:
        if isinstance(self.rvs_config, dict):
            self.rvs_config = RVSConfig(**self.rvs_config)
        if self.labels not in LABEL_KINDS:
            raise WsclocError(f"--labels must be one of {', '.join(LABEL_KINDS)}, got {self.labels!r}")
        for name in ("steps", "batch_size", "if_pairs", "if_matches", "val_every", "checkpoint_every", "log_every"):
            if getattr(self, name) < 1:
                raise WsclocError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0 <= self.val_fraction < 1:
            raise WsclocError(f"validation fraction must be in [0, 1), got {self.val_fraction}")
        if not 0 <= self.if_start <= 1:
            raise WsclocError(f"if_start must be in [0, 1], got {self.if_start}")
        if self.grad_clip < 0:
            raise WsclocError(f"grad_clip must be >= 0, got {self.grad_clip}")
        if self.rotation is not None and self.rotation not in ROTATIONS:
            raise WsclocError(f"rotation must be one of {', '.join(ROTATIONS)}, got {self.rotation!r}")
        if self.loss_weighting not in LOSS_WEIGHTINGS:
            raise WsclocError(f"loss weighting must be one of {', '.join(LOSS_WEIGHTINGS)}, got {self.loss_weighting!r}")
        if self.pretrained is None:  # configurations written before the choice had a name
            self.pretrained = "none"
        if not self.pretrained:
            raise WsclocError("pretrained must be imagenet, none or a weights file, got an empty value")
        if not self.lr > 0:
            raise WsclocError(f"learning rate must be > 0, got {self.lr}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "PoseTrainConfig":
        return config_from_dict(cls, d, "pose configuration")

    def model_config(self, width: int, height: int):
        from .models import ModelConfig  # models imports torch; this config module stays light

        return ModelConfig(
            name=self.model, backbone=self.backbone, pretrained=self.pretrained, input_width=width,
            input_height=height, norm=self.norm, hidden_dim=self.hidden_dim, dropout=self.dropout, rotation_weight=self.rotation_weight,
            rotation=self.rotation, loss_weighting=self.loss_weighting,
        )


