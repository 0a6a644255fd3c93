"""Independent float64 torch references of the kernels (written from the formulas, not the kernels)."""

import math

import torch


def composite_reference(sigma, rgb, t, delta, n_rays, n_samples, background):
    """Dense compositing as the seed's nerf-pytorch does it: alpha, cumprod transmittance."""
    sigma = sigma.reshape(n_rays, n_samples)
    rgb = rgb.reshape(n_rays, n_samples, 3)
    t = t.reshape(n_rays, n_samples)
    delta = delta.reshape(n_rays, n_samples)
    alpha = 1.0 - torch.exp(-sigma * delta)
    ones = torch.ones(n_rays, 1, dtype=sigma.dtype)
    trans = torch.cumprod(torch.cat([ones, 1.0 - alpha], dim=1), dim=1)
    w = trans[:, :-1] * alpha
    color = (w[..., None] * rgb).sum(1) + trans[:, -1:] * background
    return color, w.sum(1), (w * t).sum(1)


def pinhole_dirs(c2w, fx, fy, cx, cy, u, v):
    """World directions of pixels (u, v) of an OpenGL camera, normalized."""
    d = torch.stack([(u - cx) / fx, -(v - cy) / fy, -torch.ones_like(u)], -1)
    d = d @ c2w[:3, :3].T
    return d / d.norm(dim=-1, keepdim=True)


def box_interval(o, d, lo, hi):
    """Entry and exit distance of a ray through an axis-aligned box, brute force along the ray."""
    t0 = (torch.as_tensor(lo, dtype=o.dtype) - o) / d
    t1 = (torch.as_tensor(hi, dtype=o.dtype) - o) / d
    near = torch.minimum(t0, t1).max(-1).values.clamp(min=0)
    far = torch.maximum(t0, t1).min(-1).values
    return near, far


def random_rotation(gen):
    q, _ = torch.linalg.qr(torch.randn(3, 3, generator=gen, dtype=torch.float64))
    if torch.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def look_at(eye, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0)):
    """Camera-to-world of an OpenGL camera at ``eye`` looking at ``target``."""
    eye = torch.as_tensor(eye, dtype=torch.float64)
    fwd = torch.as_tensor(target, dtype=torch.float64) - eye
    fwd = fwd / fwd.norm()
    right = torch.linalg.cross(fwd, torch.as_tensor(up, dtype=torch.float64))
    right = right / right.norm()
    true_up = torch.linalg.cross(right, fwd)
    m = torch.eye(4, dtype=torch.float64)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, true_up, -fwd, eye
    return m


__all__ = ["composite_reference", "pinhole_dirs", "box_interval", "random_rotation", "look_at", "math"]


def hash_encoding_reference(u, table, resolutions, offsets, sizes, dense):
    """Instant-NGP's multiresolution hash encoding in float64 torch, written from the paper's
    formulas: per level, the trilinear interpolation of the 8 cell corners' features, corners
    indexed densely (coarse levels) or by the spatial hash XOR of v * (1, 2654435761, 805459861)
    mod 2^32, mod T_l. Differentiable in u (away from cell faces) and in table."""
    u = u.clamp(0.0, 1.0)
    columns = []
    for res, off, size, is_dense in zip(resolutions, offsets, sizes, dense):
        p = u * res
        cell = p.detach().floor().clamp(0, res - 1).long()
        r = p - cell
        level = 0.0
        for bits in range(8):
            b = torch.tensor([(bits >> a) & 1 for a in range(3)])
            v = cell + b
            if is_dense:
                idx = v[:, 0] + (res + 1) * (v[:, 1] + (res + 1) * v[:, 2])
            else:
                h = (v[:, 0] ^ ((v[:, 1] * 2654435761) & 0xFFFFFFFF)
                     ^ ((v[:, 2] * 805459861) & 0xFFFFFFFF)) & 0xFFFFFFFF
                idx = h % size
            w = torch.where(b.bool(), r, 1.0 - r).prod(-1)
            level = level + w[:, None] * table[off + idx]
        columns.append(level)
    return torch.cat(columns, -1)
