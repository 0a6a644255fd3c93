"""The seed's pure-torch pipeline (nerf-pytorch style), kept as the baseline to measure against.

Rays, stratified samples and compositing in plain torch: ``torch.linspace`` bins with uniform
jitter, alpha = 1 - exp(-sigma delta), transmittance by ``torch.cumprod``. The benchmarks run it
on the same MLP, rays and sample counts as the Warp path.
"""

from __future__ import annotations

import torch


def camera_rays(c2w, intrinsics, cam, pixels, box):
    """Pinhole rays (OpenGL camera) and their slab-clipped [near, far] in the scene box."""
    K = intrinsics[cam]
    d_cam = torch.stack([(pixels[:, 0] - K[:, 2]) / K[:, 0], -(pixels[:, 1] - K[:, 3]) / K[:, 1],
                         -torch.ones_like(pixels[:, 0])], -1)
    R = c2w[cam, :3, :3]
    dirs = torch.nn.functional.normalize((R @ d_cam[..., None])[..., 0], dim=-1)
    origins = c2w[cam, :3, 3]
    box = torch.as_tensor(box, dtype=dirs.dtype, device=dirs.device)
    safe = torch.where(dirs.abs() < 1e-12, torch.full_like(dirs, 1e-12), dirs)
    t0, t1 = (box[0] - origins) / safe, (box[1] - origins) / safe
    near = torch.minimum(t0, t1).amax(-1).clamp(min=0)
    far = torch.maximum(t0, t1).amin(-1)
    hit = far > near
    return origins, dirs, torch.where(hit, near, 0), torch.where(hit, far, 0), hit


def stratified_samples(origins, dirs, near, far, n_samples, generator=None):
    bins = torch.linspace(0, 1, n_samples + 1, device=origins.device, dtype=origins.dtype)
    lo = near[:, None] + (far - near)[:, None] * bins[:-1]
    width = ((far - near) / n_samples)[:, None]
    u = torch.rand(lo.shape, device=origins.device, dtype=origins.dtype, generator=generator)
    t = lo + u * width
    delta = torch.cat([t[:, 1:] - t[:, :-1], far[:, None] - t[:, -1:]], dim=1)
    positions = origins[:, None] + t[..., None] * dirs[:, None]
    return t, delta, positions, dirs[:, None].expand_as(positions)


def composite(sigma, rgb, t, delta, background):
    """sigma, t, delta: (R, N); rgb: (R, N, 3). Returns color, opacity, depth."""
    alpha = 1.0 - torch.exp(-sigma * delta)
    ones = torch.ones_like(alpha[:, :1])
    trans = torch.cumprod(torch.cat([ones, 1.0 - alpha + 1e-10], dim=1), dim=1)
    w = trans[:, :-1] * alpha
    color = (w[..., None] * rgb).sum(1) + trans[:, -1:] * background
    return color, w.sum(1), (w * t).sum(1)


def render_rays(field, origins, dirs, near, far, n_samples, background, generator=None):
    t, delta, x, d = stratified_samples(origins, dirs, near, far, n_samples, generator)
    sigma, rgb = field(x.reshape(-1, 3), d.reshape(-1, 3))
    r, n = t.shape
    return composite(sigma.reshape(r, n), rgb.reshape(r, n, 3), t, delta, background)
