"""Rays -> samples -> field -> composite: the volume renderer, for any field callable.

As in nerfacc, rendering takes the field as a callable ``field_fn(positions, directions) ->
(sigma, rgb)``, so the same path renders a trained NeRF, a deformed field or an analytic one.
Where the samples come from is a *sampler*: stratified bins on every ray, or fixed steps through
the occupied cells of an occupancy grid with early ray termination.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from . import ops


@dataclass
class StratifiedSampler:
    """``n_samples`` stratified samples in [near, far] of every ray."""

    n_samples: int

    def __call__(self, rays: ops.Rays, seed: int, jitter: bool) -> ops.Samples:
        return ops.stratified_samples(rays, self.n_samples, seed=seed, jitter=jitter)


@dataclass
class OccupancySampler:
    """Fixed steps through occupied cells of ``grid``; then, from a no-grad density pass,
    only the samples in front of where transmittance drops below ``min_transmittance``."""

    grid: "object"  # picawarp.occupancy.OccupancyGrid
    sigma_fn: "object"  # points (N, 3) -> sigma (N,)
    min_transmittance: float = 1e-4

    def __call__(self, rays: ops.Rays, seed: int, jitter: bool) -> ops.Samples:
        samples = self.grid.march(rays, seed=seed, jitter=jitter)
        if self.min_transmittance <= 0 or samples.t.shape[0] == 0:
            return samples
        with torch.no_grad():
            sigma = self.sigma_fn(samples.positions)
        keep = ops.early_stop_mask(sigma, samples.delta, samples.offsets, self.min_transmittance)
        return samples.select(keep)


@dataclass
class RenderOutput:
    color: torch.Tensor  # (R, 3)
    opacity: torch.Tensor  # (R,)
    depth: torch.Tensor  # (R,) expected termination distance (0 where nothing is hit)
    n_samples: int  # samples evaluated by the field


def render_rays(field_fn, rays: ops.Rays, sampler, background: torch.Tensor,
                seed: int = 0, jitter: bool = True) -> RenderOutput:
    """Volume rendering of ``rays`` (differentiable through the field's outputs).

    ``sampler``: a sampler above, or an int (that many stratified samples per ray).
    """
    if isinstance(sampler, int):
        sampler = StratifiedSampler(sampler)
    samples = sampler(rays, seed, jitter)
    sigma, rgb = field_fn(samples.positions, samples.directions)
    out = ops.composite(sigma, rgb, samples.t, samples.delta, samples.offsets, background)
    return RenderOutput(out.color, out.opacity, out.depth, samples.t.shape[0])


@torch.no_grad()
def render_image(field_fn, c2w, intrinsics, height, width, box, sampler, background,
                 chunk: int = None, device="cpu") -> RenderOutput:
    """Render one full image (H, W) of the camera ``c2w`` (4, 4), ``chunk`` rays at a time
    (default: 4096 on the CPU, 65536 on a GPU, where small launches would dominate).

    Samples are not jittered (bin centres, or steps from near + dt/2), so a render is
    deterministic.
    """
    chunk = chunk or (1 << 16 if torch.device(device).type == "cuda" else 4096)
    v, u = torch.meshgrid(torch.arange(height, device=device), torch.arange(width, device=device),
                          indexing="ij")
    pixels = torch.stack([u.flatten(), v.flatten()], -1).float() + 0.5
    c2w = c2w.reshape(1, 4, 4).to(device)
    intrinsics = intrinsics.reshape(1, 4).to(device)
    background = background.to(device)
    parts = []
    for start in range(0, pixels.shape[0], chunk):
        px = pixels[start:start + chunk]
        cam = torch.zeros(px.shape[0], dtype=torch.int32, device=device)
        rays = ops.camera_rays(c2w, intrinsics, cam, px, box)
        parts.append(render_rays(field_fn, rays, sampler, background, jitter=False))
    color = torch.cat([p.color for p in parts]).reshape(height, width, 3)
    opacity = torch.cat([p.opacity for p in parts]).reshape(height, width)
    depth = torch.cat([p.depth for p in parts]).reshape(height, width)
    return RenderOutput(color, opacity, depth, sum(p.n_samples for p in parts))
