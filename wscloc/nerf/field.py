"""Radiance-field backends behind one interface.

The renderer (``wscloc.nerf.render``), the trainer and the rendering API talk to a field only
through :class:`RadianceField`.  Two backends implement it:

* :class:`MLPField` (here): the paper-faithful WFT-NeRF field (DFNet NeRF-H scale MLPs with a
  coarse-to-fine positional encoding), section III-A of the paper;
* :class:`~wscloc.nerf.grid_field.GridField`: a fast feature-grid backend with the same inputs
  and outputs.

Structure (paper section III-A):

* **base network** -- evaluated on the *coarse* samples of a ray.  It gives a density and a
  colour (``coarse``); its density alone (``density``) is the cheap query used for
  hierarchical sampling and for depth renders (the inter-frame loss of stage 4 needs only
  this).
* **middle MLPs** -- evaluated on the *fine* samples: the static density and the static colour;
  the colour branch sees the view direction, the appearance code and the time encoding.
* **top MLPs** -- evaluated on the fine samples: transient density, transient colour and the
  NeRF-W uncertainty beta, from the transient code.

Interface contract (every backend)
----------------------------------
All per-sample tensors are flat: N samples (N = rays x samples-per-ray, or any subset of them
when a backend skips empty space), float32 on the field's device.  The conditioning codes are
per *ray* in the renderer and expanded to per *sample* before the call, so every input has N
rows:

===================  ===========  ==============================================================
input                shape        meaning / range
===================  ===========  ==============================================================
``x``                (N, 3)       sample positions in *normalised scene coordinates*
                                  (``wscloc.nerf.sampling.SceneNormalization``): the cameras and
                                  the SfM points lie inside the cube [-1, 1]^3; samples outside it
                                  do occur (rays run past the scene) and must give finite outputs
                                  (a bounded backend returns zero density there).
``dirs``             (N, 3)       unit view directions (world axes, pointing from the camera into
                                  the scene).
``appearance``       (N, A)       appearance code, ``A = spec.appearance_dim`` (0 allowed).
``transient``        (N, T)       transient code, ``T = spec.transient_dim`` (0 allowed).
``time_code``        (N, E)       encoded time (``wscloc.nerf.encodings.TimeEncoding``),
                                  ``E = spec.time_dim`` (0 when time encoding is switched off).
``progress``         float|None   training progress in [0, 1] (step / total steps) for the
                                  coarse-to-fine schedule.  ``None`` (or >= the schedule's end)
                                  means full bandwidth: used at inference and by ablations
                                  without coarse-to-fine.  What it controls depends on the
                                  backend: MLPField weights positional-encoding frequency band j
                                  by w_j = (1 - cos(pi * clamp(alpha - j, 0, 1))) / 2 with
                                  alpha = L * (progress - start) / (end - start) clamped to
                                  [0, L] (BARF; start, end = ``c2f_range``, default 0.1, 0.5);
                                  a grid backend applies the same weights to its resolution
                                  levels (level j of L).  The raw input is always passed.
===================  ===========  ==============================================================

Outputs (:class:`FieldOutput` / :class:`CoarseOutput`):

=====================  =======  ================================================================
output                 shape    range
=====================  =======  ================================================================
``sigma``              (N,)     static density >= 0 (per unit length in normalised coordinates)
``rgb``                (N, 3)   static colour in [0, 1]
``transient_sigma``    (N,)     transient density >= 0, or ``None`` (no transient head)
``transient_rgb``      (N, 3)   transient colour in [0, 1], or ``None``
``transient_beta``     (N,)     raw uncertainty >= 0, or ``None``; the renderer adds
                                ``beta_min`` *after* compositing (NeRF-W), so a backend returns
                                softplus output without the minimum.
``coarse.sigma``       (N,)     base-network density >= 0
``coarse.rgb``         (N, 3)   base-network colour in [0, 1], or ``None`` if the backend's
                                coarse density shares its parameters with the static density
                                (then the renderer skips the coarse colour loss).
=====================  =======  ================================================================

Densities are non-negative (softplus or exp / ReLU in the backend) and must be finite for
finite inputs.  A backend must be differentiable with respect to ``x`` and ``dirs`` (that is
how gradients reach the camera poses).
"""

from __future__ import annotations

import abc
import importlib
from dataclasses import asdict, dataclass
from typing import Optional

import torch
from torch import nn

from ..errors import WsclocError
from .encodings import PositionalEncoding, c2f_alpha


@dataclass
class FieldSpec:
    """What a backend is built for: the sizes of the conditioning codes and the switches that
    change which outputs exist.  Saved in the run's config.json."""

    appearance_dim: int = 50  # DFNet NeRF-H: 10 bins x 5
    transient_dim: int = 20  # DFNet NeRF-H: 10 bins x 2
    time_dim: int = 16  # TimeEncoding.dim; 0 = no time encoding (ablation)
    transient: bool = True  # False = no transient head (ablation)
    coarse_to_fine: bool = True  # False = full bandwidth from the first step (ablation)
    c2f_range: tuple[float, float] = (0.1, 0.5)  # progress at which annealing starts / ends

    def to_dict(self) -> dict:
        d = asdict(self)
        d["c2f_range"] = list(self.c2f_range)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "FieldSpec":
        d = dict(d)
        if "c2f_range" in d:
            d["c2f_range"] = tuple(float(v) for v in d["c2f_range"])
        return cls(**d)


@dataclass
class CoarseOutput:
    sigma: torch.Tensor  # (N,)
    rgb: Optional[torch.Tensor] = None  # (N, 3) or None


@dataclass
class FieldOutput:
    sigma: torch.Tensor  # (N,) static density
    rgb: torch.Tensor  # (N, 3) static colour
    transient_sigma: Optional[torch.Tensor] = None  # (N,)
    transient_rgb: Optional[torch.Tensor] = None  # (N, 3)
    transient_beta: Optional[torch.Tensor] = None  # (N,) without beta_min


class RadianceField(nn.Module, abc.ABC):
    """Abstract WFT-NeRF field.  See the module docstring for the exact contract.

    Subclasses pass their :class:`FieldSpec` and options to ``__init__`` (or set ``self.spec``
    after it), set ``backend_name`` (the string saved in config.json and used by
    :func:`build_field`) and implement the three methods below.
    """

    backend_name: str = "abstract"
    spec: FieldSpec

    def __init__(self, spec: FieldSpec | None = None, cfg=None):
        super().__init__()
        self.spec = spec or FieldSpec()
        self.cfg = cfg  # the backend's constructor options (its own dataclass)

    def c2f_progress(self, progress: float | None) -> float | None:
        """The progress a backend should anneal with: ``None`` (full bandwidth) when the
        coarse-to-fine switch is off."""
        if progress is None or not self.spec.coarse_to_fine:
            return None
        return float(progress)

    def c2f_alpha(self, progress: float | None, num_levels: int) -> float | None:
        """The coarse-to-fine annealing parameter in [0, num_levels] of an encoding with
        ``num_levels`` bands or levels at training progress ``progress`` (None: full bandwidth)."""
        return c2f_alpha(self.c2f_progress(progress), num_levels, *self.spec.c2f_range)

    @abc.abstractmethod
    def density(self, x: torch.Tensor, progress: float | None = None) -> torch.Tensor:
        """Base-network density only, (N, 3) -> (N,) >= 0.  The cheapest query: used for
        hierarchical sampling, occupancy grids and depth renders."""

    @abc.abstractmethod
    def coarse(
        self,
        x: torch.Tensor,
        dirs: torch.Tensor,
        appearance: torch.Tensor,
        time_code: torch.Tensor,
        progress: float | None = None,
    ) -> CoarseOutput:
        """Base network on coarse samples: density (N,) and colour (N, 3) or None."""

    @abc.abstractmethod
    def forward(
        self,
        x: torch.Tensor,
        dirs: torch.Tensor,
        appearance: torch.Tensor,
        transient: torch.Tensor,
        time_code: torch.Tensor,
        progress: float | None = None,
        with_transient: bool = True,
    ) -> FieldOutput:
        """Middle + top networks on fine samples.  ``with_transient=False`` skips the transient
        head (renders of the static scene, and the no-transient ablation): the transient
        outputs are then ``None``."""

    def config(self) -> dict:
        """JSON-able constructor arguments, enough for :func:`build_field` to rebuild it."""
        raise NotImplementedError


# -- the paper-faithful MLP backend ------------------------------------------------------------


@dataclass
class MLPFieldConfig:
    depth: int = 8  # layers of the base trunk (DFNet NeRF-H: 8)
    width: int = 128  # (DFNet NeRF-H: 128)
    skip: int = 4  # re-inject the encoded input after this layer
    xyz_freqs: int = 10
    dir_freqs: int = 4
    middle_depth: int = 1  # layers of the static (middle) density/feature MLP
    colour_width: int = 64  # width of the colour branches (NeRF: width // 2)
    transient_depth: int = 4  # layers of the transient (top) MLP (NeRF-W: 4)
    shared_trunk: bool = False  # True: coarse and fine share the trunk (one network)
    view_dependent: bool = True  # False: colour ignores the view direction (Lambertian)

    def to_dict(self) -> dict:
        return asdict(self)


def _mlp(in_dim: int, width: int, depth: int, out_dim: int | None = None) -> nn.Sequential:
    layers: list[nn.Module] = []
    d = in_dim
    for _ in range(depth):
        layers += [nn.Linear(d, width), nn.ReLU(inplace=True)]
        d = width
    if out_dim is not None:
        layers.append(nn.Linear(d, out_dim))
    return nn.Sequential(*layers)


class _Trunk(nn.Module):
    """NeRF trunk: ``depth`` ReLU layers on the encoded position, skip connection after layer
    ``skip``; returns the last hidden state (N, width)."""

    def __init__(self, in_dim: int, width: int, depth: int, skip: int):
        super().__init__()
        self.skip = skip
        layers = []
        for i in range(depth):
            d = in_dim if i == 0 else width
            if 0 < skip < depth and i == skip:
                d = width + in_dim
            layers.append(nn.Linear(d, width))
        self.layers = nn.ModuleList(layers)

    def forward(self, h_in: torch.Tensor) -> torch.Tensor:
        h = h_in
        for i, layer in enumerate(self.layers):
            if 0 < self.skip < len(self.layers) and i == self.skip:
                h = torch.cat([h, h_in], -1)
            h = torch.relu(layer(h))
        return h


class MLPField(RadianceField):
    """The WFT-NeRF field as MLPs (DFNet NeRF-H / NeRF-W layout).

    * base network (coarse): trunk(PE(x)) -> density (softplus) and, with the direction
      encoding, appearance code and time code, a colour.  The base network has its own trunk
      (NeRF's separate coarse model) unless ``shared_trunk`` is set.
    * middle (fine, static): trunk(PE(x)) -> hidden; ``middle_depth`` layers -> static density
      and a feature; colour branch on [feature, PE(dir), appearance, time_code].
    * top (fine, transient): ``transient_depth`` layers on [hidden, transient code] ->
      transient density (softplus), colour (sigmoid) and beta (softplus).
    """

    backend_name = "mlp"

    def __init__(self, spec: FieldSpec | None = None, cfg: MLPFieldConfig | None = None):
        super().__init__(spec, cfg or MLPFieldConfig())
        c, s = self.cfg, self.spec
        self.pe_xyz = PositionalEncoding(3, c.xyz_freqs)
        self.pe_dir = PositionalEncoding(3, c.dir_freqs)
        xin, din = self.pe_xyz.out_dim, self.pe_dir.out_dim
        cond = s.appearance_dim + s.time_dim
        # base network (coarse samples)
        self.base_trunk = _Trunk(xin, c.width, c.depth, c.skip)
        self.base_sigma = nn.Linear(c.width, 1)
        self.base_feature = nn.Linear(c.width, c.width)
        self.base_rgb = _mlp(c.width + din + cond, c.colour_width, 1, 3)
        # fine trunk (unless shared), middle (static) MLPs
        self.fine_trunk = None if c.shared_trunk else _Trunk(xin, c.width, c.depth, c.skip)
        self.middle = _mlp(c.width, c.width, c.middle_depth)
        self.static_sigma = nn.Linear(c.width, 1)
        self.static_feature = nn.Linear(c.width, c.width)
        self.static_rgb = _mlp(c.width + din + cond, c.colour_width, 1, 3)
        # top (transient) MLPs
        if s.transient:
            self.transient_mlp = _mlp(c.width + s.transient_dim, c.colour_width, c.transient_depth)
            self.transient_head = nn.Linear(c.colour_width, 5)  # sigma, rgb(3), beta
        else:
            self.transient_mlp = None
            self.transient_head = None
        # Density bias: start slightly transparent so early gradients are not saturated.
        for lin in (self.base_sigma, self.static_sigma):
            nn.init.constant_(lin.bias, -1.0)

    # -- helpers --
    def _encode_x(self, x: torch.Tensor, progress: float | None) -> torch.Tensor:
        return self.pe_xyz(x, self.c2f_alpha(progress, self.pe_xyz.num_freqs))

    def _encode_dir(self, d: torch.Tensor, progress: float | None) -> torch.Tensor:
        if not self.cfg.view_dependent:
            d = torch.zeros_like(d)
        return self.pe_dir(d, self.c2f_alpha(progress, self.pe_dir.num_freqs))

    # -- interface --
    def density(self, x, progress=None):
        h = self.base_trunk(self._encode_x(x, progress))
        return nn.functional.softplus(self.base_sigma(h)[..., 0])

    def coarse(self, x, dirs, appearance, time_code, progress=None):
        h = self.base_trunk(self._encode_x(x, progress))
        sigma = nn.functional.softplus(self.base_sigma(h)[..., 0])
        feat = self.base_feature(h)
        rgb = torch.sigmoid(self.base_rgb(torch.cat([feat, self._encode_dir(dirs, progress), appearance, time_code], -1)))
        return CoarseOutput(sigma=sigma, rgb=rgb)

    def forward(self, x, dirs, appearance, transient, time_code, progress=None, with_transient=True):
        trunk = self.fine_trunk if self.fine_trunk is not None else self.base_trunk
        h = trunk(self._encode_x(x, progress))
        m = self.middle(h)
        sigma = nn.functional.softplus(self.static_sigma(m)[..., 0])
        feat = self.static_feature(m)
        rgb = torch.sigmoid(self.static_rgb(torch.cat([feat, self._encode_dir(dirs, progress), appearance, time_code], -1)))
        out = FieldOutput(sigma=sigma, rgb=rgb)
        if with_transient and self.transient_mlp is not None:
            t = self.transient_head(self.transient_mlp(torch.cat([h, transient], -1)))
            out.transient_sigma = nn.functional.softplus(t[..., 0])
            out.transient_rgb = torch.sigmoid(t[..., 1:4])
            out.transient_beta = nn.functional.softplus(t[..., 4])
        return out

    def config(self) -> dict:
        return {"backend": self.backend_name, "spec": self.spec.to_dict(), "mlp": self.cfg.to_dict()}


# -- registry ----------------------------------------------------------------------------------

_BACKENDS: dict[str, callable] = {}


def register_backend(name: str, factory) -> None:
    """Register ``factory(spec: FieldSpec, options: dict) -> RadianceField`` under ``name`` (the
    fast grid backend registers itself here)."""
    _BACKENDS[name] = factory


def _mlp_factory(spec: FieldSpec, options: dict) -> MLPField:
    return MLPField(spec, MLPFieldConfig(**options))


register_backend("mlp", _mlp_factory)


def available_backends() -> list[str]:
    _import_optional_backends()
    return sorted(_BACKENDS)


def _import_optional_backends() -> None:
    # The grid backend lives in its own module (it imports this one) and registers itself on
    # import, so it is imported by name here rather than at the top.
    for mod in ("wscloc.nerf.grid_field",):
        try:
            importlib.import_module(mod)
        except ModuleNotFoundError as e:
            if e.name != mod:
                raise


def build_field(backend: str, spec: FieldSpec, options: dict | None = None) -> RadianceField:
    """Build a field by backend name (``"mlp"`` or a registered one)."""
    if backend not in _BACKENDS:
        _import_optional_backends()
    if backend not in _BACKENDS:
        raise WsclocError(f"unknown field backend {backend!r}; available: {', '.join(available_backends())}")
    return _BACKENDS[backend](spec, dict(options or {}))
