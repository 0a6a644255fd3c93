"""Rays -> samples -> field -> composite: the volume renderer, for any field callable.

As in nerfacc, rendering takes the field as a callable ``field_fn(positions, directions) ->
(sigma, rgb)``, so the same path renders a trained NeRF, a deformed field or an analytic one.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from . import ops


@dataclass
class RenderOutput:
    color: torch.Tensor  # (R, 3)
    opacity: torch.Tensor  # (R,)
    depth: torch.Tensor  # (R,) expected termination distance (0 where nothing is hit)
    n_samples: int  # samples evaluated by the field


def render_rays(field_fn, rays: ops.Rays, n_samples: int, background: torch.Tensor,
                seed: int = 0, jitter: bool = True) -> RenderOutput:
    """Stratified volume rendering of ``rays`` (differentiable through the field's outputs)."""
    samples = ops.stratified_samples(rays, n_samples, seed=seed, jitter=jitter)
    sigma, rgb = field_fn(samples.positions, samples.directions)
    out = ops.composite(sigma, rgb, samples.t, samples.delta, samples.offsets, background)
    return RenderOutput(out.color, out.opacity, out.depth, samples.t.shape[0])


@torch.no_grad()
def render_image(field_fn, c2w, intrinsics, height, width, box, n_samples, background,
                 chunk: int = 4096, device="cpu") -> RenderOutput:
    """Render one full image (H, W) of the camera ``c2w`` (4, 4), ``chunk`` rays at a time.

    Samples sit at their bin centres (no jitter), so a render is deterministic.
    """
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
        parts.append(render_rays(field_fn, rays, n_samples, background, jitter=False))
    color = torch.cat([p.color for p in parts]).reshape(height, width, 3)
    opacity = torch.cat([p.opacity for p in parts]).reshape(height, width)
    depth = torch.cat([p.depth for p in parts]).reshape(height, width)
    return RenderOutput(color, opacity, depth, sum(p.n_samples for p in parts))
