"""Instant-NGP's field: a multiresolution hash encoding and two small MLPs.

    u = (x - lo) / (hi - lo)                      the scene box onto the unit cube
    y = hash_encode(u)                            L levels x F features (warp_ops.hash_encoding)
    (s, g) = MLP_density(y)                       one hidden ReLU layer; s raw density, g features
    sigma = softplus(s)                           or trunc_exp (instant-NGP's: exp, its gradient's
                                                  exponent clamped at 15), or relu
    rgb = sigmoid(MLP_color(g, SH_4(d)))          two hidden ReLU layers; d's real spherical
                                                  harmonics up to degree 3 (16 values)

sigma never depends on d; :meth:`HashField.sigma` evaluates the density branch alone. The table
starts at U(-1e-4, 1e-4) (instant-NGP), the density's output weights at 0 and its bias at
the activation's inverse of initial_sigma, so that the field starts at initial_sigma everywhere
(the trainer chooses it: ``train.trainer.HASH_INITIAL_OPACITY``).

Same calls as :class:`picawarp.nerf.field.RadianceField`: ``field.sigma(x)``, ``field(x, d)``,
``field.config.to_dict()``. The point gradient of sigma is first order only (the encoding's
backward is not differentiable): the original method's grid pass uses its finite-difference
mode on this field.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch
from torch import nn

from picawarp.warp_ops.hash_encoding import HashLevels, hash_encode



@dataclass
class HashFieldConfig:
    kind: str = "hash"  # the checkpoint's record of which field this is
    levels: int = 16  # L
    features: int = 2  # F per level
    log2_table: int = 19  # T = 2^log2_table rows per hashed level
    min_res: int = 16  # N_min
    max_res: int = 1024  # N_max, over the scene box
    hidden: int = 64  # units of the MLPs' hidden layers
    geo_features: int = 15  # features from the density MLP to the colour MLP
    density_activation: str = "softplus"
    box: list = field(default_factory=lambda: [[-1.5, -1.5, -1.5], [1.5, 1.5, 1.5]])  # lo, hi
    initial_sigma: float = 0.5  # the density everywhere at initialization

    def to_dict(self) -> dict:
        return asdict(self)


class _TruncExp(torch.autograd.Function):
    """exp(s), its backward exp(min(s, 15)) (instant-NGP's): a large raw density cannot send an
    overflowing gradient back."""

    @staticmethod
    def forward(ctx, s):
        ctx.save_for_backward(s)
        return torch.exp(s)

    @staticmethod
    def backward(ctx, g):
        (s,) = ctx.saved_tensors
        return g * torch.exp(s.clamp(max=15.0))


def trunc_exp(s: torch.Tensor) -> torch.Tensor:
    return _TruncExp.apply(s)


# name -> (sigma = activation(raw), the raw value that gives a density s)
DENSITY_ACTIVATIONS = {"trunc_exp": (trunc_exp, math.log),
                       "softplus": (nn.functional.softplus, lambda s: math.log(math.expm1(s))),
                       "relu": (torch.relu, float)}


SH_DIM = 16  # degrees 0-3


def spherical_harmonics(d: torch.Tensor) -> torch.Tensor:
    """Real spherical harmonics of unit directions d (..., 3), degrees 0-3: (..., 16)."""
    x, y, z = d.unbind(-1)
    xx, yy, zz = x * x, y * y, z * z
    return torch.stack([
        torch.full_like(x, 0.28209479177387814),
        -0.48860251190291987 * y,
        0.48860251190291987 * z,
        -0.48860251190291987 * x,
        1.0925484305920792 * x * y,
        -1.0925484305920792 * y * z,
        0.94617469575755997 * zz - 0.31539156525251999,
        -1.0925484305920792 * x * z,
        0.54627421529603959 * (xx - yy),
        0.59004358992664352 * y * (-3.0 * xx + yy),
        2.8906114426405538 * x * y * z,
        0.45704579946446572 * y * (1.0 - 5.0 * zz),
        0.3731763325901154 * z * (5.0 * zz - 3.0),
        0.45704579946446572 * x * (1.0 - 5.0 * zz),
        1.4453057213202769 * z * (xx - yy),
        0.59004358992664352 * x * (-xx + 3.0 * yy),
    ], -1)


class HashField(nn.Module):
    def __init__(self, config: HashFieldConfig | None = None):
        super().__init__()
        self.config = c = config or HashFieldConfig()
        if c.density_activation not in DENSITY_ACTIVATIONS:
            raise ValueError(f"unknown density activation {c.density_activation!r}")
        self.levels = HashLevels.make(c.levels, c.log2_table, c.min_res, c.max_res)
        self.table = nn.Parameter(torch.empty(self.levels.rows, c.features).uniform_(-1e-4, 1e-4))
        lo, hi = (torch.tensor(v, dtype=torch.float32) for v in c.box)
        self.register_buffer("box_lo", lo, persistent=False)
        self.register_buffer("box_size", hi - lo, persistent=False)
        self.density_mlp = nn.Sequential(nn.Linear(c.levels * c.features, c.hidden), nn.ReLU(),
                                         nn.Linear(c.hidden, 1 + c.geo_features))
        self.color_mlp = nn.Sequential(nn.Linear(c.geo_features + SH_DIM, c.hidden), nn.ReLU(),
                                       nn.Linear(c.hidden, c.hidden), nn.ReLU(),
                                       nn.Linear(c.hidden, 3))
        self.activation, inverse = DENSITY_ACTIVATIONS[c.density_activation]
        raw = inverse(c.initial_sigma)
        with torch.no_grad():  # sigma = initial_sigma wherever the table is still ~0
            self.density_mlp[-1].weight[0].zero_()
            self.density_mlp[-1].bias[0] = raw

    def _density_branch(self, x: torch.Tensor):
        u = (x.reshape(-1, 3).to(self.table.dtype) - self.box_lo) / self.box_size
        h = self.density_mlp(hash_encode(u, self.table, self.levels))
        # (bf16 under autocast: the density in float32 at least; float64 stays float64)
        return self.activation(h[:, 0].to(torch.promote_types(h.dtype, torch.float32))), h[:, 1:]

    def sigma(self, x: torch.Tensor) -> torch.Tensor:
        """Density at points x (..., 3): the density branch only, never the colour MLP."""
        sigma, _ = self._density_branch(x)
        return sigma.to(x.dtype).reshape(x.shape[:-1])

    def forward(self, x: torch.Tensor, d: torch.Tensor):
        """(sigma (...,), rgb (..., 3)) at points x (..., 3) seen along unit directions d."""
        sigma, geo = self._density_branch(x)
        sh = spherical_harmonics(d.reshape(-1, 3)).to(geo.dtype)
        rgb = torch.sigmoid(self.color_mlp(torch.cat([geo, sh], -1)))
        shape = x.shape[:-1]
        return sigma.to(x.dtype).reshape(shape), rgb.to(x.dtype).reshape(*shape, 3)
