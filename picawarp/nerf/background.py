"""The background of a scene without masks: what the cameras see outside the scene box.

The object lives in the scene box; everything else a ray meets (table, floor, walls, sky) is
the background model's. Rendering composites the box as it always does, on a background of 0
(colour C_box, opacity A_box), and puts each ray's background colour C_bg behind it:

    C = C_box + (1 - A_box) C_bg

``C_bg`` is differentiable (per ray), so the photometric loss trains the box's field and the
background together. Kinds (``BackgroundConfig.kind``):

``field`` (the default): a density and colour field of *contracted* space, sampled along the
ray from where it leaves the box (a ray that misses the box: from its distance to the box) out
to infinity. Points are taken to the box's frame and contracted (mip-NeRF 360's contraction,
in the L-infinity norm so that its inner region is the box itself):

    y = (x - centre) / half_extent,   r = |y|_inf,   c(y) = y (r <= 1),  (2 - 1/r) y / r (r > 1)

so the whole outside of the box, out to infinity, lies in the shell 1 <= |c|_inf < 2 of
[-2, 2]^3, where a small instant-NGP field (:class:`picawarp.nerf.hash_field.HashField`:
hash encoding, density and colour MLPs, spherical harmonics of the view direction) lives. K
samples a ray are stratified in disparity from the ray's start t0 (NeRF++'s inverted sphere):

    t = t0 / (1 - u),   u in bins [k/K, (k+1)/K),   delta_k = t(u_{k+1}) - t(u_k)

the last bin reaching infinity and taken as opaque (whatever a ray sees last is a colour, so
C_bg is always fully opaque), and composited as the box is:

    C_bg = sum_k T_k alpha_k c_k,  alpha_k = 1 - exp(-sigma_k delta_k) (k < K-1),  alpha_{K-1} = 1,
    T_k = exp(-sum_{j<k} sigma_j delta_j)

Its colour is diffuse (``view_dependent`` False, the default): the same from every direction.
A view-dependent one can show the object's colours from just behind the box along the rays
through the object and the wall's along the others (docs/background.md: it scored lower).

What is between the camera and the box is not modelled (a ray is background from where it
leaves the box): the object is assumed to be what a camera sees first, as in a capture of an
object on a table.

``directional``: a colour of the view direction alone (an environment map at infinity): the
same field evaluated once a ray, at its unit direction, no density. It knows no parallax.

The model is a callable ``background(rays, seed, jitter) -> (R, 3)``, passed to
``render.render_rays`` in place of a constant colour (as the field is a callable): the renderer
imports no model. Its dtype and device are those of its weights; rays are moved to them.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch
from torch import nn

from picawarp.nerf.hash_field import HashField, HashFieldConfig

KINDS = ("field", "directional")


@dataclass
class BackgroundConfig:
    box: list = field(default_factory=lambda: [[-1.5] * 3, [1.5] * 3])  # the scene box lo, hi
    kind: str = "field"  # field | directional (module docstring)
    samples: int = 32  # K, stratified in disparity along each ray (field)
    levels: int = 12  # of the hash encoding
    features: int = 2
    log2_table: int = 15
    min_res: int = 16  # cells across [-2, 2]^3 (field) or [-1, 1]^3 (directional)
    max_res: int = 1024
    hidden: int = 32  # units of the hidden layers of its MLPs
    initial_opacity: float = 0.5  # field: of a ray's samples over the box's diagonal, at the start
    view_dependent: bool = False  # field: colour by the view direction too (module docstring)

    def to_dict(self) -> dict:
        return asdict(self)


def contract(x: torch.Tensor, centre: torch.Tensor, half: torch.Tensor) -> torch.Tensor:
    """c((x - centre) / half) of points x (..., 3): the box onto [-1, 1]^3, its outside onto the
    shell 1 <= |c|_inf < 2 (module docstring)."""
    y = (x - centre) / half
    r = y.abs().amax(-1, keepdim=True)
    outside = r > 1.0
    r1 = r.clamp(min=1.0)
    scale = torch.where(outside, (2.0 - 1.0 / r1) / r1, torch.ones_like(r))
    return y * scale


def box_distance(points: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """(N,) the distance of points (N, 3) to the box [lo, hi] (0 inside)."""
    gap = torch.maximum(lo - points, points - hi).clamp(min=0.0)
    return gap.norm(dim=-1)


def disparity_bins(t0: torch.Tensor, n: int, seed: int = 0, jitter: bool = True):
    """(t (R, n), delta (R, n)): n samples of each ray beyond t0 (R,), stratified in
    u = 1 - t0 / t over [0, 1); the last bin reaches infinity (its delta is inf)."""
    dtype, device = t0.dtype, t0.device
    k = torch.arange(n, device=device, dtype=dtype)
    if jitter:
        generator = torch.Generator(device=device).manual_seed(int(seed) & 0x7FFFFFFF)
        offset = torch.rand(t0.shape[0], n, device=device, dtype=dtype, generator=generator)
    else:
        offset = torch.full((t0.shape[0], n), 0.5, device=device, dtype=dtype)
    u = (k + offset) / n
    t = t0[:, None] / (1.0 - u)
    edges = torch.arange(n + 1, device=device, dtype=dtype) / n  # bin k: [edges[k], edges[k+1])
    inverse = 1.0 / (1.0 - edges[:-1])
    inverse_next = torch.cat([1.0 / (1.0 - edges[1:-1]), edges.new_full((1,), math.inf)])
    delta = t0[:, None] * (inverse_next - inverse)
    return t, delta


def composite_background(sigma: torch.Tensor, rgb: torch.Tensor,
                         delta: torch.Tensor) -> torch.Tensor:
    """C_bg (R, 3) of samples sigma (R, K), rgb (R, K, 3), delta (R, K) in ray order, the last
    one of each ray opaque: sum_k T_k alpha_k c_k (module docstring). Differentiable."""
    tau = sigma[:, :-1] * delta[:, :-1]
    transmittance = torch.exp(-torch.cat([tau.new_zeros(tau.shape[0], 1), tau.cumsum(1)], 1))
    alpha = torch.cat([1.0 - torch.exp(-tau), tau.new_ones(tau.shape[0], 1)], 1)
    weights = transmittance * alpha
    return (weights[..., None] * rgb).sum(1)


def hash_config(config: BackgroundConfig, initial_sigma: float) -> HashFieldConfig:
    extent = 2.0 if config.kind == "field" else 1.0
    return HashFieldConfig(levels=config.levels, features=config.features,
                           log2_table=config.log2_table, min_res=config.min_res,
                           max_res=config.max_res, hidden=config.hidden,
                           density_activation="softplus",
                           box=[[-extent] * 3, [extent] * 3], initial_sigma=initial_sigma)


class BackgroundModel(nn.Module):
    """The background outside ``config.box`` (module docstring): call it on rays for their
    background colours. ``field``: the field to evaluate (a module ``field(x, d) -> (sigma,
    rgb)`` over [-2, 2]^3, or [-1, 1]^3 for ``directional``; default the HashField of
    ``config``)."""

    def __init__(self, config: BackgroundConfig | None = None, field: nn.Module | None = None):
        super().__init__()
        self.config = c = config or BackgroundConfig()
        if c.kind not in KINDS:
            raise ValueError(f"unknown background kind {c.kind!r} (known: {', '.join(KINDS)})")
        if c.samples < 2:
            raise ValueError(f"a background of {c.samples} samples a ray: it needs at least 2")
        lo, hi = (torch.tensor(v, dtype=torch.float64) for v in c.box)
        if not bool((hi > lo).all()):
            raise ValueError(f"background box {c.box}: each lo must be below its hi")
        self.diagonal = diagonal = float((hi - lo).norm())  # (a host number: no sync a call)
        initial_sigma = -math.log1p(-c.initial_opacity) / diagonal
        self.field = field if field is not None else HashField(hash_config(c, initial_sigma))
        self.register_buffer("box_lo", lo.float(), persistent=False)
        self.register_buffer("box_hi", hi.float(), persistent=False)

    def _like(self) -> torch.Tensor:
        return next(self.field.parameters())

    def forward(self, rays, seed: int = 0, jitter: bool = True) -> torch.Tensor:
        """(R, 3) the background colour of each of ``rays`` (``ops.Rays``: origins, dirs, near,
        far, hit), in the dtype and on the device of the model's weights."""
        like = self._like()
        kw = dict(dtype=like.dtype, device=like.device)
        origins, dirs = rays.origins.to(**kw), rays.dirs.to(**kw)
        if origins.shape[0] == 0:
            return origins.new_zeros(0, 3) + like.sum() * 0
        if self.config.kind == "directional":
            _, rgb = self.field(dirs, dirs)
            return rgb
        lo, hi = self.box_lo.to(**kw), self.box_hi.to(**kw)
        # where the ray's background begins: the box's exit, or (missing it) the box's distance
        t0 = torch.where(rays.hit.to(like.device), rays.far.to(**kw), box_distance(origins, lo, hi))
        t0 = t0.clamp(min=1e-3 * self.diagonal)
        t, delta = disparity_bins(t0, self.config.samples, seed=seed, jitter=jitter)
        points = origins[:, None, :] + t[..., None] * dirs[:, None, :]
        x = contract(points, 0.5 * (lo + hi), 0.5 * (hi - lo))
        # (a diffuse background: every direction the same, the direction's harmonics constant)
        d = dirs[:, None, :].expand_as(x) if self.config.view_dependent else torch.zeros_like(x)
        sigma, rgb = self.field(x.reshape(-1, 3), d.reshape(-1, 3))
        k = self.config.samples
        return composite_background(sigma.reshape(-1, k), rgb.reshape(-1, k, 3), delta)


def background_from_state(state: dict | None, device=None) -> BackgroundModel | None:
    """The background model of a checkpoint's ``background`` entry ({"config", "weights"}),
    None where it has none; on ``device`` (None: the CPU, where checkpoints load)."""
    if state is None:
        return None
    model = BackgroundModel(BackgroundConfig(**state["config"]))
    model.load_state_dict(state["weights"])
    return model if device is None else model.to(device)


def background_state(model: BackgroundModel | None) -> dict | None:
    """The checkpoint's ``background`` entry of ``model`` (None: none)."""
    if model is None:
        return None
    return {"config": model.config.to_dict(), "weights": model.state_dict()}
