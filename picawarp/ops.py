"""The rendering kernels as torch functions: camera rays, stratified samples, compositing.

Each takes and returns torch tensors on one device (CPU or CUDA), in float32 or float64.
Compositing is a ``torch.autograd.Function`` whose backward is the explicit Warp kernel of
``kernels/composite.py``; rays and samples carry no gradient.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from . import bridge
from .kernels import composite as composite_kernels
from .kernels import rays as ray_kernels
from .kernels import sampling as sampling_kernels

view = bridge.warp_view


@dataclass
class Rays:
    origins: torch.Tensor  # (R, 3)
    dirs: torch.Tensor  # (R, 3), unit length
    near: torch.Tensor  # (R,)
    far: torch.Tensor  # (R,)
    hit: torch.Tensor  # (R,) bool: the ray meets the scene box

    def __len__(self) -> int:
        return self.origins.shape[0]


@dataclass
class Samples:
    t: torch.Tensor  # (S,) distance along the ray
    delta: torch.Tensor  # (S,) length of the sample's interval
    positions: torch.Tensor  # (S, 3)
    directions: torch.Tensor  # (S, 3)
    offsets: torch.Tensor  # (R + 1,) int32: samples of ray r are offsets[r]:offsets[r+1]


def camera_rays(c2w, intrinsics, cam, pixels, box) -> Rays:
    """Rays through ``pixels`` (R, 2: u right, v down) of cameras ``cam`` (R,), clipped to ``box``.

    c2w: (n_cams, 4, 4) camera-to-world (OpenGL axes); intrinsics: (n_cams, 4) fx, fy, cx, cy;
    box: (2, 3) lo, hi. The dtype and device of ``pixels`` set those of the result.
    """
    like = pixels
    dtype, device = like.dtype, like.device
    n = pixels.shape[0]
    c2w = c2w.to(device=device, dtype=dtype).contiguous()
    intrinsics = intrinsics.to(device=device, dtype=dtype).contiguous()
    box = torch.as_tensor(box, device=device, dtype=dtype).reshape(2, 3).contiguous()
    cam = cam.to(device=device, dtype=torch.int32).contiguous()
    origins = torch.empty(n, 3, device=device, dtype=dtype)
    dirs = torch.empty(n, 3, device=device, dtype=dtype)
    near = torch.empty(n, device=device, dtype=dtype)
    far = torch.empty(n, device=device, dtype=dtype)
    hit = torch.empty(n, device=device, dtype=torch.int32)
    bridge.launch(
        ray_kernels.camera_rays,
        n,
        [view(c2w), view(intrinsics), view(cam), view(pixels), view(box),
         view(origins), view(dirs), view(near), view(far), view(hit)],
        like,
    )
    return Rays(origins, dirs, near, far, hit.bool())


def stratified_samples(rays: Rays, n_samples: int, seed: int = 0, jitter: bool = True) -> Samples:
    """``n_samples`` stratified samples in [near, far] of every ray (see kernels/sampling.py)."""
    like = rays.origins
    n = len(rays)
    s = n * n_samples
    kw = dict(device=like.device, dtype=like.dtype)
    t = torch.empty(s, **kw)
    delta = torch.empty(s, **kw)
    positions = torch.empty(s, 3, **kw)
    directions = torch.empty(s, 3, **kw)
    bridge.launch(
        sampling_kernels.stratified_samples,
        n,
        [view(rays.origins), view(rays.dirs), view(rays.near), view(rays.far),
         int(n_samples), int(seed) & 0x7FFFFFFF, int(bool(jitter)),
         view(t), view(delta), view(positions), view(directions)],
        like,
    )
    offsets = torch.arange(0, s + 1, n_samples, device=like.device, dtype=torch.int32)
    return Samples(t, delta, positions, directions, offsets)


class _Composite(torch.autograd.Function):
    @staticmethod
    def forward(ctx, sigma, rgb, t, delta, offsets, background):
        n_rays = offsets.shape[0] - 1
        kw = dict(device=sigma.device, dtype=sigma.dtype)
        sigma, rgb, t, delta = (x.detach().contiguous() for x in (sigma, rgb, t, delta))
        offsets = offsets.to(torch.int32).contiguous()
        background = background.to(**kw).expand(n_rays, 3).contiguous()
        color = torch.empty(n_rays, 3, **kw)
        opacity = torch.empty(n_rays, **kw)
        depth = torch.empty(n_rays, **kw)
        trans = torch.empty_like(sigma)
        weights = torch.empty_like(sigma)
        bridge.launch(
            composite_kernels.composite_forward,
            n_rays,
            [view(sigma), view(rgb), view(t), view(delta), view(offsets), view(background),
             view(color), view(opacity), view(depth), view(trans), view(weights)],
            sigma,
        )
        ctx.save_for_backward(sigma, rgb, t, delta, offsets, background, opacity, trans, weights)
        ctx.mark_non_differentiable(weights)
        return color, opacity, depth, weights

    @staticmethod
    def backward(ctx, grad_color, grad_opacity, grad_depth, _grad_weights):
        sigma, rgb, t, delta, offsets, background, opacity, trans, weights = ctx.saved_tensors
        n_rays = offsets.shape[0] - 1

        def dense(g, shape):
            return torch.zeros(shape, device=sigma.device, dtype=sigma.dtype) if g is None else g.contiguous()

        grad_color = dense(grad_color, (n_rays, 3))
        grad_opacity = dense(grad_opacity, (n_rays,))
        grad_depth = dense(grad_depth, (n_rays,))
        grad_sigma = torch.zeros_like(sigma)
        grad_rgb = torch.zeros_like(rgb)
        bridge.launch(
            composite_kernels.composite_backward,
            n_rays,
            [view(sigma), view(rgb), view(t), view(delta), view(offsets), view(background),
             view(opacity), view(trans), view(weights),
             view(grad_color), view(grad_opacity), view(grad_depth),
             view(grad_sigma), view(grad_rgb)],
            sigma,
        )
        return grad_sigma, grad_rgb, None, None, None, None


@dataclass
class Composited:
    color: torch.Tensor  # (R, 3)
    opacity: torch.Tensor  # (R,)
    depth: torch.Tensor  # (R,) expected termination distance sum_i w_i t_i
    weights: torch.Tensor  # (S,) w_i = T_i alpha_i (no gradient)


def composite(sigma, rgb, t, delta, offsets, background) -> Composited:
    """C = sum_i T_i (1 - exp(-sigma_i delta_i)) c_i + T_{N+1} c_bg per ray, with opacity and depth.

    Differentiable in ``sigma`` (S,) and ``rgb`` (S, 3); ``background`` is (3,) or (R, 3).
    """
    color, opacity, depth, weights = _Composite.apply(sigma, rgb, t, delta, offsets, background)
    return Composited(color, opacity, depth, weights)
