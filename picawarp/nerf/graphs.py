"""The field's training passes replayed as CUDA graphs.

On a GPU a training step of this MLP is bound by the host, not the device: eager PyTorch
launches ~250 kernels a step, one at a time from Python (an H100 profile: 17 ms of host time
against 3.9 ms of GPU time at 65,536 samples). The occupancy sampler's buffers have fixed sizes
(see ``render.BatchPlanner``), so each pass has a recurring shape and can be captured once and
replayed as one launch:

- ``graphs(x, d)``: the training forward and backward (``torch.cuda.make_graphed_callables``),
  one graph per batch size and precision;
- ``graphs.sigma(x)``: a no-grad density pass (early termination, grid updates), one graph per
  batch size and precision, sharing one memory pool (``density_graphs=False``: run eagerly).
  They are captured without ``torch.cuda.graph``'s ``empty_cache``: emptying the allocator's
  cache at each of a run's 5-9 captures would make the next steps allocate from the driver
  again.

The graphs read the field's parameters in place, so optimizer steps are seen by every replay.
Autocast must run with ``cache_enabled=False`` (``field.compute_precision`` does).

``compile=True`` (the ``compile`` setting of ``--config``) captures the passes as ``torch.compile`` builds
them: Inductor fuses the encoding's and the layers' elementwise work (H100, 2^18 samples: a
training pass of 3.4 ms against 4.4, a density pass of 1.5 x 2^18 in 1.2 ms against 1.7). They
are compiled on first use, 8 s with Inductor's cache warm and 19 s cold; the density pass with
dynamic batch sizes, so that one build serves every buffer size.
"""

from __future__ import annotations

import importlib.util
import time
import warnings
from contextlib import contextmanager

import torch
from torch import nn


def compile_available() -> bool:
    """Whether ``compile=True`` can work here: torch.compile builds CUDA code with Triton."""
    return importlib.util.find_spec("triton") is not None


class _TrainingPass(nn.Module):
    """The field's (sigma, rgb) forward as a module of its own, so that graphing it leaves the
    field's own ``forward`` (rendering, other batch sizes) untouched."""

    def __init__(self, field: nn.Module):
        super().__init__()
        self.field = field

    def forward(self, x, d):
        return self.field(x, d)


class GraphedField:
    """Callable like the field (``(x, d) -> (sigma, rgb)`` and ``.sigma(x)``) on CUDA tensors,
    each distinct batch shape captured as a CUDA graph on first use (``max_graphs`` per kind;
    beyond that, shapes run eagerly; ``density_graphs=False``: density passes always run
    eagerly)."""

    def __init__(self, field: nn.Module, max_graphs: int = 16, warmup: int = 3,
                 compile: bool = False, density_graphs: bool = True):
        self.field = field
        self.max_graphs, self.warmup = max_graphs, warmup
        self.density_graphs = density_graphs
        self.compile = compile
        self._compiled_sigma = None
        self._training = {}  # (n, autocast dtype or None) -> graphed callable
        self._density = {}  # same key -> (graph, static x, static sigma)
        self._pool = self._stream = None  # the density graphs' memory pool and capture stream
        self.capture_seconds = 0.0  # host time spent capturing (warm-ups included), all kinds

    @contextmanager
    def _timed_capture(self):
        torch.cuda.synchronize()  # captures sync anyway: the wait for queued work is not counted
        start = time.perf_counter()
        yield
        torch.cuda.synchronize()
        self.capture_seconds += time.perf_counter() - start

    @staticmethod
    def _key(x: torch.Tensor):
        dtype = torch.get_autocast_dtype("cuda") if torch.is_autocast_enabled("cuda") else None
        return x.shape[0], dtype

    def __call__(self, x: torch.Tensor, d: torch.Tensor):
        key = self._key(x)
        graphed = self._training.get(key)
        if graphed is None:
            if len(self._training) >= self.max_graphs or not torch.is_grad_enabled():
                return self.field(x, d)
            module = _TrainingPass(self.field)
            with warnings.catch_warnings(), self._timed_capture():
                # raised once, by torch's own warm-up backward on its side stream (H100, torch
                # 2.11: no training step after the capture raises it)
                warnings.filterwarnings("ignore", message="The AccumulateGrad node's stream")
                graphed = torch.cuda.make_graphed_callables(
                    torch.compile(module) if self.compile else module,
                    (x.detach().clone(), d.detach().clone()),
                    num_warmup_iters=self.warmup)
            self._training[key] = graphed
        return graphed(x.contiguous(), d.contiguous())

    def captured(self) -> dict:
        """How many graphs have been captured so far, of each kind."""
        return {"training": len(self._training), "density": len(self._density)}

    @torch.no_grad()
    def sigma(self, x: torch.Tensor) -> torch.Tensor:
        key = self._key(x)
        entry = self._density.get(key)
        if entry is None:
            if not self.density_graphs or len(self._density) >= self.max_graphs:
                return self.field.sigma(x)
            with self._timed_capture():
                entry = self._density[key] = self._capture_density(x)
        graph, static_x, static_sigma = entry
        static_x.copy_(x)
        graph.replay()
        return static_sigma.clone()  # the next replay overwrites the static output

    def _sigma_fn(self):
        if not self.compile:
            return self.field.sigma
        if self._compiled_sigma is None:
            self._compiled_sigma = torch.compile(self.field.sigma, dynamic=True)
        return self._compiled_sigma

    def _capture_density(self, x: torch.Tensor):
        if self._pool is None:
            self._pool, self._stream = torch.cuda.graph_pool_handle(), torch.cuda.Stream()
        sigma = self._sigma_fn()
        static_x = x.detach().clone()
        side = self._stream  # one stream for every capture that shares the pool
        side.wait_stream(torch.cuda.current_stream())
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.stream(side):
            for _ in range(self.warmup):  # warm-up (cuBLAS handles, autotuning) off the capture
                sigma(static_x)
            graph.capture_begin(self._pool)  # torch.cuda.graph, less its sync and empty_cache
            try:
                static_sigma = sigma(static_x)
            finally:
                graph.capture_end()
        torch.cuda.current_stream().wait_stream(side)
        return graph, static_x, static_sigma
