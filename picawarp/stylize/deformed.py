"""Deformed fields: a stage-1 field seen through a backward map x -> x + D(x).

    sigma'(x) = sigma0(x + D(x)),   rgb'(x, d) = rgb0(x + D(x), d)

D is a small MLP (the learned deformation) or a lattice (the guided one); the guided method also
resamples the density on a lattice (:class:`LatticeDensityField`). These types and their
checkpoint state are a leaf: every layer above may import them.
"""

from __future__ import annotations

import torch
from torch import nn

from picawarp.geometry import extraction
from picawarp.nerf.field import encoded_size, positional_encoding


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


class LatticeDensityField(nn.Module):
    """A field whose density is the trilinear interpolation of a (n, n, n) lattice of densities
    over ``box`` (node [i, j, k] at lo + (i, j, k) (hi - lo) / (n - 1), as geometry's lattices;
    0 outside the box) and whose colour is ``base``'s: the stage-1 density resampled at the
    extraction's resolution (as DVGO or Plenoxels store density), without the NeRF's sub-lattice
    bumps, which a deformation at that resolution can't flatten."""

    def __init__(self, base: nn.Module, values: torch.Tensor, box):
        super().__init__()
        self.base = base
        box = torch.as_tensor(box, dtype=torch.float32).reshape(2, 3)
        self.register_buffer("lo", box[0].clone())
        self.register_buffer("hi", box[1].clone())
        self.register_buffer("values", torch.as_tensor(values, dtype=torch.float32).clone())

    def sigma(self, x: torch.Tensor) -> torch.Tensor:
        return sample_lattice(self.values[None], self.lo, self.hi, x.reshape(-1, 3)).reshape(x.shape[:-1])

    def forward(self, x: torch.Tensor, d: torch.Tensor):
        _, rgb = self.base(x, d)
        return self.sigma(x), rgb


class DeformedField(nn.Module):
    """sigma'(x) = sigma0(x + D(x)), rgb'(x, d) = rgb0(x + D(x), d): a field callable for
    ``render.render_rays`` / ``render_image`` and ``extraction.extract_mesh`` (``.sigma``).

    ``keep``: an optional (n, n, n) bool lattice over ``box`` in the stage-1 (rest) space; density
    is kept only where B(x) falls on a true node (nearest), e.g. to leave out floaters."""

    def __init__(self, base: nn.Module, deformation: Deformation, box=None, keep=None):
        super().__init__()
        self.base, self.deformation = base, deformation
        self.box = None if box is None else torch.tensor(box, dtype=torch.float32).reshape(2, 3)
        self.keep = None if keep is None else torch.as_tensor(keep).to(torch.bool)
        if self.keep is not None and self.box is None:
            raise ValueError("a keep lattice needs the box it covers")
        for p in self.base.parameters():
            p.requires_grad_(False)

    def warp(self, x: torch.Tensor) -> torch.Tensor:
        """B(x) = x + D(x): where the deformed point x takes its density and colour from."""
        return x + self.deformation(x)

    def _inside(self, b: torch.Tensor) -> torch.Tensor:
        """1 where B(x) lies in the scene box (the stage-1 field was never trained outside it:
        the renderer saw no density there) and on a kept node, else 0; all ones without a box."""
        if self.box is None:
            return torch.ones_like(b[..., 0])
        lo, hi = self.box.to(b)
        inside = (b >= lo) & (b <= hi)
        inside = inside.all(-1)
        if self.keep is not None:
            ijk = extraction.nearest_node(b, lo, hi, self.keep.shape[0])
            keep = self.keep.to(b.device)
            inside = inside & keep[ijk[..., 0], ijk[..., 1], ijk[..., 2]]
        return inside.to(b.dtype)

    def sigma(self, x: torch.Tensor) -> torch.Tensor:
        b = self.warp(x)
        return self.base.sigma(b) * self._inside(b)

    def forward(self, x: torch.Tensor, d: torch.Tensor):
        b = self.warp(x)
        sigma, rgb = self.base(b, d)
        return sigma * self._inside(b), rgb


def deformation_state(deformed: DeformedField, cfg) -> dict:
    """What a checkpoint needs of a stylization (a deformation file, or the trainer's checkpoint);
    ``cfg``: the method's configuration (a StylizeConfig, a guided.GuidedConfig, or its dict)."""
    lattice = deformed.base.values.cpu() if isinstance(deformed.base, LatticeDensityField) else None
    return {"deformation": deformed.deformation.state_dict(),
            "box": None if deformed.box is None else deformed.box.tolist(),
            "density_lattice": lattice,
            "keep": None if deformed.keep is None else deformed.keep.to(torch.uint8).cpu(),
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
    if state.get("density_lattice") is not None:  # the guided method's resampled density
        base = LatticeDensityField(base, state["density_lattice"], state["box"])
    return DeformedField(base, d, state.get("box"), state.get("keep"))


def save_deformation(path, deformed: DeformedField, cfg, extra: dict | None = None):
    torch.save({**deformation_state(deformed, cfg), **(extra or {})}, path)


def load_deformed(path, base: nn.Module) -> DeformedField:
    return deformed_from_state(torch.load(path, map_location="cpu", weights_only=True), base).eval()
