"""Per-frame sim(3) pose corrections (paper III-A, "Explicit scale constraint").

Each training frame i has a 7-vector xi_i = (rho_i, phi_i, sigma_i) (translation part,
rotation vector, log scale), float64, and its camera is

    P_i = Exp(xi_i) @ P0_i          (``side="left"``, the paper's form; default)
    P_i = P0_i @ Exp(xi_i)          (``side="right"``, BARF-style correction in the camera frame)

where P0_i is the initial c2w in *normalised* scene coordinates (scene centre at the origin,
so the left form rotates / scales a camera about the scene centre).  Exp is Strasdat's
closed-form sim(3) exponential (``wscloc.geometry.sim3_exp``).

What the scale does.  With the left form, P_i = [[s R_d R0, s R_d t0 + t_d], [0, 1]]: the
camera centre is scaled by s about the scene centre (a one-parameter radial move that matches
scale drift of an SfM trajectory) and, through the renderer's camera-unit sampling, its depth
range and sample spacing scale by s too (``wscloc.nerf.render``).  Rays themselves depend only
on the centre and the rotation, so a frame's scale is weakly observable on its own; the
SE(3)-only ablation (``use_scale=False``) holds sigma at 0.

Gauge.  A global similarity of all cameras and the scene is unobservable.  ``gauge="mean"``
(default) removes, after every step, the part of the corrections that is a global similarity
of all cameras (:meth:`PoseCorrections.apply_gauge`), so the refined trajectory keeps the
initial one's mean pose, position and scale.  ``gauge="first"`` freezes the first frame's
correction at 0 (this fixes the global rotation and translation; the global scale is then held
by that frame's fixed scale and depth range) -- measured on our test scenes, the other frames
then drift together away from that one frame's error, so it is not the default;
``gauge="prior"`` frees every frame and adds ``prior_weight * mean ||xi||^2`` to the loss;
``gauge="none"`` frees everything (for tests).  Evaluation aligns labels to ground truth with
one Sim(3) anyway, so only the conditioning, not the reported error, depends on the gauge.

Three learning rates: the trainer puts rho, phi and sigma in separate optimiser groups.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from ..errors import WsclocError
from ..geometry.lie import sim3_exp

GAUGES = ("mean", "first", "prior", "none")


class PoseCorrections(nn.Module):
    """sim(3) corrections of F frames.  init_c2w: (F, 4, 4) rigid c2w in normalised
    coordinates (float64)."""

    def __init__(self, init_c2w: np.ndarray | torch.Tensor, use_scale: bool = True, gauge: str = "mean",
                 side: str = "left"):
        super().__init__()
        if gauge not in GAUGES:
            raise ValueError(f"gauge must be one of {GAUGES}, got {gauge!r}")
        if side not in ("left", "right"):
            raise ValueError(f"side must be 'left' or 'right', got {side!r}")
        P0 = torch.as_tensor(np.asarray(init_c2w), dtype=torch.float64)
        if P0.ndim != 3 or P0.shape[1:] != (4, 4):
            raise ValueError(f"init_c2w must be (F, 4, 4), got {tuple(P0.shape)}")
        n = P0.shape[0]
        self.use_scale, self.gauge, self.side = use_scale, gauge, side
        self.register_buffer("init_c2w", P0)
        self.rho = nn.Parameter(torch.zeros(n, 3, dtype=torch.float64))
        self.phi = nn.Parameter(torch.zeros(n, 3, dtype=torch.float64))
        self.sigma = nn.Parameter(torch.zeros(n, 1, dtype=torch.float64), requires_grad=use_scale)
        mask = torch.ones(n, 1, dtype=torch.float64)
        if gauge == "first" and n > 0:
            mask[0] = 0.0
        self.register_buffer("free", mask)

    @property
    def num_frames(self) -> int:
        return self.init_c2w.shape[0]

    def xi(self, idx: torch.Tensor | None = None) -> torch.Tensor:
        """(B, 7) corrections (rho, phi, sigma) with the gauge mask applied (frozen rows are 0
        and receive no gradient)."""
        sigma = self.sigma if self.use_scale else torch.zeros_like(self.sigma)
        xi = torch.cat([self.rho, self.phi, sigma], -1) * self.free
        return xi if idx is None else xi[idx]

    def correction(self, idx: torch.Tensor | None = None) -> torch.Tensor:
        """(B, 4, 4) Exp(xi)."""
        return sim3_exp(self.xi(idx))

    def c2w(self, idx: torch.Tensor | None = None) -> torch.Tensor:
        """(B, 4, 4) float64 sim(3) c2w in normalised coordinates (scale inside the rotation
        block)."""
        E = self.correction(idx)
        P0 = self.init_c2w if idx is None else self.init_c2w[idx]
        return E @ P0 if self.side == "left" else P0 @ E

    def scale(self, idx: torch.Tensor | None = None) -> torch.Tensor:
        """(B,) the sim(3) scale exp(sigma)."""
        return torch.exp(self.xi(idx)[..., 6])

    def rigid_c2w(self) -> np.ndarray:
        """(F, 4, 4) float64 rigid c2w in normalised coordinates: the rotation with the scale
        divided out and the camera centre, as written to the refined labels."""
        with torch.no_grad():
            P = self.c2w().detach().cpu().numpy().copy()
        s = np.cbrt(np.linalg.det(P[:, :3, :3]))
        P[:, :3, :3] /= s[:, None, None]
        return P

    def _gauge_basis(self) -> torch.Tensor:
        """(F, 7, k) first-order change of each frame's correction under a global similarity
        g of every camera (G @ P_i, g in sim(3), k = 7, or 6 without scale): the identity
        for left corrections, Ad(P0_i^-1) for right ones."""
        k = 7 if self.use_scale else 6
        if self.side == "left":
            return torch.eye(7, k, dtype=torch.float64, device=self.init_c2w.device).expand(self.num_frames, 7, k)
        P0 = self.init_c2w
        P0inv = torch.linalg.inv(P0)
        cols = []
        for j in range(k):
            g = torch.zeros(7, dtype=torch.float64, device=P0.device)
            g[j] = 1.0
            G = torch.zeros(4, 4, dtype=torch.float64, device=P0.device)
            G[:3, :3] = torch.tensor([[0.0, -g[5], g[4]], [g[5], 0.0, -g[3]], [-g[4], g[3], 0.0]],
                                     dtype=torch.float64, device=P0.device) + g[6] * torch.eye(3, dtype=torch.float64,
                                                                                               device=P0.device)
            G[:3, 3] = g[:3]
            A = P0inv @ G @ P0  # (F, 4, 4) the same algebra element in each camera's frame
            M = A[:, :3, :3]
            sig = torch.diagonal(M, dim1=-2, dim2=-1).sum(-1) / 3.0
            W = M - sig[:, None, None] * torch.eye(3, dtype=torch.float64, device=P0.device)
            phi = torch.stack([W[:, 2, 1] - W[:, 1, 2], W[:, 0, 2] - W[:, 2, 0], W[:, 1, 0] - W[:, 0, 1]], -1) / 2
            cols.append(torch.cat([A[:, :3, 3], phi, sig[:, None]], -1))
        return torch.stack(cols, -1)

    def apply_gauge(self) -> None:
        """``gauge="mean"``: remove the component of the corrections that is a global
        similarity of all cameras (least squares over the frames, first order; for left
        corrections simply their mean).  Called after each optimiser step.  The gauge of the
        joint problem is then pinned to the initial trajectory as a whole -- its mean pose,
        position and scale -- instead of to one frame, whose own error the others would
        otherwise have to follow."""
        if self.gauge != "mean" or self.num_frames < 2:
            return
        with torch.no_grad():
            if not hasattr(self, "_basis"):
                self._basis = self._gauge_basis()
            A = self._basis  # (F, 7, k)
            xi = torch.cat([self.rho, self.phi, self.sigma], -1)  # (F, 7)
            if not self.use_scale:
                xi = xi.clone()
                xi[:, 6] = 0
            lhs = torch.einsum("fik,fil->kl", A, A)
            rhs = torch.einsum("fik,fi->k", A, xi)
            g = torch.linalg.solve(lhs, rhs)
            delta = torch.einsum("fik,k->fi", A, g)
            self.rho.sub_(delta[:, :3])
            self.phi.sub_(delta[:, 3:6])
            if self.use_scale:
                self.sigma.sub_(delta[:, 6:])

    def prior(self) -> torch.Tensor:
        """mean ||xi||^2 over the free frames (the ``prior`` gauge's regulariser)."""
        return (self.xi() ** 2).sum(-1).mean()

    def update_size(self) -> dict:
        """Size of the current corrections (normalised units and degrees): mean and max."""
        with torch.no_grad():
            P0 = self.init_c2w
            P = self.c2w()
            dc = (P[:, :3, 3] - P0[:, :3, 3]).norm(dim=-1)
            ang = self.xi()[:, 3:6].norm(dim=-1) * 180.0 / math.pi
            sig = self.xi()[:, 6].abs()
        return {"centre_shift_mean": float(dc.mean()), "centre_shift_max": float(dc.max()),
                "rotation_deg_mean": float(ang.mean()), "rotation_deg_max": float(ang.max()),
                "log_scale_mean": float(sig.mean()), "log_scale_max": float(sig.max())}

    def check_bounds(self, max_shift: float, max_rotation_deg: float, max_log_scale: float,
                     names=None) -> dict[int, str]:
        """Raise WsclocError when a correction is not finite (the optimisation diverged).
        Corrections past the limits are reported, not refused: labels as poor as the paper's
        SfM labels (metres, degrees) need large corrections.  Returns {frame index: what grew}
        for the frames past a limit (the trainer warns once per frame)."""
        with torch.no_grad():
            xi = self.xi()
            if not torch.all(torch.isfinite(xi)):
                bad = int(torch.nonzero(~torch.isfinite(xi).all(-1))[0])
                raise WsclocError(f"pose correction of frame {self._name(bad, names)} is not finite (pose optimisation diverged)")
            shift = (self.c2w()[:, :3, 3] - self.init_c2w[:, :3, 3]).norm(dim=-1)
            ang = xi[:, 3:6].norm(dim=-1) * 180.0 / math.pi
            sig = xi[:, 6].abs()
            past: dict[int, str] = {}
            for vals, lim, what in ((sig, max_log_scale, "log-scale correction {:.3g}"),
                                    (ang, max_rotation_deg, "rotation correction {:.3g} deg"),
                                    (shift, max_shift, "camera centre moved {:.3g} normalised units")):
                if lim is None:
                    continue
                for i in torch.nonzero(vals > lim).flatten().tolist():
                    past[i] = f"frame {self._name(i, names)}: {what.format(float(vals[i]))} (past {lim:g})"
        return past

    @staticmethod
    def _name(i: int, names) -> str:
        return f"{i} ({names[i]})" if names is not None else str(i)
