"""Where a run's samples come from, built from its resolved configuration: the occupancy grid,
the sampler (with its early termination chosen here, once) and the batch planner that sizes a
training batch's buffers. The trainer builds them to train, a checkpoint to render."""

from __future__ import annotations

import math

import torch

from picawarp.nerf.occupancy import OccupancyConfig, OccupancyGrid
from picawarp.nerf.planner import BatchPlanner
from picawarp.nerf.render import OccupancySampler, StratifiedSampler
from picawarp.train.config import TrainConfig


def make_grid(cfg: TrainConfig, box, device: torch.device, state: dict = None) -> OccupancyGrid:
    """The occupancy grid of the occupancy sampler (``cfg`` resolved) over ``box``; its marching
    step is the box diagonal / --march-steps. ``state``: a checkpoint's grid (its resolution
    wins), else every cell is occupied."""
    step = math.dist(box[0], box[1]) / cfg.march_steps
    chunk = 1 << 18 if device.type == "cuda" else 1 << 16  # points per density pass of an update
    resolution = cfg.occ_res if state is None else round(state["occupied"].numel() ** (1 / 3))
    grid_config = OccupancyConfig(resolution=resolution, eval_chunk=chunk,
                                  warmup_steps=cfg.occ_warmup, update_every=cfg.occ_update_every)
    grid = OccupancyGrid(box, grid_config, step, device)
    if state is not None:
        grid.load_state_dict(state)
    return grid


def make_sampler(cfg: TrainConfig, sigma_fn, grid: OccupancyGrid = None):
    """The sampler of ``cfg`` (resolved): without a ``grid``, --samples stratified samples a ray;
    with one, its occupied cells, rays stopped at transmittance --early-stop (by ``sigma_fn``,
    points -> density, in renders; in training batches as early_stop_from says)."""
    if grid is None:
        return StratifiedSampler(cfg.samples)
    return OccupancySampler(grid, sigma_fn, cfg.early_stop, stop_by=cfg.early_stop_from or "field")


def make_planner(cfg: TrainConfig, device: torch.device, sampler: OccupancySampler) -> BatchPlanner:
    """Rays and sample buffers of ``sampler``'s training batches for ``cfg.batch_samples`` kept
    samples (``cfg`` resolved); a ray marches at most --march-steps + 1 samples."""
    buffers = (dict(multiple=8192, buckets_per_octave=4) if device.type == "cuda"  # few distinct
               else dict(multiple=1024))  # buffer sizes on CUDA: each is a CUDA graph to capture
    return BatchPlanner(cfg.batch_samples, cfg.march_steps + 1, cfg.rays,
                        prefix_factor=cfg.early_stop_prefix, density_pass=sampler.density_pass,
                        **buffers)
