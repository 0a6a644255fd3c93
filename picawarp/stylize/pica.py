"""PicaNeRF's cubeness loss L_n over a grid of jittered samples, in memory bounded by a chunk.

    L_n = sum over the G^3 cells c of [-W/2, W/2]^3 of  |n(p_c)|_1 (W/G)^3,
    n = grad sigma / |grad sigma| where |grad sigma| > s, else 0,

with p_c drawn uniformly inside cell c afresh at every step (``kernels/grid.py``), and the
threshold s a fixed number or ``"mean"``: the mean of |grad sigma(p_c)| over the grid at that step.

The original PicaNeRF listing computes that mean as ``torch.norm(grad)`` of the whole (N, 3)
matrix, i.e. one Frobenius norm of all the gradients (sqrt(N) times their RMS, not a mean of
norms), and then compares each row's norm against it. What it meant is the per-cell mean
(1/N) sum_c |grad sigma(p_c)|, and that is what is implemented here.

grad sigma comes one of two ways (``CubenessConfig.mode``):

- ``"fd"``: central differences. A Warp kernel builds the stencil p_c +- h e_k (6 points a
  cell), the field evaluates sigma there (the position branch only), a Warp kernel assembles
  g_k = (sigma(p + h e_k) - sigma(p - h e_k)) / 2h, and the threshold/normalize/L1 kernel gives
  each cell's term. Both kernels have explicit backward kernels; torch finishes through the MLP
  with ordinary first-order autograd (no double backward).
- ``"autograd"``: g = torch.autograd.grad(sigma(p), p, create_graph=True), then the same
  threshold/normalize/L1 kernel; the backward runs torch's double backward through the MLP.

Memory. L_n is a sum over cells, so :func:`cubeness_loss_backward` runs forward and backward
chunk by chunk and lets the parameter gradients accumulate in ``.grad``: peak memory is set by
``chunk`` (cells), not by G. The ``"mean"`` threshold must be known before the first chunk, so
it costs a first pass over the grid without a parameter graph: in ``fd`` mode 6 G^3 sigma
evaluations under no_grad, in ``autograd`` mode G^3 sigma evaluations and one first-order
backward to the points. Measured on the CPU (G = 24, 8x128 MLP, one thread) that pass took
35% (fd) and 33% (autograd) of the time of the fixed-threshold pass; its memory is one chunk's
forward, less than the loss pass. A fixed threshold skips it.

Chunk size (benchmarks/grid_memory.py, 8x128 softplus MLP, one pass at any G): with the
default 8192 cells the CPU peak was ~270 MiB (autograd) and ~700 MiB (fd: 6 points a cell);
on an H100, 131072 cells took 1.4 GiB (autograd) and 4.5 GiB (fd), and G = 512 ran in 15 s and
35 s. On a GPU a small chunk underfills the card (G = 128: 0.26 s chunked against 0.15 s for
the unchunked graph of 23 GiB), so pick the largest chunk that the memory allows there.

Empty space (``occupancy=``, the trainer's ``--grid-cells occupied``). Where the occupancy grid of
the occupancy sampler says a cell is empty, the density is (nearly) zero, so |grad sigma| <= s
and the cell's term is 0. Given that grid, the passes evaluate only the cells near occupied ones
(``kernels/grid.py: near_occupied``), with the same samples p_c as the full pass: the cost then
follows the occupied volume, not G^3.

The step h (``fd_step``) defaults to half a cell, h = 0.5 W/G: the stencil then spans one cell
(2h = W/G), so fd measures the gradient at the resolution the grid samples the field at. A
smaller h resolves positional-encoding wiggles finer than the grid, which L_n should not chase,
and loses float32 digits (rounding error ~ 1e-7 sigma / h); a larger one blurs across cells.
The truncation error is h^2/6 |sigma'''| (tested to fall as h^2).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
import warp as wp
from torch.autograd.function import once_differentiable

from picawarp.checks import UserError
from picawarp.kernels import cubeness as cubeness_kernels
from picawarp.kernels import grid as grid_kernels
from picawarp.warp_ops import bridge

view = bridge.launch_arg  # kernel arguments only

MODES = ("fd", "autograd")
FD_STEP_CELLS = 0.5  # default h in cells
MAX_GRID = 1290  # cell indices c < G^3 are int32 in the kernels
STENCIL_POINTS = 6


@dataclass
class CubenessConfig:
    """Options of the cubeness loss; invalid values raise :class:`picawarp.cli.UserError`."""

    grid: int = 64  # G: cells per axis
    width: float = 3.0  # W: the grid covers [-W/2, W/2]^3
    threshold: float | str = "mean"  # s: a number >= 0, or "mean" (mean |grad sigma| this step)
    mode: str = "fd"  # "fd" (central differences) or "autograd" (double backward)
    fd_step: float | None = None  # h; None: FD_STEP_CELLS * W / G
    chunk: int = 8192  # cells per forward/backward chunk (fd: a third of them, pass_chunk)
    seed: int = 0  # with the step, seeds the jitter of the samples

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        _check_int("grid (G)", self.grid, 1, MAX_GRID)
        _check_positive("grid width (W)", self.width)
        if isinstance(self.threshold, str):
            if self.threshold != "mean":
                raise UserError(f"gradient threshold must be a number >= 0 or 'mean', not {self.threshold!r}")
        else:
            _check_finite("gradient threshold", self.threshold)
            if self.threshold < 0:
                raise UserError(f"gradient threshold must be >= 0 or 'mean', not {self.threshold!r}")
        if self.mode not in MODES:
            raise UserError(f"gradient mode must be one of {', '.join(MODES)}, not {self.mode!r}")
        if self.fd_step is not None:
            _check_positive("fd step", self.fd_step)
        _check_int("grid chunk", self.chunk, 1, None)
        _check_int("seed", self.seed, None, None)

    @property
    def pass_chunk(self) -> int:
        """Cells a chunk of a pass evaluates: ``chunk``, or in fd mode a third of it. fd's graph
        holds the activations of 6 stencil points a cell, autograd's the double-backward graph
        of one point: at 8192 cells the fd pass peaked at 559 MiB against autograd's 215 on
        the CPU (benchmarks/grid_memory.py), so a third of the cells keeps fd within autograd's
        memory."""
        return max(1, self.chunk // FD_CHUNK_DIVISOR) if self.mode == "fd" else self.chunk

    @property
    def cells(self) -> int:
        return self.grid**3

    @property
    def cell_size(self) -> float:
        return self.width / self.grid

    @property
    def volume(self) -> float:
        """(W/G)^3, the weight of each cell's term."""
        return self.cell_size**3

    @property
    def step_h(self) -> float:
        return FD_STEP_CELLS * self.cell_size if self.fd_step is None else float(self.fd_step)

    def to_dict(self) -> dict:
        return asdict(self)


def _check_int(name, value, lo, hi):
    if isinstance(value, bool) or not isinstance(value, int):
        raise UserError(f"{name} must be an integer, not {value!r}")
    if lo is not None and value < lo:
        raise UserError(f"{name} must be >= {lo}, not {value}")
    if hi is not None and value > hi:
        raise UserError(f"{name} must be <= {hi}, not {value}")


def _check_finite(name, value):
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise UserError(f"{name} must be a finite number, not {value!r}")


def _check_positive(name, value):
    _check_finite(name, value)
    if value <= 0:
        raise UserError(f"{name} must be positive, not {value!r}")


def step_seed(seed: int, step: int) -> int:
    """A 31-bit RNG seed of (seed, step): a new jitter every step (splitmix-style mixing)."""
    x = (int(seed) * 0x9E3779B97F4A7C15 + int(step) * 0xBF58476D1CE4E5B9 + 0x94D049BB133111EB) & (2**64 - 1)
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & (2**64 - 1)
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & (2**64 - 1)
    return (x ^ (x >> 31)) & 0x7FFFFFFF


def _scalar(x: float, like: torch.Tensor):
    """A Warp scalar of ``like``'s dtype (a bare Python float would pick the float32 overload)."""
    return (wp.float64 if like.dtype == torch.float64 else wp.float32)(float(x))


def _eps(dtype: torch.dtype) -> float:
    """|g| <= eps counts as empty: sqrt(smallest normal), so 1/|g| stays finite."""
    return math.sqrt(torch.finfo(dtype).tiny)


# ---- the kernels as torch functions --------------------------------------------------------

def cell_samples(config: CubenessConfig, start: int, n: int, step: int = 0, *,
                 device="cpu", dtype=torch.float32) -> torch.Tensor:
    """(n, 3) jittered samples p_c of cells start .. start + n - 1 (no gradient)."""
    if start < 0 or start + n > config.cells:
        raise ValueError(f"cells {start}..{start + n} outside the grid of {config.cells}")
    cells = torch.arange(start, start + n, device=device, dtype=torch.int32)
    return samples_of_cells(config, cells, step, dtype=dtype)


def samples_of_cells(config: CubenessConfig, cells: torch.Tensor, step: int = 0, *,
                     dtype=torch.float32) -> torch.Tensor:
    """(n, 3) jittered samples p_c of the cells ``cells`` (int32 indices; no gradient): the same
    point for a cell whichever other cells it is drawn with."""
    p = torch.empty(cells.shape[0], 3, device=cells.device, dtype=dtype)
    bridge.launch(grid_kernels.cell_samples, cells.shape[0],
                  [view(cells), int(config.grid), _scalar(config.width, p), step_seed(config.seed, step), view(p)], p)
    return p


def occupancy_margin(config: CubenessConfig, occupancy) -> float:
    """How far outside its cell a cubeness cell may still see an occupied one and count: the fd
    stencil's reach h, plus one occupancy cell (density that grew since the grid's last update,
    and cells the grid's one jittered sample per update missed)."""
    reach = config.step_h if config.mode == "fd" else 0.0
    return reach + max(occupancy.cell_extent)


def _occupied_counts(occupancy) -> torch.Tensor:
    """(R+1)^3 int32 summed-area table S[i, j, k] = occupied cells with index < (i, j, k)."""
    occupied = occupancy.occupied.reshape(occupancy.res).to(torch.int32)
    counts = torch.zeros(tuple(r + 1 for r in occupancy.res), dtype=torch.int32, device=occupied.device)
    counts[1:, 1:, 1:] = occupied.cumsum(0, dtype=torch.int32).cumsum(1, dtype=torch.int32).cumsum(
        2, dtype=torch.int32)
    return counts


def cells_near_occupied(config: CubenessConfig, occupancy, start: int, n: int,
                        counts: torch.Tensor = None) -> torch.Tensor:
    """(n,) uint8: 1 for the cells start .. start + n - 1 whose extent, grown by
    :func:`occupancy_margin`, meets a cell that ``occupancy`` (an ``OccupancyGrid``) marks
    occupied. Cells elsewhere, outside the grid's box included, are empty space."""
    counts = _occupied_counts(occupancy) if counts is None else counts
    near = torch.empty(n, dtype=torch.uint8, device=counts.device)
    inv_cell = [1.0 / c for c in occupancy.cell_extent]
    bridge.launch(grid_kernels.near_occupied, n,
                  [int(start), int(config.grid), float(config.width), occupancy_margin(config, occupancy),
                   view(counts), wp.vec3(*occupancy.bounds[0]), wp.vec3(*inv_cell), view(near)], near)
    return near


def stencil_points(p: torch.Tensor, h: float) -> torch.Tensor:
    """(6n, 3): p_c + h e_k at row 6c + 2k and p_c - h e_k at row 6c + 2k + 1 (no gradient)."""
    p = p.detach().contiguous()
    q = torch.empty(STENCIL_POINTS * p.shape[0], 3, device=p.device, dtype=p.dtype)
    bridge.launch(grid_kernels.stencil, (p.shape[0], 3), [view(p), _scalar(h, p), view(q)], p)
    return q


class _FDGradient(torch.autograd.Function):
    """g_k = (sigma[6c + 2k] - sigma[6c + 2k + 1]) / 2h, and its transpose as the backward."""

    @staticmethod
    def forward(ctx, sigma, h):
        sigma = sigma.detach().contiguous()
        n = sigma.shape[0] // STENCIL_POINTS
        g = torch.empty(n, 3, device=sigma.device, dtype=sigma.dtype)
        bridge.launch(grid_kernels.fd_gradient, (n, 3), [view(sigma), _scalar(h, sigma), view(g)], sigma)
        ctx.h, ctx.n = float(h), sigma.shape[0]
        return g

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_g):
        grad_g = grad_g.contiguous()
        grad_sigma = torch.empty(ctx.n, device=grad_g.device, dtype=grad_g.dtype)
        bridge.launch(grid_kernels.fd_gradient_backward, (grad_g.shape[0], 3),
                      [view(grad_g), _scalar(ctx.h, grad_g), view(grad_sigma)], grad_g)
        return grad_sigma, None


class _Cubeness(torch.autograd.Function):
    """l_c = v |g_c / |g_c||_1 where |g_c| > s, else 0 (see kernels/cubeness.py)."""

    @staticmethod
    def forward(ctx, g, threshold, volume):
        g = g.detach().contiguous()
        threshold = threshold.detach().to(device=g.device, dtype=g.dtype).reshape(1).contiguous()
        l = torch.empty(g.shape[0], device=g.device, dtype=g.dtype)
        eps = _eps(g.dtype)
        bridge.launch(cubeness_kernels.cubeness_forward, g.shape[0],
                      [view(g), view(threshold), _scalar(eps, g), _scalar(volume, g), view(l)], g)
        ctx.save_for_backward(g, threshold)
        ctx.volume, ctx.eps = float(volume), eps
        return l

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_l):
        g, threshold = ctx.saved_tensors
        grad_l = grad_l.contiguous()  # from .sum(): an expanded stride-0 tensor
        grad_g = torch.empty_like(g)
        bridge.launch(cubeness_kernels.cubeness_backward, g.shape[0],
                      [view(g), view(threshold), _scalar(ctx.eps, g), _scalar(ctx.volume, g), view(grad_l), view(grad_g)], g)
        return grad_g, None, None


def fd_gradient(sigma: torch.Tensor, h: float) -> torch.Tensor:
    """(n, 3) central-difference gradients from sigma (6n,) at :func:`stencil_points`."""
    return _FDGradient.apply(sigma, h)


def cubeness_terms(g: torch.Tensor, threshold, volume: float) -> torch.Tensor:
    """(n,) per-cell terms v |n|_1 of gradients g (n, 3); differentiable in g (first order)."""
    threshold = torch.as_tensor(threshold, device=g.device, dtype=g.dtype)
    return _Cubeness.apply(g, threshold, volume)


# ---- grid passes ---------------------------------------------------------------------------

def density_gradients(field, p: torch.Tensor, config: CubenessConfig, create_graph: bool = True) -> torch.Tensor:
    """grad sigma (n, 3) at points p (n, 3), by ``config.mode``.

    ``create_graph=True`` keeps the graph to the field's parameters (the loss pass);
    ``False`` gives a detached gradient and never touches any ``.grad`` (the ``mean`` pass).
    """
    if config.mode == "fd":
        h = config.step_h
        with torch.set_grad_enabled(create_graph and torch.is_grad_enabled()):
            return fd_gradient(field.sigma(stencil_points(p, h)), h)
    with torch.enable_grad():
        x = p.detach().requires_grad_(True)
        sigma = field.sigma(x)
        (g,) = torch.autograd.grad(sigma.sum(), x, create_graph=create_graph)
    return g if create_graph else g.detach()


FD_CHUNK_DIVISOR = 3  # CubenessConfig.pass_chunk
SCAN_CHUNKS = 16  # cells tested against the occupancy grid at a time, in chunks


def _cell_chunks(config: CubenessConfig, device, occupancy=None):
    """The cells a pass evaluates, as int32 index tensors of at most ``config.pass_chunk`` cells:
    all of them, or (``occupancy``: an ``OccupancyGrid``) those near its occupied cells, found
    ``SCAN_CHUNKS`` chunks at a time (memory stays bounded by the chunk, not by G)."""
    chunk = config.pass_chunk
    if occupancy is None:
        for start in range(0, config.cells, chunk):
            n = min(chunk, config.cells - start)
            yield torch.arange(start, start + n, device=device, dtype=torch.int32)
        return
    counts = _occupied_counts(occupancy)
    block = SCAN_CHUNKS * chunk
    for start in range(0, config.cells, block):
        near = cells_near_occupied(config, occupancy, start, min(block, config.cells - start), counts)
        cells = (torch.nonzero(near).flatten() + start).to(device=device, dtype=torch.int32)
        for i in range(0, cells.shape[0], chunk):
            yield cells[i:i + chunk]


def _dtype_device(field, dtype, device):
    tensors = []
    if hasattr(field, "parameters"):
        tensors += list(field.parameters())
    if hasattr(field, "buffers"):
        tensors += list(field.buffers())
    if tensors:
        dtype = dtype or tensors[0].dtype
        device = device or tensors[0].device
    return dtype or torch.float32, torch.device(device or "cpu")


def grid_threshold(field, config: CubenessConfig, step: int = 0, *, dtype=None, device=None,
                   occupancy=None) -> torch.Tensor:
    """s of this step as a (1,) tensor: the fixed value, or the mean |grad sigma| over the grid.

    The mean is a chunked pass without a parameter graph (cost: see the module docstring); it
    adds nothing to any ``.grad``. With ``occupancy`` the cells of empty space are not evaluated
    and count as |grad sigma| = 0 (the mean stays one over all G^3 cells).
    """
    dtype, device = _dtype_device(field, dtype, device)
    if config.threshold != "mean":
        return torch.tensor([float(config.threshold)], device=device, dtype=dtype)
    total = torch.zeros((), device=device, dtype=torch.float64)
    for cells in _cell_chunks(config, device, occupancy):
        g = density_gradients(field, samples_of_cells(config, cells, step, dtype=dtype), config,
                              create_graph=False)
        total += torch.linalg.vector_norm(g, dim=1).sum(dtype=torch.float64)
    return (total / config.cells).to(dtype).reshape(1)


def _chunk_loss(field, config, cells, step, threshold, dtype) -> torch.Tensor:
    """sum of the terms of the cells ``cells``, with the graph to the parameters."""
    p = samples_of_cells(config, cells, step, dtype=dtype)
    g = density_gradients(field, p, config, create_graph=True)
    return cubeness_terms(g, threshold, config.volume).sum()


def cubeness_loss(field, config: CubenessConfig, step: int = 0, *, dtype=None, device=None,
                  occupancy=None) -> torch.Tensor:
    """L_n of the whole grid as one differentiable graph: for small G and for tests.

    Memory grows with G^3; training uses :func:`cubeness_loss_backward`. ``occupancy``: as there.
    """
    config.validate()
    dtype, device = _dtype_device(field, dtype, device)
    threshold = grid_threshold(field, config, step, dtype=dtype, device=device, occupancy=occupancy)
    none = torch.zeros(0, dtype=torch.int32, device=device)  # with occupancy, maybe no cell at all
    cells = torch.cat([none, *_cell_chunks(config, device, occupancy)])
    return _chunk_loss(field, config, cells, step, threshold, dtype)


def cubeness_loss_backward(field, config: CubenessConfig, step: int = 0, weight: float = 1.0, *,
                           dtype=None, device=None, occupancy=None) -> torch.Tensor:
    """Add weight * dL_n/dtheta to the ``.grad`` of the field's parameters; return L_n.

    The grid is processed ``config.pass_chunk`` cells at a time, each chunk's forward followed at once
    by the backward of weight * L_chunk, so peak memory is set by the chunk, not by G. Gradients
    ACCUMULATE into ``.grad`` like any ``.backward()``: the caller zeroes them before the step
    (``optimizer.zero_grad()``), may add other losses' backward before or after, then calls
    ``optimizer.step()``. Returns L_n (unweighted) as a detached 0-dim tensor on the field's
    device. Same samples and value as :func:`cubeness_loss` for the same step.

    ``occupancy`` (an ``OccupancyGrid`` over the scene): evaluate only the cells near the cells
    it marks occupied (:func:`cells_near_occupied`). Elsewhere the density is (nearly) zero, so
    grad sigma is below any threshold and a cell's term is 0: skipping them changes L_n only by
    what density the grid has not seen yet, and costs the pass in proportion to the occupied
    space instead of G^3 (finding the cells reads one count a chunk back to the host).
    """
    config.validate()
    if isinstance(weight, bool) or not isinstance(weight, (int, float)) or not math.isfinite(weight) or weight < 0:
        raise UserError(f"cubeness weight (lambda) must be a finite number >= 0, not {weight!r}")
    dtype, device = _dtype_device(field, dtype, device)
    threshold = grid_threshold(field, config, step, dtype=dtype, device=device, occupancy=occupancy)
    total = torch.zeros((), device=device, dtype=torch.float64)
    for cells in _cell_chunks(config, device, occupancy):
        loss = _chunk_loss(field, config, cells, step, threshold, dtype)
        if weight > 0 and loss.requires_grad:
            (float(weight) * loss).backward()
        total += loss.detach()
    return total.to(dtype)


@dataclass
class CubenessRegularizer:
    """The original method as stage 2's regularizer (``train.trainer.Trainer(regularizer=)``):
    at every ``every``-th step, weight * L_n's gradient added to the field's (``use_occupancy``:
    only the cells near those the trainer's occupancy grid marks occupied); returns L_n."""

    config: CubenessConfig
    weight: float
    every: int = 1
    use_occupancy: bool = True

    def __call__(self, field, step: int, grid=None):
        if step % self.every:
            return None
        return cubeness_loss_backward(field, self.config, step, weight=self.weight,
                                      occupancy=grid if self.use_occupancy else None)


__all__ = [
    "CubenessRegularizer",
    "CubenessConfig", "MODES", "FD_STEP_CELLS", "step_seed",
    "cell_samples", "samples_of_cells", "cells_near_occupied", "occupancy_margin", "stencil_points",
    "fd_gradient", "cubeness_terms", "density_gradients",
    "grid_threshold", "cubeness_loss", "cubeness_loss_backward",
]
