"""Rays -> samples -> field -> composite: the volume renderer, for any field callable.

As in nerfacc, rendering takes the field as a callable ``field_fn(positions, directions) ->
(sigma, rgb)``, so the same path renders a trained NeRF, a deformed field or an analytic one.
Where the samples come from is a *sampler*: stratified bins on every ray, or fixed steps through
the occupied cells of an occupancy grid with early ray termination.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from picawarp.nerf.field import compute_precision
from picawarp.warp_ops import bridge, ops


@dataclass
class SampleBudget:
    """Fixed buffer sizes of a training batch, so that it needs no host sync to size them."""

    marched: int  # samples marched
    kept: int  # samples kept after early termination (the field's training batch)
    early_stop: bool = True  # run the density pass (else the marched samples are the batch)
    prefix: int = None  # the density pass sees each ray's first this many (None: all)
    density_buffer: int = None  # ... in a buffer of this size (with prefix)


@dataclass
class StratifiedSampler:
    """``n_samples`` stratified samples in [near, far] of every ray."""

    n_samples: int

    def __call__(self, rays: ops.Rays, seed: int, jitter: bool) -> ops.Samples:
        return ops.stratified_samples(rays, self.n_samples, seed=seed, jitter=jitter)

    def batch(self, rays: ops.Rays, seed: int, budget: SampleBudget = None):
        """(samples, None) of a training batch: every ray has all its samples, nothing to count."""
        return self(rays, seed, True), None


@dataclass
class OccupancySampler:
    """Fixed steps through occupied cells of ``grid``, each ray stopped once its transmittance
    falls below ``min_transmittance`` (0: never).

    Renders (``sampler(rays, seed, jitter)``) stop rays by the field's density
    (:func:`early_stop_in_rounds`). A training batch (:meth:`batch`) has fixed buffer sizes (a
    :class:`SampleBudget`) and stops its rays as ``stop_by`` says, chosen once here:
    ``"field"``, by a no-grad density pass (``sigma_fn``) over the marched samples, in the
    windows of steps whose budget asks for it (``early_stop``), over each ray's first
    ``prefix`` samples where it gives one (a ray that does not stop within them keeps all its
    samples: more work for the training pass, never a sample that should have stayed); or
    ``"grid"``, by the grid's own opacity while marching (:meth:`OccupancyGrid.march`): no
    density pass, and the marched samples are the batch.
    """

    grid: "object"  # picawarp.nerf.occupancy.OccupancyGrid
    sigma_fn: "object"  # points (N, 3) -> sigma (N,)
    min_transmittance: float = 1e-4
    stop_by: str = "field"  # a training batch's early termination: "field" or "grid"

    @property
    def density_pass(self) -> bool:
        """Whether a training batch may run the density pass (the planner decides when)."""
        return self.min_transmittance > 0 and self.stop_by != "grid"

    def __call__(self, rays: ops.Rays, seed: int, jitter: bool) -> ops.Samples:
        marched = self.grid.march(rays, seed=seed, jitter=jitter)
        if self.min_transmittance <= 0:
            return marched
        return early_stop_in_rounds(marched, self.sigma_fn, self.min_transmittance)

    def batch(self, rays: ops.Rays, seed: int, budget: SampleBudget):
        """(samples, counts) of a training batch (jittered) in buffers of ``budget``'s sizes: rays
        that do not fit are marked incomplete; ``counts``, the :data:`COUNTS` of its complete
        rays as a device tensor, tell the batch planner how to size the next ones."""
        if not (self.density_pass and budget.early_stop):  # the marched samples are the batch
            grid_stop = self.min_transmittance if self.stop_by == "grid" else 0.0
            samples = self.grid.march(rays, seed=seed, jitter=True, capacity=budget.kept,
                                      min_transmittance=grid_stop)
            return samples, _complete_ray_counts(samples, samples)
        marched = self.grid.march(rays, seed=seed, jitter=True, capacity=budget.marched)
        evaluated = marched  # the density pass's samples
        if budget.prefix:
            first = marched.offsets.diff().clamp(max=budget.prefix)
            evaluated = ops.pack_prefixes(marched, first, capacity=budget.density_buffer)
        with torch.no_grad():
            sigma = self.sigma_fn(evaluated.positions)
        samples = ops.early_stop(marched, sigma, self.min_transmittance, evaluated=evaluated,
                                 capacity=budget.kept)
        return samples, _complete_ray_counts(marched, samples, evaluated)


# Renders (no budget) run the density pass in rounds: each ray's first FIRST_ROUND marched
# samples, then, for the rays still going, as many again (the window doubles each round). The
# 10-minute bunny100 run's 400x400 test views on the CPU: 10.0 s a view against 21.9 s with one
# pass over every marched sample (docs/benchmarks.md, "Renders' density pass in rounds").
FIRST_ROUND = 16


@torch.no_grad()
def early_stop_in_rounds(marched: ops.Samples, sigma_fn, min_transmittance: float,
                         first_round: int = FIRST_ROUND) -> ops.Samples:
    """``ops.early_stop(marched, sigma_fn(marched.positions), min_transmittance)``, the same
    samples, with sigma evaluated only where it decides them: on each ray's first
    ``first_round`` samples, then on its next ones (the first 2, 4, ... x ``first_round`` in
    all) while its transmittance is still above ``min_transmittance``. A ray reads its first
    round, or at most twice the samples in front of its stop, and never more than it marched.
    ``marched`` holds exactly its samples (marched without a capacity); host syncs size the
    buffers, so this is for renders, not for the fixed-budget training step."""
    counts = marched.offsets.diff()
    n = marched.t.shape[0]
    longest = int(counts.max()) if n else 0
    if longest <= first_round:
        return ops.early_stop(marched, sigma_fn(marched.positions), min_transmittance)
    ray = marched.ray_ids.long()
    rank = torch.arange(n, device=ray.device) - marched.offsets[ray]  # of the sample in its ray
    sigma = marched.t.new_zeros(n)  # the field's dtype: that of the points it is given
    going_on = torch.ones_like(counts, dtype=torch.bool)
    first = marched.offsets[:-1]  # each ray's first sample; the rounds have seen `seen` from it
    seen, window = 0, first_round
    while True:
        read = (rank >= seen) & (rank < seen + window) & going_on[ray]
        if bool(read.any()):
            sigma[read] = sigma_fn(marched.positions[read])
        seen += window
        window = seen
        if seen >= longest:
            break
        kept = ops.early_stop_counts(sigma, marched.delta, first, first + counts.clamp(max=seen),
                                     marched.offsets, min_transmittance)
        # still going: kept all its samples, of which these rounds saw only some
        going_on &= (kept == counts) & (counts > seen)
        if not bool(going_on.any()):
            break
    return ops.early_stop(marched, sigma, min_transmittance)


COUNTS = ("rays", "rays with samples", "marched", "kept", "density pass",  # of a batch's
          "cut short")  # complete rays; the last: rays that kept all, not stopping within the prefix


def _complete_ray_counts(marched: ops.Samples, kept: ops.Samples,
                         evaluated: ops.Samples = None) -> torch.Tensor:
    """The :data:`COUNTS` of the complete rays: how many, how many marched any sample, their
    marched, kept and density-pass (``evaluated``; None: no pass) samples, and how many of them
    the pass saw only in part and that did not stop within it (so kept all); float, on the device."""
    ok = kept.complete
    n, k = marched.offsets.diff(), kept.offsets.diff()
    if evaluated is None:
        seen = cut = torch.zeros_like(ok.sum())
    else:
        e = evaluated.offsets.diff()
        seen, cut = (e * ok).sum(), ((k == n) & (e < n) & ok).sum()
    return torch.stack([ok.sum(), ((n > 0) & ok).sum(), (n * ok).sum(), (k * ok).sum(), seen,
                        cut]).float()


@dataclass
class RenderOutput:
    color: torch.Tensor  # (R, 3)
    opacity: torch.Tensor  # (R,)
    depth: torch.Tensor  # (R,) expected termination distance (0 where nothing is hit)
    n_samples: torch.Tensor  # samples evaluated by the field (0-dim, on the device)
    complete: torch.Tensor = None  # (R,) bool: the ray had all its samples (None: every ray)


def render_rays(field_fn, rays: ops.Rays, sampler, background,
                seed: int = 0, jitter: bool = True) -> RenderOutput:
    """Volume rendering of ``rays`` (differentiable through the field's outputs): ``sampler``'s
    samples (a sampler above, or an int: that many stratified samples per ray), the field
    ``field_fn(positions, directions) -> (sigma, rgb)`` at them, :func:`composite`."""
    if isinstance(sampler, int):
        sampler = StratifiedSampler(sampler)
    samples = sampler(rays, seed, jitter)
    sigma, rgb = field_fn(samples.positions, samples.directions)
    return composite(sigma, rgb, samples, rays, background, seed=seed, jitter=jitter)


def composite(sigma, rgb, samples: ops.Samples, rays: ops.Rays, background, seed: int = 0,
              jitter: bool = True) -> RenderOutput:
    """The colour, opacity and depth of ``rays`` from the field's ``sigma`` and ``rgb`` at their
    ``samples`` (differentiable in both).

    ``background``: a colour (3,) or (R, 3) behind the box, or a background model, a callable
    ``background(rays, seed=, jitter=) -> (R, 3)`` (``picawarp.nerf.background``): the box is
    composited on 0 and each ray's C_bg put behind it, C = C_box + (1 - A_box) C_bg,
    differentiable in both (the opacity and depth stay the box's).
    """
    model = callable(background)
    behind = sigma.new_zeros(3) if model else background
    out = ops.composite(sigma, rgb, samples.t, samples.delta, samples.offsets, behind)
    color = out.color
    if model:
        c_bg = background(rays, seed=seed, jitter=jitter).to(color.dtype)
        color = color + (1.0 - out.opacity)[:, None] * c_bg
    return RenderOutput(color, out.opacity, out.depth, samples.count, samples.complete)


@torch.no_grad()
def render_image(field_fn, c2w, intrinsics, height, width, box, sampler, background,
                 chunk: int = None, device=None, pixels=None, precision: str = "fp32") -> RenderOutput:
    """Render one full image (H, W) of the camera ``c2w`` (4, 4), ``chunk`` rays at a time
    (default: 4096 on the CPU, 65536 on a GPU, where small launches would dominate), on
    ``device`` (None: the field's, ``bridge.device_of``).
    ``pixels``: (H W, 2) the pinhole pixels to cast the rays through, row by row (a distorted
    camera's, ``picawarp.data.distortion.ray_pixels``); default the pixel centres.

    Samples are not jittered (bin centres, or steps from near + dt/2), so a render is
    deterministic. ``background``: as in :func:`render_rays`. ``precision``: the field's
    arithmetic (``field.compute_precision``): a field trained in bf16 renders in bf16 at a
    third of the CPU time of fp32, within 0.01 dB (docs/benchmarks.md, render precision).
    """
    device = bridge.device_of(field_fn) if device is None else torch.device(device)
    chunk = chunk or (1 << 16 if device.type == "cuda" else 4096)
    if pixels is None:
        v, u = torch.meshgrid(torch.arange(height, device=device), torch.arange(width, device=device),
                              indexing="ij")
        pixels = torch.stack([u.flatten(), v.flatten()], -1).float() + 0.5
    pixels = pixels.to(device)
    c2w = c2w.reshape(1, 4, 4).to(device)
    intrinsics = intrinsics.reshape(1, 4).to(device)
    background = background if callable(background) else background.to(device)
    parts = []
    with compute_precision(device, precision):
        for start in range(0, pixels.shape[0], chunk):
            px = pixels[start:start + chunk]
            cam = torch.zeros(px.shape[0], dtype=torch.int32, device=device)
            rays = ops.camera_rays(c2w, intrinsics, cam, px, box)
            parts.append(render_rays(field_fn, rays, sampler, background, jitter=False))
    color = torch.cat([p.color for p in parts]).reshape(height, width, 3)
    opacity = torch.cat([p.opacity for p in parts]).reshape(height, width)
    depth = torch.cat([p.depth for p in parts]).reshape(height, width)
    return RenderOutput(color, opacity, depth, torch.stack([p.n_samples for p in parts]).sum())


def background_color(name: str) -> torch.Tensor:
    return torch.ones(3) if name == "white" else torch.zeros(3)
