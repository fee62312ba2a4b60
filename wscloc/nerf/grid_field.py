"""The fast WFT-NeRF field: multi-resolution feature grids with tiny MLPs.

Same interface as the paper-faithful :class:`wscloc.nerf.field.MLPField` (see the contract in
``wscloc.nerf.field``): the same inputs (normalised positions, view directions, appearance
code, transient code, time code, training progress) and the same outputs (static density and
colour, transient density / colour / uncertainty), so every stage, switch and ablation works
with either backend.  Registered as backend ``"grid"``.

Encoding (all in pure PyTorch, ``F.grid_sample``; runs on CPU and CUDA)
------------------------------------------------------------------------
Two kinds of levels, ordered from coarse to fine:

* **dense levels** -- a 3-D grid of ``C`` features at resolution ``R`` per axis over the cube
  [-1, 1]^3, trilinearly interpolated.  Rotation-agnostic; the coarse levels carry the
  layout of the scene.  On CPU the 3-D grid is read as a 2-D *atlas* (its R z-slices stacked
  along the image rows): one trilinear lookup is two bilinear lookups in adjacent slices
  plus a linear blend in z.  PyTorch's 2-D ``grid_sample`` is vectorised on CPU and its 3-D
  version is not, so this is faster there (``benchmarks/nerf_speed.py``); on
  CUDA the native 3-D lookup is used.  The two give the same values (a test checks it).
* **plane levels** -- three axis-aligned 2-D feature planes (xy, xz, yz) at a higher
  resolution; the level's feature is the Hadamard product f_xy * f_xz * f_yz minus 1 (planes
  start at 1, so a level starts at 0 and the product lets two planes gate which surface the
  third one describes -- a factorised, K-planes-like encoding).  Memory grows as R^2 instead
  of R^3, so planes give the fine detail.  (Their efficiency depends on the scene having
  roughly axis-aligned structure in the label frame; dense levels do not.)

Coarse-to-fine (BARF on grid levels).  With L levels of which the first ``base_levels`` are
always on (the counterpart of BARF's raw input, so the field sees the scene from the first
step), level ``base_levels + j`` is weighted by w_j = (1 - cos(pi clamp(alpha - j, 0, 1))) / 2
with alpha = L' (progress - start) / (end - start) clamped to [0, L'], L' = L - base_levels,
(start, end) = ``spec.c2f_range`` -- the same weights ``MLPField`` puts on its frequency
bands (``wscloc.nerf.encodings.coarse_to_fine_weights``).  A weight multiplies the level's
features, so its gradient (to the grid and to the sample position, hence to the poses) is
scaled by w_j too: pose gradients come from the smooth coarse levels first.  The view
direction's positional encoding is annealed the same way as in ``MLPField``.

Networks (the paper's base / middle / top split on one shared encoding).
* geometry MLP on [x, grid features] -> static density (truncated exp) and a
  ``geo_features``-d feature.  The base network *is* this density (``coarse()`` returns no
  colour, so the renderer skips the coarse colour loss): with an occupancy grid there is no
  separate coarse pass at all (``wscloc.nerf.occupancy``).
* colour MLP on [feature, PE(dir), appearance code, time code] -> static colour (sigmoid).
* transient MLP on [feature, transient code] -> transient density (softplus), colour
  (sigmoid) and raw uncertainty beta (softplus), NeRF-W.

Learning rates.  The trainer uses one Adam learning rate for the whole field (``lr_field``,
1e-3 in its presets, the paper's MLP rate), but tiny MLPs on feature grids want about 1e-2
and the grids about 1e-1 (measured on the room scene, benchmarks/nerf_speed.py).  So the
grids are stored as ``raw / grid_lr_scale`` and read as ``raw * grid_lr_scale``, and the MLP
weights likewise with ``mlp_lr_scale``: Adam's step is invariant to the gradient's scale, so a
parameter read with scale s moves s times faster -- with no change to the trainer.  The
defaults (100, 10) assume the trainer's lr_field = 1e-3.

The occupancy grid (``wscloc.nerf.occupancy.OccupancyGrid``) is a submodule (``occupancy``) so
its state is saved and restored with the field's state dict.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import torch
import torch.nn.functional as F
from torch import nn

from ..errors import WsclocError
from .encodings import PositionalEncoding, c2f_alpha, coarse_to_fine_weights
from .field import CoarseOutput, FieldOutput, FieldSpec, RadianceField, register_backend
from .occupancy import OccupancyConfig, OccupancyGrid


@dataclass
class GridFieldConfig:
    """Constructor options of :class:`GridField` (``field_options`` in the NeRF config)."""

    dense_resolutions: tuple[int, ...] = (16, 32, 64)  # per-axis resolutions of the 3-D levels
    dense_features: int = 4  # features per dense level
    plane_resolutions: tuple[int, ...] = (128, 256)  # resolutions of the tri-plane levels
    plane_features: int = 4  # features per plane level
    base_levels: int = 1  # coarsest levels that coarse-to-fine never switches off
    hidden: int = 64  # width of every MLP
    geo_features: int = 15  # feature passed from the geometry MLP to the colour / transient MLPs
    colour_depth: int = 2  # hidden layers of the colour MLP
    transient_depth: int = 1  # hidden layers of the transient MLP
    dir_freqs: int = 4  # positional-encoding frequencies of the view direction
    grid_lr_scale: float = 100.0  # grids learn this many times faster than the trainer's lr_field
    mlp_lr_scale: float = 10.0  # MLP weights learn this many times faster than lr_field
    dense_init_std: float = 0.01
    plane_init_std: float = 0.01
    density_bias: float = -1.0  # initial log-density (exp(-1) = 0.37 per normalised unit)
    bounded: bool = True  # zero density outside [-1, 1]^3 (the contract's "bounded backend")
    interpolation: str = "auto"  # auto | atlas | native: how dense levels are read (see module doc)
    mlp_dtype: str = "float32"  # float32 | bfloat16 (autocast of the MLPs only; grids stay fp32)
    compile_mlps: bool = False  # torch.compile the MLPs (dynamic shapes); see benchmarks/nerf_speed.py
    occupancy_resolution: int = 64  # 0 = no occupancy grid
    occupancy_options: dict | None = None  # OccupancyConfig fields (see wscloc.nerf.occupancy)
    # regularization() = sparsity_weight * sparsity + tv_weight * total variation (the trainer
    # multiplies it by its regularization_weight; 0 there = off)
    sparsity_weight: float = 1.0
    sparsity_points: int = 4096  # random points of the cube per call
    tv_weight: float = 0.0

    def __post_init__(self) -> None:
        self.dense_resolutions = tuple(int(r) for r in self.dense_resolutions)
        self.plane_resolutions = tuple(int(r) for r in self.plane_resolutions)
        if not self.dense_resolutions and not self.plane_resolutions:
            raise WsclocError("grid field: give at least one dense or plane resolution")
        for r in self.dense_resolutions + self.plane_resolutions:
            if r < 2:
                raise WsclocError(f"grid field: resolutions must be >= 2, got {r}")
        if self.interpolation not in ("auto", "atlas", "native"):
            raise WsclocError(f"grid field: interpolation must be auto, atlas or native, got {self.interpolation!r}")
        if self.sparsity_weight < 0 or self.tv_weight < 0 or self.sparsity_points < 0:
            raise WsclocError("grid field: sparsity_weight, tv_weight and sparsity_points must be >= 0")
        if self.grid_lr_scale <= 0 or self.mlp_lr_scale <= 0:
            raise WsclocError("grid field: grid_lr_scale and mlp_lr_scale must be positive")
        if self.mlp_dtype not in ("float32", "bfloat16"):
            raise WsclocError(f"grid field: mlp_dtype must be float32 or bfloat16, got {self.mlp_dtype!r}")
        n_levels = len(self.dense_resolutions) + len(self.plane_resolutions)
        if not 0 <= self.base_levels <= n_levels:
            raise WsclocError(f"grid field: base_levels must be in [0, {n_levels}], got {self.base_levels}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["dense_resolutions"] = list(self.dense_resolutions)
        d["plane_resolutions"] = list(self.plane_resolutions)
        return d

    @classmethod
    def from_options(cls, options: dict) -> "GridFieldConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise WsclocError(f"grid field: unknown option(s) {', '.join(unknown)} (the grid backend takes "
                              f"{', '.join(sorted(known))}); MLP options such as depth / width do not apply")
        return cls(**options)


class ScaledLinear(nn.Linear):
    """nn.Linear whose parameters are stored divided by ``scale`` and read multiplied by it
    (the same function and initialisation; ``scale`` times the effective learning rate under
    Adam).  ``effective_weight`` / ``effective_bias`` are what the layer applies."""

    def __init__(self, in_features: int, out_features: int, scale: float = 1.0):
        super().__init__(in_features, out_features)
        self.scale = float(scale)
        with torch.no_grad():
            self.weight.div_(self.scale)
            self.bias.div_(self.scale)

    @property
    def effective_weight(self) -> torch.Tensor:
        return self.weight * self.scale

    @property
    def effective_bias(self) -> torch.Tensor:
        return self.bias * self.scale

    def set_bias(self, index: int, value: float) -> None:
        with torch.no_grad():
            self.bias[index] = value / self.scale

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.linear(x, self.effective_weight, self.effective_bias)


def _mlp(in_dim: int, width: int, depth: int, out_dim: int, scale: float) -> nn.Sequential:
    layers: list[nn.Module] = []
    d = in_dim
    for _ in range(depth):
        layers += [ScaledLinear(d, width, scale), nn.ReLU(inplace=True)]
        d = width
    layers.append(ScaledLinear(d, out_dim, scale))
    return nn.Sequential(*layers)


def dense_lookup(grid: torch.Tensor, x: torch.Tensor, atlas: bool) -> torch.Tensor:
    """Trilinear interpolation of a dense grid (C, R, R, R) (axes z, y, x, as ``grid_sample``)
    at points x (N, 3) in [-1, 1]^3 (clamped to the cube; cell corners at -1 and 1, i.e.
    ``align_corners=True``).  Returns (C, N).  Differentiable in ``grid`` and ``x``.

    ``atlas``: read the grid as a 2-D image of its z-slices stacked along the rows (C, R*R, R)
    and blend two bilinear lookups in z (same values; faster on CPU)."""
    xc = x.clamp(-1.0, 1.0)
    if not atlas:
        return _dense_native(grid, xc)
    return _dense_atlas(grid, *((xc.t() + 1.0) * 0.5).unbind(0), xc[:, 0])


def _dense_native(grid: torch.Tensor, xc: torch.Tensor) -> torch.Tensor:
    c, n = grid.shape[0], xc.shape[0]
    out = F.grid_sample(grid.unsqueeze(0), xc.view(1, 1, 1, n, 3), mode="bilinear", padding_mode="border",
                        align_corners=True)
    return out.view(c, n)


def _dense_atlas(grid: torch.Tensor, ux: torch.Tensor, uy: torch.Tensor, uz: torch.Tensor,
                 gx: torch.Tensor) -> torch.Tensor:
    """Atlas lookup from the clamped coordinates mapped to [0, 1] (ux, uy, uz (N,)) and x in
    [-1, 1] (gx (N,), the atlas column coordinate)."""
    c, r = grid.shape[0], grid.shape[-1]
    n = gx.shape[0]
    vz = uz * (r - 1)  # continuous slice coordinate in [0, R-1]
    z0 = vz.detach().floor().clamp(0, r - 2)
    fz = vz - z0  # in [0, 1]; carries the z gradient
    rows0 = z0 * r + uy * (r - 1)  # row of slice z0 (the y gradient flows through uy)
    h = r * r
    gy = torch.stack([rows0, rows0 + r]) * (2.0 / (h - 1)) - 1.0  # (2, N)
    coords = torch.stack([gx.expand(2, n), gy], -1).view(1, 2, n, 2)
    s = F.grid_sample(grid.view(1, c, h, r), coords, mode="bilinear", padding_mode="border", align_corners=True)
    s0, s1 = s.view(c, 2, n).unbind(1)
    return s0 + (s1 - s0) * fz


_PLANE_AXES = ((0, 1), (0, 2), (1, 2))  # (W axis, H axis) of the xy, xz and yz planes


def plane_coords(xc: torch.Tensor) -> torch.Tensor:
    """grid_sample coordinates (3, 1, N, 2) of the xy, xz and yz planes for clamped x (N, 3)."""
    X, Y, Z = xc.t().unbind(0)
    return torch.stack([torch.stack([X, Y], -1), torch.stack([X, Z], -1), torch.stack([Y, Z], -1)]).unsqueeze(1)


def plane_lookup(planes: torch.Tensor, x: torch.Tensor, coords: torch.Tensor | None = None) -> torch.Tensor:
    """Bilinear lookups in three planes (3, C, R, R) -- xy, xz, yz, each indexed (H, W) =
    (second axis, first axis) -- at x (N, 3) (clamped to the cube), or at precomputed
    ``coords`` from :func:`plane_coords`.  Returns the per-plane features (3, C, N)."""
    if coords is None:
        coords = plane_coords(x.clamp(-1.0, 1.0))
    out = F.grid_sample(planes, coords, mode="bilinear", padding_mode="border", align_corners=True)
    return out.view(3, planes.shape[1], coords.shape[2])


class GridEncoding(nn.Module):
    """Multi-resolution dense + tri-plane features with coarse-to-fine level weights.

    x (N, 3) -> (N, out_dim).  Levels are ordered coarse to fine (dense levels first, then
    plane levels, each by resolution)."""

    def __init__(self, cfg: GridFieldConfig):
        super().__init__()
        self.cfg = cfg
        s = float(cfg.grid_lr_scale)
        self.scale = s
        self.dense = nn.ParameterList()
        for r in sorted(cfg.dense_resolutions):
            g = torch.randn(cfg.dense_features, r, r, r) * (cfg.dense_init_std / s)
            self.dense.append(nn.Parameter(g))
        self.planes = nn.ParameterList()
        for r in sorted(cfg.plane_resolutions):
            p = (1.0 + torch.randn(3, cfg.plane_features, r, r) * cfg.plane_init_std) / s
            self.planes.append(nn.Parameter(p))
        self.level_dims = [cfg.dense_features] * len(self.dense) + [cfg.plane_features] * len(self.planes)
        self.num_levels = len(self.level_dims)
        self.resolutions = sorted(cfg.dense_resolutions) + sorted(cfg.plane_resolutions)

    @property
    def out_dim(self) -> int:
        return sum(self.level_dims)

    def level_weights(self, progress: float | None, c2f_range: tuple[float, float]) -> torch.Tensor:
        """(L,) BARF weights of the levels at training progress ``progress`` (None = all 1)."""
        base = self.cfg.base_levels
        annealed = self.num_levels - base
        if progress is None or annealed == 0:
            return torch.ones(self.num_levels)
        alpha = c2f_alpha(progress, annealed, *c2f_range)
        return torch.cat([torch.ones(base), coarse_to_fine_weights(alpha, annealed)])

    def use_atlas(self, device: torch.device) -> bool:
        mode = self.cfg.interpolation
        return device.type == "cpu" if mode == "auto" else mode == "atlas"

    def forward(self, x: torch.Tensor, weights: torch.Tensor | None = None) -> torch.Tensor:
        """x (N, 3); weights (L,) level weights (None = all 1).  Levels with weight 0 are not
        evaluated (their features are exact zeros)."""
        n = x.shape[0]
        atlas = self.use_atlas(x.device)
        w = [1.0] * self.num_levels if weights is None else [float(v) for v in weights]
        xc = x.clamp(-1.0, 1.0)  # once for all levels (the coordinate work is shared too)
        u01 = ((xc.t() + 1.0) * 0.5).unbind(0) if atlas and len(self.dense) else None
        feats = []
        for i, g in enumerate(self.dense):
            if w[i] == 0.0:
                feats.append(x.new_zeros(g.shape[0], n))
                continue
            f = _dense_atlas(g, *u01, xc[:, 0]) if atlas else _dense_native(g, xc)
            feats.append(f * (self.scale * w[i]))
        k = len(self.dense)
        pc = plane_coords(xc) if any(w[k:]) else None
        for j, p in enumerate(self.planes):
            if w[k + j] == 0.0:
                feats.append(x.new_zeros(p.shape[1], n))
                continue
            p0, p1, p2 = plane_lookup(p, xc, pc).unbind(0)  # (C, N) each
            f = p0 * p1 * p2 * self.scale ** 3 - 1.0
            feats.append(f if w[k + j] == 1.0 else f * w[k + j])
        return torch.cat(feats, 0).t()

    def tv_loss(self) -> torch.Tensor:
        """Mean squared difference of neighbouring grid values (in read-out units), summed
        over levels: a total-variation smoothness prior the trainer may add."""
        total = 0.0
        for g in self.dense:
            v = g * self.scale
            total = total + sum(((v.diff(dim=d)) ** 2).mean() for d in (1, 2, 3))
        for p in self.planes:
            v = p * self.scale
            total = total + sum(((v.diff(dim=d)) ** 2).mean() for d in (2, 3))
        return total


def _first_layer(lin: ScaledLinear, per_sample: torch.Tensor, conditioning: list[torch.Tensor],
                 ray_index: torch.Tensor | int | None) -> torch.Tensor:
    """``lin`` applied to [per_sample, *conditioning].  Without ``ray_index`` every input is
    per sample (N, .); with it the conditioning is per ray (R, .) and its part of the layer
    is computed once per ray, then gathered: W [f, c] + b = W_f f + (W_c c + b).  An int
    ``ray_index`` S: the samples are S per ray, ray by ray (N = R S), so a broadcast does."""
    if ray_index is None:
        return lin(torch.cat([per_sample] + conditioning, -1))
    g = per_sample.shape[1]
    w = lin.effective_weight
    per_ray = F.linear(torch.cat(conditioning, -1), w[:, g:], lin.effective_bias)  # (R, H)
    if isinstance(ray_index, int):
        out = F.linear(per_sample, w[:, :g]).view(per_ray.shape[0], ray_index, -1)
        return out.add_(per_ray[:, None]).view(per_sample.shape[0], -1)
    return F.linear(per_sample, w[:, :g]) + per_ray.index_select(0, ray_index)


def _trunc_exp(x: torch.Tensor) -> torch.Tensor:
    # exp keeps surfaces sharp with small MLP outputs; the clamp bounds density (and its
    # gradient) at e^15.
    return torch.exp(x.clamp(max=15.0))


class GridField(RadianceField):
    """Multi-resolution grid WFT-NeRF field (backend ``"grid"``); see the module docstring."""

    backend_name = "grid"

    def __init__(self, spec: FieldSpec | None = None, cfg: GridFieldConfig | None = None):
        super().__init__(spec, cfg or GridFieldConfig())
        c, s = self.cfg, self.spec
        self.encoding = GridEncoding(c)
        self.pe_dir = PositionalEncoding(3, c.dir_freqs)
        ms = c.mlp_lr_scale
        self.geo = _mlp(3 + self.encoding.out_dim, c.hidden, 1, 1 + c.geo_features, ms)
        nn.init.constant_(self.geo[-1].bias, 0.0)
        self.geo[-1].set_bias(0, c.density_bias)
        self.colour = _mlp(c.geo_features + self.pe_dir.out_dim + s.appearance_dim + s.time_dim, c.hidden,
                           c.colour_depth, 3, ms)
        if s.transient:
            self.transient_mlp = _mlp(c.geo_features + s.transient_dim, c.hidden, c.transient_depth, 5, ms)
            self.transient_mlp[-1].set_bias(0, -2.0)  # transient density starts near 0 (softplus(-2) = 0.13)
        else:
            self.transient_mlp = None
        self.register_buffer("regularization_calls", torch.zeros((), dtype=torch.long))
        self._last_progress: float | None = None
        # Compiled callables are kept outside the module registry, so the state dict (and the
        # checkpoints) are the same with and without compilation.
        self.__dict__["_run_geo"] = self.geo
        # colour / transient MLPs after their first layer (which _first_layer applies)
        self.__dict__["_run_colour"] = self.colour[1:]
        self.__dict__["_run_transient"] = self.transient_mlp[1:] if self.transient_mlp is not None else None
        if c.compile_mlps:
            for key in ("_run_geo", "_run_colour", "_run_transient"):
                if self.__dict__[key] is not None:
                    self.__dict__[key] = torch.compile(self.__dict__[key], dynamic=True)
        if c.occupancy_resolution > 0:
            self.occupancy = OccupancyGrid(OccupancyConfig(resolution=c.occupancy_resolution,
                                                           **(c.occupancy_options or {})))
        else:
            self.occupancy = None

    # -- helpers --
    def _level_weights(self, progress: float | None) -> torch.Tensor:
        return self.encoding.level_weights(self.c2f_progress(progress), self.spec.c2f_range)

    def _autocast(self, x: torch.Tensor):
        on = self.cfg.mlp_dtype == "bfloat16"
        return torch.autocast(x.device.type, dtype=torch.bfloat16, enabled=on)

    def _geometry(self, x: torch.Tensor, progress: float | None):
        """(sigma (N,), feature (N, geo_features))."""
        if self.training and torch.is_grad_enabled():
            self._last_progress = progress  # for regularization()
        h = self.encoding(x, self._level_weights(progress))
        with self._autocast(x):
            out = self._run_geo(torch.cat([x, h], -1)).to(x.dtype)
        sigma = _trunc_exp(out[:, 0])
        if self.cfg.bounded:
            inside = (x.detach().abs() <= 1.0).all(-1)
            sigma = torch.where(inside, sigma, torch.zeros_like(sigma))
        return sigma, out[:, 1:]

    # -- interface --
    def density(self, x, progress=None):
        return self._geometry(x, progress)[0]

    def coarse(self, x, dirs, appearance, time_code, progress=None):
        # The base network shares the geometry MLP with the static density: no separate colour.
        return CoarseOutput(sigma=self.density(x, progress), rgb=None)

    def forward(self, x, dirs, appearance, transient, time_code, progress=None, with_transient=True,
                ray_index: torch.Tensor | int | None = None):
        """The interface's forward.  Extension (used by ``wscloc.nerf.occupancy``): with
        ``ray_index`` (N,) long, ``dirs`` / ``appearance`` / ``transient`` / ``time_code`` are
        per *ray* (R, ...) and sample n belongs to ray ``ray_index[n]``; the first layers of the
        colour and transient MLPs then apply their per-ray part once per ray (same result,
        fewer multiply-adds).  An int ``ray_index`` S: S samples per ray, ray by ray
        (``wscloc.nerf.proposal``)."""
        sigma, feat = self._geometry(x, progress)
        d = self.pe_dir(dirs, self.c2f_alpha(progress, self.pe_dir.num_freqs))
        with self._autocast(x):
            h = _first_layer(self.colour[0], feat, [d, appearance, time_code], ray_index)
            rgb = torch.sigmoid(self._run_colour(h).to(x.dtype))
        out = FieldOutput(sigma=sigma, rgb=rgb)
        if with_transient and self.transient_mlp is not None:
            with self._autocast(x):
                h = _first_layer(self.transient_mlp[0], feat, [transient], ray_index)
                t = self._run_transient(h).to(x.dtype)
            out.transient_sigma = F.softplus(t[:, 0])
            out.transient_rgb = torch.sigmoid(t[:, 1:4])
            out.transient_beta = F.softplus(t[:, 4])
        return out

    accepts_ray_index = True  # forward() takes per-ray codes with ``ray_index`` (see forward)

    def regularization(self) -> torch.Tensor:
        """The field's own prior (scalar), added by the trainer times its
        ``regularization_weight``:

        * sparsity: mean of log(1 + 2 sigma^2) (a Cauchy prior, as Plenoxels use) over
          ``sparsity_points`` uniform random points of the cube, at the coarse-to-fine progress
          of the latest training render.  Space no ray constrains -- behind walls, outside the
          room -- then stays empty, so the occupancy grid can skip it; the prior's pull falls
          as 1 / sigma, so surfaces the images need are kept.  The points come from a generator
          seeded by a call counter (a buffer), so a resumed run repeats them.
        * total variation of the grids (``tv_weight``, default off).
        """
        c = self.cfg
        dev = next(self.parameters()).device
        total = torch.zeros((), device=dev)
        if c.sparsity_weight > 0 and c.sparsity_points > 0:
            g = torch.Generator().manual_seed(7_000_003 + int(self.regularization_calls))
            x = (torch.rand(c.sparsity_points, 3, generator=g) * 2.0 - 1.0).to(dev)
            sigma = self.density(x, self._last_progress)
            total = total + c.sparsity_weight * torch.log1p(2.0 * sigma ** 2).mean()
        self.regularization_calls += 1
        if c.tv_weight > 0:
            total = total + c.tv_weight * self.encoding.tv_loss()
        return total

    def config(self) -> dict:
        return {"backend": self.backend_name, "spec": self.spec.to_dict(), "grid": self.cfg.to_dict()}

    def num_grid_parameters(self) -> int:
        return sum(p.numel() for p in self.encoding.parameters())


def _grid_factory(spec: FieldSpec, options: dict) -> GridField:
    return GridField(spec, GridFieldConfig.from_options(dict(options)))


register_backend("grid", _grid_factory)


def describe(field: GridField) -> str:
    """One line: levels, parameter counts."""
    e = field.encoding
    n_mlp = sum(p.numel() for n, p in field.named_parameters() if not n.startswith("encoding."))
    lv = ", ".join(f"{'dense' if i < len(e.dense) else 'plane'} {r}" for i, r in enumerate(e.resolutions))
    return f"grid field: {e.num_levels} levels ({lv}), {field.num_grid_parameters() / 1e6:.2f} M grid + " \
           f"{n_mlp / 1e3:.1f} k MLP parameters"


__all__ = ["GridField", "GridFieldConfig", "GridEncoding", "ScaledLinear", "dense_lookup", "plane_lookup", "describe"]

