"""Pose regressors behind one small interface, and a registry of them.

Interface (:class:`PoseRegressor`): images (B, 3, H, W) float in [0, 1] go in,
camera-to-world poses (B, 4, 4) in the label frame come out.  Every regressor

* owns its backbone and head and maps images to a raw head output ``raw`` (B, D)
  (:meth:`PoseRegressor.forward`);
* decodes ``raw`` into a rotation and a translation, differentiably, so that losses on the
  pose itself (the inter-frame loss) train the network (:meth:`PoseRegressor.decode`);
* defines its own supervised pose loss on ``raw`` (:meth:`PoseRegressor.pose_loss`).

Translations are regressed in normalised label units, ``(t - centre) / scale``, with centre and
scale of the training labels stored in the model (buffers, saved with the weights), so loss
weights do not depend on the arbitrary scale of an SfM frame (DFNet users had to hand-tune
per-scene normalisation constants; here it is computed from the labels).  Images are
normalised with the ImageNet mean and standard deviation inside the model.

Adding a model is one subclass plus ``@register_model``::

    @register_model
    class MyNet(PoseRegressor):
        name = "mynet"
        default_backbone = "resnet18"
        raw_dim = 9
        def decode(self, raw): ...        # -> R (B, 3, 3), t_norm (B, 3)
        def pose_loss(self, raw, R_gt, t_gt_norm): ...

Backbones are torchvision models.  ``pretrained`` says where their initial weights come from:
``"imagenet"`` takes torchvision's ImageNet weights of that architecture (its weight enum, e.g.
``ResNet18_Weights.IMAGENET1K_V1``) through torch's hub cache, ``$TORCH_HOME/hub/checkpoints/``,
exactly where torchvision keeps them (downloaded there when missing and the network allows;
offline, one line says so and the backbone trains from scratch); ``"none"`` trains from scratch;
anything else is a local file holding a torchvision classification-model state dict (``.pth``
read with ``weights_only=True``, or ``.safetensors``).  ``ModelConfig.weights`` records which
weights were actually used.
"""

from __future__ import annotations

import socket
import sys
import urllib.error
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Callable, ClassVar
from urllib.parse import urlparse

import numpy as np
import torch
import torchvision
from safetensors.torch import load_file, save
from torch import nn

from ..errors import WsclocError
from ..geometry import matrix_to_quat_wxyz, project_to_so3, quat_wxyz_to_matrix
from ..io import atomic_write_bytes, atomic_write_json, read_json
from .config import LOSS_WEIGHTINGS, ROTATIONS
from .losses import dfnet_loss, quaternion_distance, weighted_pose_loss

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

# -- backbones ------------------------------------------------------------------------------

# name -> (torchvision constructor name, feature channels, smallest input side that works)
BACKBONES: dict[str, tuple[str, int, int]] = {
    "resnet18": ("resnet18", 512, 16),
    "resnet34": ("resnet34", 512, 16),
    "resnet50": ("resnet50", 2048, 16),
    "vgg16": ("vgg16", 512, 32),
    "mobilenet_v2": ("mobilenet_v2", 1280, 16),
    "mobilenet_v3_small": ("mobilenet_v3_small", 576, 16),
}


def load_state_dict_file(path: str | Path) -> dict[str, torch.Tensor]:
    """Read a state dict from ``.safetensors`` or a torch file (``weights_only=True``)."""
    path = Path(path)
    if not path.is_file():
        raise WsclocError(f"{path}: pretrained weights file not found (expected imagenet, none or a local state-dict file)")
    try:
        if path.suffix == ".safetensors":

            sd = load_file(str(path))
        else:
            sd = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # pickle errors, truncated files, non-weights content
        raise WsclocError(f"{path}: cannot read weights ({type(e).__name__}: {e})") from None
    if isinstance(sd, dict) and "state_dict" in sd and isinstance(sd["state_dict"], dict):
        sd = sd["state_dict"]
    if not isinstance(sd, dict) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise WsclocError(f"{path}: expected a state dict (name -> tensor)")
    return sd


NORMS = ("batch", "group")


def batchnorm_to_groupnorm(module: nn.Module, groups: int = 8) -> nn.Module:
    """Replace every BatchNorm2d in ``module`` (in place) by GroupNorm with ``groups`` groups
    (one group for channel counts not divisible by it), keeping the affine parameters."""
    for name, child in module.named_children():
        if isinstance(child, nn.BatchNorm2d):
            C = child.num_features
            gn = nn.GroupNorm(groups if C % groups == 0 else 1, C, eps=child.eps)
            with torch.no_grad():
                gn.weight.copy_(child.weight)
                gn.bias.copy_(child.bias)
            setattr(module, name, gn)
        else:
            batchnorm_to_groupnorm(child, groups)
    return module


PRETRAINED_IMAGENET = "imagenet"
PRETRAINED_NONE = "none"
OFFLINE_FALLBACK = "none (imagenet weights not available offline)"
DOWNLOAD_TIMEOUT_S = 30.0  # a network that drops packets must not stall training for minutes

# download URLs that failed in this process: the second model of a run does not wait again
_UNAVAILABLE: set[str] = set()


@dataclass
class BackboneWeights:
    """Initial weights of a backbone: the state dict of the full torchvision model (None: from
    scratch) and the label model.json records ("imagenet (torchvision ResNet18_Weights.IMAGENET1K_V1)",
    "none", "file PATH", or the offline fallback)."""

    state_dict: dict[str, torch.Tensor] | None
    label: str


def imagenet_weights(name: str):
    """torchvision's ImageNet weight enum member of backbone ``name`` (IMAGENET1K_V1)."""
    if name not in BACKBONES:
        raise WsclocError(f"unknown backbone {name!r}; known: {', '.join(sorted(BACKBONES))}")
    return torchvision.models.get_model_weights(BACKBONES[name][0]).IMAGENET1K_V1


def hub_cache_file(weights) -> Path:
    """Where torchvision keeps the file of a weight enum member: torch's hub cache
    ($TORCH_HOME/hub/checkpoints/) under the file name of its URL."""
    return Path(torch.hub.get_dir()) / "checkpoints" / Path(urlparse(weights.url).path).name


def _imagenet(name: str, log: Callable[[str], None]) -> BackboneWeights:
    weights = imagenet_weights(name)
    label = f"imagenet (torchvision {type(weights).__name__}.{weights.name})"
    cached = hub_cache_file(weights)
    if cached.is_file():
        return BackboneWeights(load_state_dict_file(cached), label)
    if weights.url not in _UNAVAILABLE:
        previous = socket.getdefaulttimeout()
        socket.setdefaulttimeout(DOWNLOAD_TIMEOUT_S)
        try:  # torch's hub download, as torchvision's: same URL, same cache file, hash prefix checked
            cached.parent.mkdir(parents=True, exist_ok=True)
            hash_prefix = torch.hub.HASH_REGEX.search(cached.name)
            torch.hub.download_url_to_file(weights.url, str(cached), hash_prefix.group(1) if hash_prefix else None,
                                           progress=False)
        except (urllib.error.URLError, OSError, RuntimeError):
            _UNAVAILABLE.add(weights.url)
        finally:
            socket.setdefaulttimeout(previous)
    if cached.is_file():
        return BackboneWeights(load_state_dict_file(cached), label)
    log(f"pose: no ImageNet weights for {name} ({cached} is missing and cannot be downloaded); "
        f"training from scratch")
    return BackboneWeights(None, OFFLINE_FALLBACK)


def backbone_weights(name: str, pretrained: str | Path | None, log: Callable[[str], None] | None = None) -> BackboneWeights:
    """The initial weights ``pretrained`` names for backbone ``name``: "imagenet", "none" (or
    None), or a local state-dict file (see the module docstring)."""
    if pretrained is None or str(pretrained) == PRETRAINED_NONE:
        return BackboneWeights(None, PRETRAINED_NONE)
    if str(pretrained) == PRETRAINED_IMAGENET:
        return _imagenet(name, log or (lambda m: print(m, file=sys.stderr)))
    return BackboneWeights(load_state_dict_file(pretrained), f"file {pretrained}")


def build_backbone(name: str, weights: BackboneWeights | None = None, norm: str = "batch") -> tuple[nn.Module, int]:
    """A torchvision feature extractor: module mapping (B, 3, H, W) -> (B, C, h, w), and C.

    ``weights``: initial weights from :func:`backbone_weights` (None: from scratch); the
    classifier part of the full model is dropped.
    ``norm``: "batch" keeps torchvision's BatchNorm; "group" swaps it for GroupNorm (8 groups).
    Why: trained from scratch on a few dozen small images, BatchNorm's running statistics do not
    match the batch statistics the network learned with, and eval-mode predictions collapse
    (tiny synthetic scene, MobileNetV3 at 32x24: training-mode error 0.03 units, eval-mode 0.83,
    i.e. the mean pose); GroupNorm behaves the same in training and at test time.
    """
    if norm not in NORMS:
        raise WsclocError(f"unknown normalisation {norm!r}; expected one of {', '.join(NORMS)}")

    if name not in BACKBONES:
        raise WsclocError(f"unknown backbone {name!r}; known: {', '.join(sorted(BACKBONES))}")
    ctor, channels, _ = BACKBONES[name]
    full = getattr(torchvision.models, ctor)(weights=None)
    if weights is not None and weights.state_dict is not None:
        missing, unexpected = full.load_state_dict(weights.state_dict, strict=False)
        if missing or unexpected:
            raise WsclocError(
                f"{weights.label}: not a torchvision {ctor} state dict "
                f"(missing {len(missing)} keys, e.g. {missing[:3]}; unexpected {len(unexpected)}, e.g. {unexpected[:3]})"
            )
    if name.startswith("resnet"):
        body = nn.Sequential(full.conv1, full.bn1, full.relu, full.maxpool, full.layer1, full.layer2, full.layer3, full.layer4)
    else:  # vgg / mobilenet: their `features` trunk
        body = full.features
    if norm == "group":
        batchnorm_to_groupnorm(body)
    return body, channels


# -- a differentiable nearest rotation ------------------------------------------------------


class _SpecialProcrustes(torch.autograd.Function):
    """R = U diag(1, 1, d) V^T for M = U S V^T, d = sign det(U V^T), with the closed-form
    backward.  Autograd through torch.linalg.svd divides by s_i^2 - s_j^2, which blows up for
    the nearly orthonormal matrices a trained network outputs; the derivative of R itself only
    divides by c_ij = s_j + d_i d_j s_i (nonzero unless M is rank deficient, or d = -1 with
    s_2 = s_3, where the nearest rotation itself jumps).  With P = U^T dM V: dR = U Q V^T,
    Q_ij = (d_j P_ij - d_i P_ji) / c_ij, Q_ii = 0."""

    @staticmethod
    def forward(ctx, M):
        U, S, Vh = torch.linalg.svd(M)
        d = torch.sign(torch.linalg.det(U @ Vh))
        d = torch.where(d == 0, torch.ones_like(d), d)
        D = torch.stack([torch.ones_like(d), torch.ones_like(d), d], -1)
        ctx.save_for_backward(U, S, Vh, D)
        return (U * D[..., None, :]) @ Vh

    @staticmethod
    def backward(ctx, G):
        U, S, Vh, D = ctx.saved_tensors
        V = Vh.transpose(-1, -2)
        Mx = U.transpose(-1, -2) @ G @ V  # the gradient expressed in the SVD bases
        dd = D[..., :, None] * D[..., None, :]  # d_i d_j
        denom = S[..., None, :] + dd * S[..., :, None]  # s_j + d_i d_j s_i
        denom = torch.where(denom.abs() < 1e-12, torch.full_like(denom, 1e-12), denom)
        # dL/dP_ab = d_b (M_ab / c_ab - M_ba / c_ba); c is symmetric only where d_a = d_b
        ratio = Mx / denom
        gP = D[..., None, :] * (ratio - ratio.transpose(-1, -2))
        eye = torch.eye(3, dtype=gP.dtype, device=gP.device)
        gP = gP * (1 - eye)
        return U @ gP @ Vh


def special_procrustes(M: torch.Tensor) -> torch.Tensor:
    """Nearest rotation to each (..., 3, 3) matrix (as geometry.project_to_so3), with a
    gradient that stays finite near orthonormal inputs."""
    shape = M.shape
    return _SpecialProcrustes.apply(M.reshape(-1, 3, 3)).reshape(shape)


# -- the interface --------------------------------------------------------------------------


@dataclass
class ModelConfig:
    """Everything needed to rebuild a regressor (stored in model.json beside the weights)."""

    name: str = "posenet"
    backbone: str | None = None  # None: the model's default (posenet: resnet34, dfnet: vgg16)
    pretrained: str | None = None  # initial backbone weights: imagenet | none | FILE (None: none)
    input_width: int = 160
    input_height: int = 120
    hidden_dim: int = 1024  # posenet: width of the fully connected layer before the two heads
    dropout: float = 0.3  # posenet: dropout on that layer during training
    rotation_weight: float = 1.0  # posenet: beta in ||t - t_hat|| + beta ||q - q_hat|| (normalised t)
    norm: str | None = None  # backbone normalisation, batch | group; None: batch when weights were loaded, else group
    rotation: str | None = None  # posenet: quaternion | 6d | svd (config.ROTATIONS); None: quaternion
    loss_weighting: str = "fixed"  # posenet: fixed (beta) | learned (config.LOSS_WEIGHTINGS)
    weights: str | None = None  # set when built: the initial weights actually used (BackboneWeights.label)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})


class PoseRegressor(nn.Module):
    """Base class: images (B, 3, H, W) in [0, 1] -> camera-to-world poses (B, 4, 4).

    Subclasses set ``name``, ``default_backbone``, ``raw_dim`` and implement :meth:`decode`
    and :meth:`pose_loss`; they may override :meth:`build_head` or :meth:`features`.
    """

    name: ClassVar[str] = ""
    default_backbone: ClassVar[str] = "resnet34"
    raw_dim: ClassVar[int] = 0

    def __init__(self, config: ModelConfig, log: Callable[[str], None] | None = None):
        super().__init__()
        backbone = config.backbone or self.default_backbone
        min_side = BACKBONES.get(backbone, ("", 0, 16))[2]
        if min(config.input_width, config.input_height) < min_side:
            raise WsclocError(
                f"input size {config.input_width}x{config.input_height} is too small for backbone {backbone!r} "
                f"(needs at least {min_side} pixels per side)"
            )
        weights = backbone_weights(backbone, config.pretrained, log)
        # the norm follows the weights actually loaded: an offline fallback trains from scratch
        norm = config.norm or ("batch" if weights.state_dict is not None else "group")
        self.config = config = replace(config, norm=norm, weights=weights.label)
        self.backbone, self.feature_dim = build_backbone(backbone, weights, norm)
        self.pool = nn.AdaptiveAvgPool2d(1)
        self.head = self.build_head(self.feature_dim)
        self.register_buffer("pixel_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1))
        self.register_buffer("pixel_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1))
        # label-frame normalisation of translations (set from the training labels)
        self.register_buffer("t_centre", torch.zeros(3, dtype=torch.float64))
        self.register_buffer("t_scale", torch.ones((), dtype=torch.float64))

    # -- to implement ----------------------------------------------------------------------
    def build_head(self, feature_dim: int) -> nn.Module:
        return nn.Linear(feature_dim, self.raw_dim)

    def decode(self, raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """raw (B, D) -> (R (B, 3, 3), t_norm (B, 3)), differentiable."""
        raise NotImplementedError

    def pose_loss(self, raw: torch.Tensor, R_gt: torch.Tensor, t_gt_norm: torch.Tensor,
                  positioned: torch.Tensor | None = None) -> torch.Tensor:
        """Supervised loss of raw (B, D) against rotations (B, 3, 3) and normalised translations
        (B, 3); ``positioned`` (B,) bool: False where the label is a rotation alone (its
        translation term is left out), None: every label has a position."""
        raise NotImplementedError

    def decode_for_inference(self, raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.decode(raw)

    # -- shared ----------------------------------------------------------------------------
    def features(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) in [0, 1] -> (B, C)."""
        x = (images - self.pixel_mean) / self.pixel_std
        return self.pool(self.backbone(x)).flatten(1)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) in [0, 1] -> raw head output (B, raw_dim)."""
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"images must be (B, 3, H, W), got {tuple(images.shape)}")
        return self.head(self.features(images))

    def set_normalisation(self, centre, scale: float) -> None:
        self.t_centre.copy_(torch.as_tensor(np.asarray(centre, dtype=np.float64)))
        self.t_scale.fill_(float(scale))

    def normalise_translation(self, t: torch.Tensor) -> torch.Tensor:
        return (t - self.t_centre.to(t)) / self.t_scale.to(t)

    def _compose(self, R: torch.Tensor, t_norm: torch.Tensor) -> torch.Tensor:
        t = t_norm.to(self.t_centre.dtype) * self.t_scale + self.t_centre
        c2w = torch.zeros(R.shape[0], 4, 4, dtype=self.t_centre.dtype, device=R.device)
        c2w[:, :3, :3] = R.to(c2w.dtype)
        c2w[:, :3, 3] = t
        c2w[:, 3, 3] = 1
        return c2w

    def raw_to_c2w(self, raw: torch.Tensor) -> torch.Tensor:
        """raw (B, D) -> camera-to-world (B, 4, 4) float64 in the label frame, differentiable."""
        R, t_norm = self.decode(raw)
        return self._compose(R, t_norm)

    def loss(self, raw: torch.Tensor, target_c2w: torch.Tensor, positioned: torch.Tensor | None = None) -> torch.Tensor:
        """The model's pose loss against camera-to-world labels (B, 4, 4) in the label frame;
        ``positioned`` (B,) bool marks the labels whose translation counts (None: all)."""
        target_c2w = target_c2w.to(raw.device)
        R_gt = target_c2w[:, :3, :3].to(raw.dtype)
        t_gt = self.normalise_translation(target_c2w[:, :3, 3].to(self.t_centre.dtype)).to(raw.dtype)
        return self.pose_loss(raw, R_gt, t_gt, None if positioned is None else positioned.to(raw.device))

    @torch.inference_mode()
    def predict(self, images: torch.Tensor) -> torch.Tensor:
        """Inference: (B, 3, H, W) -> c2w (B, 4, 4) float64, rotations exactly orthonormal."""
        raw = self(images)
        R, t_norm = self.decode_for_inference(raw)
        R = project_to_so3(R.to(torch.float64))  # exact in float64 (no gradient needed here)
        return self._compose(R, t_norm)


# -- registry -------------------------------------------------------------------------------

MODELS: dict[str, type[PoseRegressor]] = {}


def register_model(cls: type[PoseRegressor]) -> type[PoseRegressor]:
    """Class decorator: make a regressor available by its ``name`` (``--model NAME``)."""
    if not cls.name:
        raise ValueError(f"{cls.__name__} has no name")
    if cls.name in MODELS and MODELS[cls.name] is not cls:
        raise ValueError(f"a pose model named {cls.name!r} is already registered")
    MODELS[cls.name] = cls
    return cls


def model_class(name: str) -> type[PoseRegressor]:
    if name not in MODELS:
        raise WsclocError(f"unknown pose model {name!r}; known models: {', '.join(sorted(MODELS))}")
    return MODELS[name]


def build_model(config: ModelConfig, log: Callable[[str], None] | None = None) -> PoseRegressor:
    """The regressor ``config`` describes; ``log`` gets the one line of an offline ImageNet fallback."""
    return model_class(config.name)(config, log)


# -- the two models of the paper ------------------------------------------------------------


# -- rotation representations --------------------------------------------------------------

ROTATION_DIMS = {"quaternion": 4, "6d": 6, "svd": 9}  # values the head regresses for a rotation


def rotation_from_6d(r: torch.Tensor) -> torch.Tensor:
    """(B, 6) -> (B, 3, 3): the first two columns of R, made orthonormal by Gram-Schmidt (Zhou et
    al. 2019, a representation continuous over all of SO(3), unlike quaternions or Euler angles)."""
    a1, a2 = r[:, :3], r[:, 3:6]
    b1 = a1 / a1.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    a2 = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = a2 / a2.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    return torch.stack([b1, b2, torch.linalg.cross(b1, b2)], -1)


def decode_rotation(kind: str, r: torch.Tensor) -> torch.Tensor:
    """(B, ROTATION_DIMS[kind]) -> rotations (B, 3, 3), differentiably."""
    if kind == "quaternion":
        # a quaternion of norm ~0 has no rotation; keep the gradient finite
        return quat_wxyz_to_matrix(r / r.norm(dim=-1, keepdim=True).clamp_min(1e-8))
    if kind == "6d":
        return rotation_from_6d(r)
    return special_procrustes(r.reshape(-1, 3, 3))


def rotation_distance(kind: str, r: torch.Tensor, R_gt: torch.Tensor) -> torch.Tensor:
    """(B,) distance of the regressed values to the true rotations: quaternion distance (sign
    invariant), Frobenius distance of the 6D decoding, or of the raw 3x3 matrix (as DFNet's
    loss, before the projection)."""
    if kind == "quaternion":
        return quaternion_distance(r, matrix_to_quat_wxyz(R_gt))
    M = rotation_from_6d(r) if kind == "6d" else r.reshape(-1, 3, 3)
    return (M - R_gt.to(M)).flatten(1).norm(dim=-1)


@register_model
class PoseNet(PoseRegressor):
    """PoseNet (Kendall et al. 2015) on a ResNet: pooled features -> FC + ReLU + dropout ->
    translation (3) and rotation (``config.rotation``: a quaternion wxyz by default, or 6D, or
    a 3x3 matrix).  Loss ||t - t_hat|| + beta d(R, R_hat) (d: see :func:`rotation_distance`), or
    with ``config.loss_weighting == "learned"`` the two terms weighted by learned log-variances
    (Kendall and Cipolla 2017; initialised as theirs, s_t = 0, s_r = -3)."""

    name = "posenet"
    default_backbone = "resnet34"
    raw_dim = 7

    def __init__(self, config: ModelConfig, log: Callable[[str], None] | None = None):
        rotation = config.rotation or "quaternion"
        if rotation not in ROTATIONS or config.loss_weighting not in LOSS_WEIGHTINGS:
            raise WsclocError(f"posenet: unknown rotation {rotation!r} or loss weighting {config.loss_weighting!r}; "
                              f"expected one of {', '.join(ROTATIONS)} and one of {', '.join(LOSS_WEIGHTINGS)}")
        self.rotation = rotation
        self.raw_dim = 3 + ROTATION_DIMS[rotation]
        super().__init__(config, log)
        learned = config.loss_weighting == "learned"
        self.log_vars = nn.Parameter(torch.tensor([0.0, -3.0])) if learned else None

    def build_head(self, feature_dim: int) -> nn.Module:
        c = self.config
        return nn.Sequential(
            nn.Linear(feature_dim, c.hidden_dim), nn.ReLU(inplace=True), nn.Dropout(c.dropout),
            nn.Linear(c.hidden_dim, self.raw_dim),
        )

    def decode(self, raw):
        return decode_rotation(self.rotation, raw[:, 3:]), raw[:, :3]

    def pose_loss(self, raw, R_gt, t_gt_norm, positioned=None):
        dt = (raw[:, :3] - t_gt_norm.to(raw)).norm(dim=-1)
        if positioned is not None:
            dt = torch.where(positioned, dt, torch.zeros_like(dt))
        dr = rotation_distance(self.rotation, raw[:, 3:], R_gt)
        return weighted_pose_loss(dt, dr, self.config.rotation_weight, self.log_vars)


@register_model
class DFNet(PoseRegressor):
    """DFNet's pose regressor (Chen et al. 2022): VGG-16 features -> global average pool ->
    Linear(512, 12) = [R | t] row-major.  Loss: MSE over the 12 values.  Inference projects R
    to the nearest rotation by SVD.  In training, :meth:`decode` uses the same projection with
    a stable backward, so the inter-frame loss sees rigid poses."""

    name = "dfnet"
    default_backbone = "vgg16"
    raw_dim = 12

    def __init__(self, config: ModelConfig, log: Callable[[str], None] | None = None):
        if config.rotation not in (None, "svd") or config.loss_weighting != "fixed":
            raise WsclocError(f"dfnet regresses [R | t] with its own MSE loss; rotation {config.rotation!r} and loss "
                              f"weighting {config.loss_weighting!r} are PoseNet's options")
        super().__init__(config, log)

    def decode(self, raw):
        M = raw.view(-1, 3, 4)
        return special_procrustes(M[:, :, :3]), M[:, :, 3]

    def decode_for_inference(self, raw):
        M = raw.view(-1, 3, 4)
        return M[:, :, :3], M[:, :, 3]

    def pose_loss(self, raw, R_gt, t_gt_norm, positioned=None):
        if positioned is not None:  # a rotation-only label: the regressed translation is its own target
            t_gt_norm = torch.where(positioned[:, None], t_gt_norm.to(raw), raw.view(-1, 3, 4)[:, :, 3].detach())
        return dfnet_loss(raw, R_gt, t_gt_norm)


# -- saving and loading ---------------------------------------------------------------------


def save_model(directory: str | Path, model: PoseRegressor, extra: dict | None = None, stem: str = "model") -> None:
    """Write ``stem.safetensors`` (weights and buffers) and ``stem.json`` (config + extra),
    each atomically.  The JSON is written last: its presence marks a complete model."""

    directory = Path(directory)
    sd = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    atomic_write_bytes(directory / f"{stem}.safetensors", save(sd))
    meta = {"model": model.config.to_dict(), **(extra or {})}
    atomic_write_json(directory / f"{stem}.json", meta)


def load_model(directory: str | Path, device: str | torch.device = "cpu", stem: str = "model") -> tuple[PoseRegressor, dict]:
    """Rebuild a regressor saved by :func:`save_model`; returns (model in eval mode, metadata)."""

    directory = Path(directory)
    meta_path, weights_path = directory / f"{stem}.json", directory / f"{stem}.safetensors"
    if not meta_path.is_file() or not weights_path.is_file():
        raise WsclocError(f"{directory}: no trained pose model ({meta_path.name} / {weights_path.name}); run `wscloc pose RUN`")
    meta = read_json(meta_path)
    if not isinstance(meta, dict) or "model" not in meta:
        raise WsclocError(f"{meta_path}: not a wscloc pose model description (no 'model' entry)")
    saved = ModelConfig.from_dict(meta["model"])
    # models saved before the norm was resolved at build time: group from scratch, batch with a file
    norm = saved.norm or ("batch" if saved.pretrained not in (None, PRETRAINED_NONE) else "group")
    # the saved weights replace any initialisation; model.json's record of it is kept
    model = build_model(replace(saved, norm=norm, pretrained=PRETRAINED_NONE))
    model.config = replace(model.config, pretrained=saved.pretrained, weights=saved.weights)
    try:
        sd = load_file(str(weights_path))
        model.load_state_dict(sd, strict=True)
    except Exception as e:
        raise WsclocError(f"{weights_path}: cannot load weights into {saved.name} ({e})") from None
    return model.to(device).eval(), meta

