"""An occupancy grid over the scene box, kept up to date from the field's density.

Constants as instant-ngp and nerfacc use them: the grid is updated every ``update_every``
steps; during the first ``warmup_steps`` every cell is evaluated, afterwards a random quarter of
the cells and a random quarter of the occupied ones, each at a point jittered inside the cell:

    occ_c <- max(decay * occ_c, sigma(x_c) dt)        (decay = 0.95, dt the marching step)
    occupied_c = occ_c > min(mean(occ), threshold)    (threshold = 0.01)

and every cell where no cell would be occupied (an empty grid gives the field no samples to
learn from).

``sigma dt`` is the opacity a marching step would see, so a cell is skipped only where a step
through it would be (nearly) transparent. Marching then samples occupied cells only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from picawarp.warp_ops import ops


@dataclass
class OccupancyConfig:
    resolution: int = 128  # cells per axis
    update_every: int = 16  # steps between updates
    warmup_steps: int = 256  # steps during which every cell is evaluated
    decay: float = 0.95  # EMA decay of the per-cell occupancy
    threshold: float = 0.01  # opacity dt * sigma below which a cell is empty
    eval_chunk: int = 1 << 16  # points per field evaluation in an update


class OccupancyGrid:
    def __init__(self, box, config: OccupancyConfig, step_size: float, device):
        self.config = c = config
        self.device = torch.device(device)
        # the box twice: as Python floats for kernel arguments (reading a CUDA tensor's values
        # would make the host wait for the device), and on the device for tensor arithmetic
        self.bounds = tuple(tuple(float(v) for v in corner) for corner in box[:2])
        self.lo = torch.tensor(self.bounds[0], dtype=torch.float32, device=self.device)
        self.hi = torch.tensor(self.bounds[1], dtype=torch.float32, device=self.device)
        self.res = (c.resolution,) * 3
        self.n_cells = c.resolution**3
        # built once: a tensor made from host numbers is a host-to-device copy each time
        self.cell_size = torch.tensor(self.cell_extent, dtype=torch.float32, device=self.device)
        self.step_size = float(step_size)
        self.occupancy = torch.zeros(self.n_cells, device=self.device)
        self.occupied = torch.ones(self.n_cells, dtype=torch.uint8, device=self.device)  # all, until learnt

    @property
    def cell_extent(self) -> tuple:
        """The cell's size along each axis, as Python floats (no device read)."""
        return tuple((h - l) / r for l, h, r in zip(*self.bounds, self.res))

    def cell_points(self, cells: torch.Tensor, generator=None) -> torch.Tensor:
        """One point drawn uniformly inside each of ``cells`` (flat indices), kept 2^-10 of a
        cell off its faces: float32's rounding of lo + (ijk + u) * size could otherwise put a
        draw near u = 1 on the face it shares with the next cell."""
        r = self.config.resolution
        ijk = torch.stack([cells // (r * r), (cells // r) % r, cells % r], -1)  # x-major
        margin = 2.0 ** -10
        u = margin + (1.0 - 2.0 * margin) * torch.rand(cells.shape[0], 3, device=self.device,
                                                       generator=generator)
        return self.lo + (ijk.float() + u) * self.cell_size

    def cells_to_update(self, step: int, generator=None) -> torch.Tensor:
        if step < self.config.warmup_steps:
            return torch.arange(self.n_cells, device=self.device)
        n = self.n_cells // 4
        uniform = torch.randint(0, self.n_cells, (n,), device=self.device, generator=generator)
        return torch.cat([uniform, self._random_occupied(n, uniform, generator)])

    def _random_occupied(self, n: int, fallback: torch.Tensor, generator=None) -> torch.Tensor:
        """n occupied cells drawn uniformly with replacement (``fallback`` where none is),
        without a host sync: the k-th occupied cell, k uniform in [0, #occupied), is the first
        cell whose running count of occupied cells exceeds k."""
        running = torch.cumsum(self.occupied, 0, dtype=torch.int64)
        total = running[-1]
        k = (torch.rand(n, device=self.device, generator=generator) * total).long()
        k = torch.minimum(k, (total - 1).clamp(min=0))  # rand can round up to 1.0 in float32
        picked = torch.searchsorted(running, k, right=True)
        return torch.where(total > 0, picked, fallback)

    @torch.no_grad()
    def update(self, sigma_fn, step: int, generator=None) -> None:
        """Re-estimate the occupancy of some cells from ``sigma_fn`` (points (N, 3) -> (N,))."""
        cells = self.cells_to_update(step, generator)
        opacity = torch.empty(cells.shape[0], device=self.device)
        for start in range(0, cells.shape[0], self.config.eval_chunk):
            part = cells[start:start + self.config.eval_chunk]
            opacity[start:start + part.shape[0]] = sigma_fn(self.cell_points(part, generator)) * self.step_size
        # a cell drawn more than once keeps the largest of its draws (instant-NGP's atomic
        # max): assigning through repeated indices would let any of them win, by thread timing
        self.occupancy[cells] = self.occupancy[cells] * self.config.decay  # repeats: one value
        self.occupancy.scatter_reduce_(0, cells, opacity, reduce="amax")
        threshold = torch.clamp(self.occupancy.mean(), max=self.config.threshold)
        occupied = self.occupancy > threshold
        # never an empty grid: rays through it would get no samples and the field no gradient,
        # so it could never learn anything back; with no density anywhere, march everywhere
        self.occupied = (occupied | ~occupied.any()).to(torch.uint8)

    def occupied_fraction(self) -> float:
        return self.occupied.float().mean().item()

    def maybe_update(self, sigma_fn, step: int, generator=None) -> bool:
        if step % self.config.update_every != 0:
            return False
        self.update(sigma_fn, step, generator)
        return True

    @property
    def stop_margin(self) -> int:
        """Marching steps across a cell's diagonal: how many samples a ray keeps past where the
        grid's transmittance falls below the threshold, so that a surface anywhere in the first
        cell the grid calls opaque (its value is the max over the cell) is kept."""
        return math.ceil(math.sqrt(sum(e * e for e in self.cell_extent)) / self.step_size)

    def march(self, rays: ops.Rays, seed: int = 0, jitter: bool = True,
              capacity: int = None, min_transmittance: float = 0.0) -> ops.Samples:
        """Samples in the occupied cells; with ``min_transmittance`` > 0, each ray stops
        :attr:`stop_margin` samples after its transmittance by the grid's own estimate
        (``occupancy``, sigma dt a cell) falls below it: early termination with no density pass."""
        return ops.march_rays(rays, self.occupied, *self.bounds, self.res, self.step_size,
                              seed=seed, jitter=jitter, capacity=capacity, opacity=self.occupancy,
                              min_transmittance=min_transmittance, margin=self.stop_margin)

    def state_dict(self) -> dict:
        return {"occupancy": self.occupancy.cpu(), "occupied": self.occupied.cpu()}

    def load_state_dict(self, state: dict) -> None:
        self.occupancy = state["occupancy"].to(self.device)
        self.occupied = state["occupied"].to(self.device)
