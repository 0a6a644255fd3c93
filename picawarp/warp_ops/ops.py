"""The rendering kernels as torch functions: camera rays, stratified samples, compositing, and
the MLP's input encoding.

Each takes and returns torch tensors on one device (CPU or CUDA), in float32 or float64.
Compositing is a ``torch.autograd.Function`` whose backward is the explicit Warp kernel of
``kernels/composite.py``; rays and samples carry no gradient.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import warp as wp

from picawarp.kernels import composite as composite_kernels
from picawarp.kernels import encoding as encoding_kernels
from picawarp.kernels import occupancy as occupancy_kernels
from picawarp.kernels import rays as ray_kernels
from picawarp.kernels import sampling as sampling_kernels
from picawarp.warp_ops import bridge

view = bridge.launch_arg  # kernel arguments only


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
    """Samples packed by ray: ray r owns offsets[r]:offsets[r+1]. A buffer of fixed capacity
    may hold more entries than offsets[-1] (padding, never composited) and may have cut rays
    short (``complete`` false for them)."""

    t: torch.Tensor  # (S,) distance along the ray
    delta: torch.Tensor  # (S,) length of the sample's interval
    positions: torch.Tensor  # (S, 3)
    directions: torch.Tensor  # (S, 3)
    offsets: torch.Tensor  # (R + 1,) int32: samples of ray r are offsets[r]:offsets[r+1]
    ray_ids: torch.Tensor = None  # (S,) int32 ray of each sample (packed samples)
    complete: torch.Tensor = None  # (R,) bool: all of the ray's samples are here (None: all are)

    @property
    def count(self) -> torch.Tensor:
        """Samples in use, offsets[-1] (a 0-dim tensor on the device: reading it syncs)."""
        return self.offsets[-1]


def offsets_from_counts(counts: torch.Tensor) -> torch.Tensor:
    """(R + 1,) int32 offsets of packed rays: ray r owns offsets[r]:offsets[r+1]."""
    offsets = torch.zeros(counts.shape[0] + 1, dtype=torch.int32, device=counts.device)
    offsets[1:] = torch.cumsum(counts, 0)
    return offsets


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
    ray_ids = torch.arange(n, device=like.device, dtype=torch.int32).repeat_interleave(n_samples)
    return Samples(t, delta, positions, directions, offsets, ray_ids)


def march_rays(rays: Rays, occupied, lo, hi, res, step_size: float, seed: int = 0,
               jitter: bool = True, capacity: int = None, opacity: torch.Tensor = None,
               min_transmittance: float = 0.0, margin: int = 0) -> Samples:
    """Fixed-step samples of every ray inside the occupied cells of a grid (kernels/occupancy.py).

    ``occupied``: (res_x * res_y * res_z,) uint8, x-major; ``lo``/``hi``: the grid's box, as
    host numbers (the values of a CUDA tensor would be read back: a host sync).
    ``capacity``: the size of the packed buffer; samples past it are dropped and their rays marked
    incomplete. None: exactly the samples there are (one host sync reads their number).
    ``opacity`` (float32, like ``occupied``) with ``min_transmittance`` > 0: each ray stops
    ``margin`` samples after its transmittance by the grid's opacity falls below
    ``min_transmittance`` (early termination with no density pass).
    """
    like = rays.origins
    if like.dtype != torch.float32:
        raise TypeError("march_rays works in float32")
    n = len(rays)
    lo_v = wp.vec3(*[float(v) for v in lo])
    cell = [(float(h) - float(l)) / r for l, h, r in zip(lo, hi, res)]
    inv_cell = wp.vec3(*[1.0 / c for c in cell])
    res_v = wp.vec3i(*[int(r) for r in res])
    occ = view(occupied.to(torch.uint8))
    kw = dict(device=like.device)
    none_f, none_i = torch.empty(0, dtype=like.dtype, **kw), torch.empty(0, dtype=torch.int32, **kw)
    grid_stop = opacity is not None and min_transmittance > 0
    stop = [1, view(opacity.to(torch.float32)), -math.log(min_transmittance), int(margin)] if grid_stop \
        else [0, view(none_f), 3.0e38, 0]  # (grid_stop, opacity, stop_depth, margin)
    diagonal = math.sqrt(sum((float(h) - float(l)) ** 2 for l, h in zip(lo, hi)))
    stop.append(int(math.ceil(diagonal / float(step_size))) + 2)  # max_steps
    common = [view(rays.origins, wp.vec3), view(rays.dirs, wp.vec3), view(rays.near),
              view(rays.far), occ, lo_v, inv_cell, res_v, float(step_size),
              int(seed) & 0x7FFFFFFF, int(bool(jitter))]
    counts = torch.empty(n, dtype=torch.int32, **kw)
    bridge.launch(occupancy_kernels.march, n, common + [0, 0] + stop + [view(counts), view(none_i), view(none_f),
                                                                      view(none_f), view(none_i)], like)
    offsets = offsets_from_counts(counts)
    capacity = int(offsets[-1]) if capacity is None else int(capacity)
    t = torch.zeros(capacity, dtype=like.dtype, **kw)
    delta = torch.zeros(capacity, dtype=like.dtype, **kw)
    ray_ids = torch.zeros(capacity, dtype=torch.int32, **kw)
    if capacity:
        bridge.launch(occupancy_kernels.march, n, common + [1, capacity] + stop + [view(counts), view(offsets),
                                                                              view(t), view(delta), view(ray_ids)], like)
    rid = ray_ids.long()
    positions = rays.origins[rid] + t[:, None] * rays.dirs[rid]
    return Samples(t, delta, positions, rays.dirs[rid], offsets.clamp(max=capacity), ray_ids,
                   complete=offsets[1:] <= capacity)


def pack_prefixes(samples: Samples, counts: torch.Tensor, capacity: int = None) -> Samples:
    """The first ``counts[r]`` samples of each ray r of ``samples``, packed again.

    ``capacity``: as in :func:`march_rays` (None: exactly those samples, one host sync); a ray is
    complete if its prefix fits.
    """
    offsets = samples.offsets
    n_rays = offsets.shape[0] - 1
    new_offsets = offsets_from_counts(counts)
    capacity = int(new_offsets[-1]) if capacity is None else int(capacity)
    source = torch.zeros(capacity, dtype=torch.int32, device=offsets.device)
    if capacity and samples.t.shape[0]:
        bridge.launch(occupancy_kernels.compact_prefix, n_rays,
                      [view(offsets), view(counts), view(new_offsets), capacity, view(source)],
                      samples.t)
    if samples.t.shape[0] == 0:  # nothing to take: the padding gathers one zero sample
        samples = _padded(samples, 1)
    src = source.long()
    return Samples(samples.t[src], samples.delta[src], samples.positions[src],
                   samples.directions[src], new_offsets.clamp(max=capacity), samples.ray_ids[src],
                   complete=new_offsets[1:] <= capacity)


def early_stop_counts(sigma: torch.Tensor, delta: torch.Tensor, first: torch.Tensor,
                      end: torch.Tensor, offsets: torch.Tensor,
                      min_transmittance: float = 1e-4) -> torch.Tensor:
    """How many samples each ray keeps (int32 (R,)): those in front of where its transmittance
    falls below ``min_transmittance`` within its evaluated samples ``sigma[first[r]:end[r]]``
    (intervals ``delta`` alike), else all ``offsets[r + 1] - offsets[r]`` of its samples."""
    kept = torch.empty(offsets.shape[0] - 1, dtype=torch.int32, device=sigma.device)
    bridge.launch(occupancy_kernels.early_stop_counts, kept.shape[0],
                  [view(sigma), view(delta.to(sigma.dtype)), view(first), view(end),
                   view(offsets), float(min_transmittance), view(kept)], sigma)
    return kept


def early_stop(samples: Samples, sigma: torch.Tensor, min_transmittance: float = 1e-4,
               capacity: int = None, evaluated: Samples = None) -> Samples:
    """The samples of each ray in front of where its transmittance falls below
    ``min_transmittance``, packed again.

    ``sigma``: the density at the samples of ``evaluated``, which holds the first samples of
    each ray of ``samples`` (:func:`pack_prefixes`; None: ``samples`` itself, all of them). A
    ray whose transmittance stays above the threshold over its evaluated samples keeps all its
    samples. ``capacity``: as in :func:`march_rays` (None: exactly the kept samples, one host
    sync). A ray is complete if all its marched samples were there or it stopped before they ran
    out, and its kept samples fit.
    """
    evaluated = samples if evaluated is None else evaluated
    offsets = samples.offsets
    kept = early_stop_counts(sigma, evaluated.delta, evaluated.offsets[:-1], evaluated.offsets[1:],
                             offsets, min_transmittance)
    out = pack_prefixes(samples, kept, capacity)
    stopped = kept < offsets[1:] - offsets[:-1]  # stopped before its marched samples ran out
    marched_all = torch.ones_like(stopped) if samples.complete is None else samples.complete | stopped
    out.complete = marched_all & out.complete
    return out


def _padded(samples: Samples, n: int) -> Samples:
    """``samples`` with ``n`` zero entries appended to its buffers (offsets unchanged)."""
    def pad(x):
        return torch.cat([x, x.new_zeros((n, *x.shape[1:]))])
    return Samples(pad(samples.t), pad(samples.delta), pad(samples.positions),
                   pad(samples.directions), samples.offsets, pad(samples.ray_ids), samples.complete)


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


_ENCODING_TYPES = {torch.float32: wp.float32, torch.bfloat16: wp.bfloat16}


def write_positional_encoding(out: torch.Tensor, p: torch.Tensor, n_freqs: int, first: int = 0) -> None:
    """gamma(p) of points p (N, 3) into columns ``first`` on of ``out`` (N, C), float32 or
    bfloat16, zeros past gamma(p) (kernels/encoding.py), in place, in one launch; no autograd."""
    if out.dtype not in _ENCODING_TYPES or not out.is_contiguous():
        raise TypeError("the encoding is written into a contiguous float32 or bfloat16 tensor")
    if out.shape[1] < first + encoding_kernels.encoded_size(n_freqs):
        raise ValueError(f"{out.shape[1]} columns can't hold gamma(p) from column {first}")
    kernel = encoding_kernels.encode_positions.out_overloads[_ENCODING_TYPES[out.dtype]]
    bridge.launch(kernel, (out.shape[0], out.shape[1] - first),
                  [view(p.float()), int(n_freqs), int(first), view(out)], out)
