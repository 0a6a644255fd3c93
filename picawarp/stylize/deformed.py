"""Deformed fields: a stage-1 field seen through a backward map x -> x + D(x).

    sigma'(x) = sigma0(x + D(x)),   rgb'(x, d) = rgb0(x + D(x), d)

D is a small MLP (the learned deformation) or a lattice (the guided one); the guided method's
field (:class:`StylizedField`) takes its density from the stylized surface itself. These types and their
checkpoint state are a leaf: every layer above may import them.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
from torch import nn

from picawarp.nerf.field import encoded_size, positional_encoding
from picawarp.nerf.occupancy import OccupancyConfig, OccupancyGrid


class Deformation(nn.Module):
    """D(x): an MLP on gamma(x / scale) with ``freqs`` frequencies; the output layer starts at 0."""

    def __init__(self, freqs: int = 3, width: int = 64, depth: int = 3, scale: float = 1.25):
        super().__init__()
        self.freqs, self.scale = int(freqs), float(scale)
        dims = [encoded_size(self.freqs)] + [width] * depth
        self.hidden = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.out = nn.Linear(width, 3)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def config(self) -> dict:
        return {"kind": "mlp", "freqs": self.freqs, "width": self.out.in_features, "depth": len(self.hidden),
                "scale": self.scale}

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = positional_encoding(x / self.scale, self.freqs)
        for layer in self.hidden:
            h = torch.nn.functional.softplus(layer(h), beta=10.0)
        return self.out(h) * self.scale


def sample_lattice(values: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor,
                   x: torch.Tensor) -> torch.Tensor:
    """(N, C): trilinear interpolation at points x (N, 3) of a (C, n, n, n) lattice of node
    values [c, i, j, k] over the box lo..hi (node (i, j, k) at lo + (i, j, k) (hi - lo) / (n - 1));
    0 outside the box."""
    u = 2.0 * (x - lo) / (hi - lo) - 1.0  # [-1, 1] per axis
    # grid_sample reads (x, y, z) against a volume laid out (z, y, x)
    volume = values.permute(0, 3, 2, 1)[None].to(x.dtype)
    out = nn.functional.grid_sample(volume, u.reshape(1, -1, 1, 1, 3), mode="bilinear",
                                    padding_mode="zeros", align_corners=True)
    return out.reshape(values.shape[0], -1).T


class GridDeformation(nn.Module):
    """D(x) by trilinear interpolation of a (3, n, n, n) lattice of displacements over ``box``
    (node (i, j, k) at lo + (i, j, k) (hi - lo) / (n - 1)); 0 outside the box's lattice."""

    def __init__(self, box, n: int = 2, values: torch.Tensor | None = None):
        super().__init__()
        box = torch.as_tensor(box, dtype=torch.float32).reshape(2, 3)
        self.register_buffer("lo", box[0].clone())
        self.register_buffer("hi", box[1].clone())
        self.register_buffer("values", torch.zeros(3, n, n, n) if values is None
                             else values.to(torch.float32).reshape(3, n, n, n).clone())

    def config(self) -> dict:
        return {"kind": "grid", "box": [self.lo.tolist(), self.hi.tolist()],
                "n": int(self.values.shape[-1])}

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return sample_lattice(self.values, self.lo, self.hi, x.reshape(-1, 3)).reshape(x.shape)


class DeformedField(nn.Module):
    """sigma'(x) = sigma0(x + D(x)), rgb'(x, d) = rgb0(x + D(x), d): a field callable for
    ``render.render_rays`` / ``render_image`` and ``extraction.extract_mesh`` (``.sigma``)."""

    def __init__(self, base: nn.Module, deformation: nn.Module, box=None):
        super().__init__()
        self.base, self.deformation = base, deformation
        self.box = None if box is None else torch.tensor(box, dtype=torch.float32).reshape(2, 3)
        for p in self.base.parameters():
            p.requires_grad_(False)

    def warp(self, x: torch.Tensor) -> torch.Tensor:
        """B(x) = x + D(x): where the deformed point x takes its density and colour from."""
        return x + self.deformation(x)

    def _inside(self, b: torch.Tensor) -> torch.Tensor:
        """1 where B(x) lies in the scene box (the stage-1 field was never trained outside it:
        the renderer saw no density there), else 0; all ones without a box."""
        if self.box is None:
            return torch.ones_like(b[..., 0])
        lo, hi = self.box.to(b)
        return ((b >= lo) & (b <= hi)).all(-1).to(b.dtype)

    def sigma(self, x: torch.Tensor) -> torch.Tensor:
        b = self.warp(x)
        return self.base.sigma(b) * self._inside(b)

    def forward(self, x: torch.Tensor, d: torch.Tensor):
        b = self.warp(x)
        sigma, rgb = self.base(b, d)
        return sigma * self._inside(b), rgb


@dataclass(frozen=True)
class SurfaceProfile:
    """The density across a surface at signed distance d (negative inside):

        sigma(d) = sigma_inside * sigmoid(c - d / width),   c = logit(threshold / sigma_inside)

    so that sigma = threshold exactly on the surface (d = 0: the level set extraction finds),
    sigma -> sigma_inside inside and -> 0 outside, the step about ``width`` wide."""

    sigma_inside: float
    threshold: float
    width: float

    def __call__(self, d: torch.Tensor) -> torch.Tensor:
        c = math.log(self.threshold / (self.sigma_inside - self.threshold))
        return self.sigma_inside * torch.sigmoid(c - d / self.width)


class StylizedField(DeformedField):
    """The guided stylization: the density of the stylized surface itself, the colour of the
    stage-1 field carried along:

        sigma'(x) = profile(d(x)),   rgb'(x, v) = rgb0(x + D(x), v)

    d the trilinear interpolation of a lattice of signed distances to the stylized surface
    (+inf outside the lattice's box: no density there), D the lattice of displacements back to
    the rest surface (:class:`GridDeformation`). Flat faces of the stylized mesh are exactly flat
    level sets (trilinear interpolation reproduces a plane's distance exactly)."""

    def __init__(self, base: nn.Module, deformation: GridDeformation, distance: torch.Tensor, box,
                 profile: SurfaceProfile):
        super().__init__(base, deformation, box)
        self.register_buffer("distance", torch.as_tensor(distance, dtype=torch.float32).clone())
        self.profile = profile

    def signed_distance(self, x: torch.Tensor) -> torch.Tensor:
        lo, hi = self.box.to(x)
        d = sample_lattice(self.distance[None], lo, hi, x.reshape(-1, 3)).reshape(x.shape[:-1])
        inside = ((x >= lo) & (x <= hi)).all(-1)
        return torch.where(inside, d, torch.full_like(d, math.inf))

    def sigma(self, x: torch.Tensor) -> torch.Tensor:
        return self.profile(self.signed_distance(x))

    def forward(self, x: torch.Tensor, d: torch.Tensor):
        _, rgb = self.base(self.warp(x), d)
        return self.sigma(x), rgb

    @torch.no_grad()
    def occupancy_grid(self, resolution: int, step_size: float, device=None) -> OccupancyGrid:
        """An occupancy grid of this field (for :class:`render.OccupancySampler`) on ``device``
        (None: the field's): a cell's value bounds the opacity of a step anywhere in it,
        sigma'(d(centre) - half its diagonal) x step (d is 1-Lipschitz: no point of the cell is
        nearer the inside)."""
        device = self.distance.device if device is None else device
        box = self.box.tolist()
        grid = OccupancyGrid(box, OccupancyConfig(resolution=resolution), step_size, device)
        cells = torch.arange(grid.n_cells, device=grid.device)
        r = resolution
        ijk = torch.stack([cells // (r * r), (cells // r) % r, cells % r], -1)
        centres = grid.lo + (ijk.float() + 0.5) * grid.cell_size
        half_diagonal = 0.5 * float(grid.cell_size.norm())
        d = self.signed_distance(centres.to(self.distance.device)).to(grid.device)
        grid.occupancy = self.profile(d - half_diagonal) * grid.step_size
        grid.occupied = (grid.occupancy > grid.config.threshold).to(torch.uint8)
        return grid


def deformation_state(deformed: DeformedField, cfg) -> dict:
    """What a checkpoint needs of a stylization (a deformation file, or the trainer's checkpoint);
    ``cfg``: the method's configuration (a StylizeConfig, a guided.GuidedConfig, or its dict)."""
    surface = None
    if isinstance(deformed, StylizedField):
        surface = {"distance": deformed.distance.cpu(), **dataclasses.asdict(deformed.profile)}
    return {"deformation": deformed.deformation.state_dict(),
            "box": None if deformed.box is None else deformed.box.tolist(),
            "surface": surface,
            "deformation_config": deformed.deformation.config(),
            "stylize_config": cfg if isinstance(cfg, dict) else cfg.to_dict()}


def deformation_from_config(config: dict) -> nn.Module:
    """An empty deformation of the kind and size ``config`` (a deformation's ``.config()``) names."""
    config = dict(config)
    if config.pop("kind", "mlp") == "grid":
        return GridDeformation(config["box"], config["n"])
    return Deformation(**config)


def deformed_from_state(state: dict, base: nn.Module) -> DeformedField:
    """``base`` seen through the deformation that ``state`` (see :func:`deformation_state`) holds."""
    d = deformation_from_config(state["deformation_config"])
    d.load_state_dict(state["deformation"])
    surface = state.get("surface")
    if surface is not None:  # the guided method: the stylized surface's own density
        profile = SurfaceProfile(*(float(surface[k]) for k in ("sigma_inside", "threshold", "width")))
        return StylizedField(base, d, surface["distance"], state["box"], profile)
    return DeformedField(base, d, state.get("box"))
