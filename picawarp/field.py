"""The radiance field F(x, d) -> (sigma, rgb): NeRF's positional encoding and MLP.

    gamma(p) = (p, sin(2^0 pi p), cos(2^0 pi p), ..., sin(2^(L-1) pi p), cos(2^(L-1) pi p))

Position branch: ``depth`` ReLU layers of ``width`` on gamma(x) (10 frequencies), with
gamma(x) concatenated again after the first half (NeRF's skip); then sigma = act(linear) and
a feature. Colour head: feature + gamma(d) (4 frequencies) -> width/2 ReLU -> rgb (sigmoid).
sigma never depends on d; :meth:`RadianceField.sigma` evaluates the position branch alone.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from torch import nn


SIGMA_BIAS_INIT = 0.5


@dataclass
class FieldConfig:
    width: int = 128  # hidden units per layer
    depth: int = 8  # layers of the position branch (the skip enters after depth // 2)
    pos_freqs: int = 10  # encoding frequencies of x
    dir_freqs: int = 4  # encoding frequencies of d
    density_activation: str = "relu"  # relu (NeRF) or softplus (smooth gradients)
    scene_scale: float = 1.0  # x is divided by this before the encoding (maps the box into ~[-1, 1])

    def to_dict(self) -> dict:
        return asdict(self)


def positional_encoding(p: torch.Tensor, n_freqs: int) -> torch.Tensor:
    """gamma(p) of NeRF: p itself, then sin and cos of 2^k pi p for k < n_freqs."""
    if n_freqs == 0:
        return p
    freqs = (2.0 ** torch.arange(n_freqs, device=p.device, dtype=p.dtype)) * math.pi
    angles = (p[..., None, :] * freqs[:, None]).flatten(-2)  # (..., n_freqs * 3)
    return torch.cat([p, torch.sin(angles), torch.cos(angles)], dim=-1)


def encoded_size(n_freqs: int) -> int:
    return 3 * (1 + 2 * n_freqs)


class RadianceField(nn.Module):
    def __init__(self, config: FieldConfig | None = None):
        super().__init__()
        self.config = c = config or FieldConfig()
        if c.density_activation not in ("relu", "softplus"):
            raise ValueError(f"unknown density activation {c.density_activation!r}")
        pos_dim, dir_dim = encoded_size(c.pos_freqs), encoded_size(c.dir_freqs)
        self.skip_at = c.depth // 2
        layers = []
        for i in range(c.depth):
            fan_in = pos_dim if i == 0 else c.width
            if i == self.skip_at and i > 0:
                fan_in += pos_dim
            layers.append(nn.Linear(fan_in, c.width))
        self.position_layers = nn.ModuleList(layers)
        self.sigma_head = nn.Linear(c.width, 1)
        # Start with a small positive density everywhere: with torch's default init the raw
        # density is negative at every point, and a ReLU there never gets a gradient.
        nn.init.constant_(self.sigma_head.bias, SIGMA_BIAS_INIT)
        self.feature_head = nn.Linear(c.width, c.width)
        self.color_layer = nn.Linear(c.width + dir_dim, c.width // 2)
        self.rgb_head = nn.Linear(c.width // 2, 3)

    def _position_branch(self, x: torch.Tensor) -> torch.Tensor:
        enc = positional_encoding(x / self.config.scene_scale, self.config.pos_freqs)
        h = enc
        for i, layer in enumerate(self.position_layers):
            if i == self.skip_at and i > 0:
                h = torch.cat([h, enc], dim=-1)
            h = torch.relu(layer(h))
        return h

    def _density(self, h: torch.Tensor) -> torch.Tensor:
        raw = self.sigma_head(h).squeeze(-1)
        if self.config.density_activation == "softplus":
            return nn.functional.softplus(raw)
        return torch.relu(raw)

    def sigma(self, x: torch.Tensor) -> torch.Tensor:
        """Density at points x (..., 3): the position branch only, never the colour head."""
        return self._density(self._position_branch(x))

    def forward(self, x: torch.Tensor, d: torch.Tensor):
        """(sigma (...,), rgb (..., 3)) at points x (..., 3) seen along unit directions d (..., 3)."""
        h = self._position_branch(x)
        feature = self.feature_head(h)
        enc_d = positional_encoding(d, self.config.dir_freqs)
        rgb = torch.sigmoid(self.rgb_head(torch.relu(self.color_layer(torch.cat([feature, enc_d], -1)))))
        return self._density(h), rgb
