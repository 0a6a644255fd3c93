"""The occupancy sampler's batch planner: rays per batch and fixed-size sample buffers, adapted
from the counts of past batches without a host sync in a step, and where early termination's
density pass runs."""

from __future__ import annotations

import math

import torch

from picawarp.nerf.render import SampleBudget

# Early termination costs a no-grad density pass over every marched sample, about a quarter of
# what training on a sample costs (forward only, position branch only; H100 bf16: 0.26, 0.21 with
# the fused layers). So it pays only while it drops a good share of the samples: per marched
# sample, c_density + kept/marched c_train has to stay under c_train. Early in training (density
# still thin) and in scenes seen through loose grids it drops almost nothing (bunny 100x100, CPU:
# 48 of 48 samples a ray kept at first, 18.9 of 19.3 after 600 steps), while the pass is a
# quarter of the step.
EARLY_STOP_PAYS_BELOW = 0.7  # kept / marched under which the density pass is worth its cost


EARLY_STOP_PROBE_EVERY = 4  # while it is off: adaptations before one window measures it again


DENSITY_PASS_COST = 0.25  # of the density pass on a sample, relative to training on it


# The density pass need not see every marched sample: most rays stop within their first few.
# Seeing each ray's first F x (samples a ray that marched any keeps) only, a ray that does not
# stop within them keeps all it marched. benchmarks/studies/early_stop_prefix.py, a trained bunny
# field, rays through its 400x400 views, 128^3 grid, 400 steps, 1e-2: 15.6 kept a ray that
# marched any, of 23.9 marched a ray; with F = 2 (K = 32) the density pass saw 9.1 samples a
# ray and the batch held 5.3 instead of 4.9: 30% less work on samples (K = 24: 27%, 48: 25%).
EARLY_STOP_PREFIX = 2.0


MIN_PREFIX = 16


# A ray that does not stop within the prefix costs all of its marched samples in the batch; if
# more than this share of the rays that marched any did so, the next prefix is twice as long.
MAX_CUT_SHORT = 0.05


def density_prefix(samples_a_ray: float) -> int:
    """The prefix K for a density pass meant to see ``samples_a_ray`` samples of each ray: at
    least :data:`MIN_PREFIX`, rounded up to a multiple of 8."""
    return -(-max(MIN_PREFIX, math.ceil(samples_a_ray)) // 8) * 8


class BatchPlanner:
    """Rays per batch and the sample buffers of the occupancy sampler, adapted so that a batch
    keeps about ``target`` samples (nerfacc's rule) while the buffers keep fixed sizes between
    adaptations: no step reads a count back from the device.

    Statistics of the complete rays accumulate on the device; :meth:`adapt` reads them (one host
    sync) after 1, 2, 4, 8 and 16 steps, then every ``every`` steps, and sets
    rays = fill * target / (batch samples per ray),  marched buffer = slack * rays * (marched per ray),
    the buffer rounded up to a multiple of ``multiple`` (and, with ``buckets_per_octave`` b, to
    one of b sizes per power of two, so that few sizes recur).

    It also decides whether the next window of steps runs early termination: only while that
    keeps under ``early_stop_below`` of the marched samples, counting the density pass's
    samples at :data:`DENSITY_PASS_COST` beyond those of a pass over every marched one (measured
    in the last window that ran it; while it is off, one window in ``probe_every`` runs it to
    measure again; never with ``density_pass=False``, that of a sampler without one:
    ``OccupancySampler.density_pass``). With ``prefix_factor`` F > 0 the density pass sees each ray's first
    F x (kept samples per ray that marched any), at least :data:`MIN_PREFIX`, and twice the
    last prefix while more than :data:`MAX_CUT_SHORT` of those rays did not stop within it: the
    budget's ``prefix`` (None in the first window, which measures with all of them).
    """

    def __init__(self, target: int, max_per_ray: int, n_rays: int, multiple: int = 1024,
                 every: int = 16, fill: float = 0.94, slack: float = 1.15, max_rays: int = 1 << 16,
                 buckets_per_octave: int = 0, early_stop_below: float = EARLY_STOP_PAYS_BELOW,
                 probe_every: int = EARLY_STOP_PROBE_EVERY, prefix_factor: float = EARLY_STOP_PREFIX,
                 density_pass: bool = True):
        self.target, self.max_per_ray, self.multiple = int(target), int(max_per_ray), int(multiple)
        self.buckets = int(buckets_per_octave)
        self.every, self.fill, self.slack, self.max_rays = every, fill, slack, max_rays
        self.early_stop_below, self.probe_every = early_stop_below, int(probe_every)
        self.prefix_factor = float(prefix_factor)
        self.n_rays = int(n_rays)  # to begin with, and a marched buffer that every ray fits
        self.marched = self._round(self.n_rays * self.max_per_ray)
        self.prefix = self.density_buffer = None  # the density pass sees all marched samples
        self.density_pass = bool(density_pass)  # False: the sampler never runs one
        self.early_stop = self.density_pass  # of the current window (the first one measures it)
        self.windows_without = 0  # adaptations since early termination last ran
        self.totals = None
        self.recorded = 0

    # what :meth:`adapt` has learnt and the counts since its last reading: a resumed run plans
    # its batches exactly as the uninterrupted one would
    STATE = ("n_rays", "marched", "prefix", "density_buffer", "early_stop", "windows_without",
             "totals", "recorded")

    def state_dict(self) -> dict:
        state = {name: getattr(self, name) for name in self.STATE}
        if state["totals"] is not None:
            state["totals"] = state["totals"].cpu()
        return state

    def load_state_dict(self, state: dict, device="cpu") -> None:
        """The state :meth:`state_dict` returned; the counts go to ``device`` (the batches')."""
        missing = [name for name in self.STATE if name not in state]
        if missing:
            raise KeyError(f"planner state without {', '.join(missing)}")
        for name in self.STATE:
            setattr(self, name, state[name])
        if self.totals is not None:
            self.totals = self.totals.to(device)

    def _round(self, n: float) -> int:
        step = self.multiple
        if self.buckets and n > self.multiple:
            step = max(step, (1 << (int(n).bit_length() - 1)) // self.buckets)
        return max(self.multiple, -(-int(n) // step) * step)

    def budget(self) -> SampleBudget:
        return SampleBudget(marched=self.marched, kept=self.target, early_stop=self.early_stop,
                            prefix=self.prefix, density_buffer=self.density_buffer)

    def record(self, counts: torch.Tensor) -> None:
        """Add one batch's :data:`COUNTS` and adapt when it is time."""
        self.totals = counts if self.totals is None else self.totals + counts
        self.recorded += 1
        n = self.recorded
        if (n & (n - 1) == 0 and n <= self.every) or n % self.every == 0:
            self.adapt()

    def adapt(self) -> None:
        rays, hit_rays, marched, kept, evaluated, cut_short = self.totals.tolist()
        self.totals = None
        if rays == 0:  # no ray fitted: fewer of them
            self.n_rays = max(64, self.n_rays // 2)
            return
        measured = self.early_stop  # the window that ended ran early termination
        self._choose_early_stop(kept / max(marched, 1.0), evaluated / max(marched, 1.0))
        # the batch holds the kept samples, or with early termination off the marched ones
        batch_per_ray = max((kept if self.early_stop else marched) / rays, 1e-3)
        self.n_rays = int(min(max(self.fill * self.target / batch_per_ray, 64), self.max_rays))
        per_ray = min(self.slack * marched / rays, self.max_per_ray)
        self.marched = self._round(self.n_rays * per_ray)
        if measured and self.prefix_factor > 0:
            self._choose_prefix(kept / max(hit_rays, 1.0), evaluated / rays,
                                cut_short / max(hit_rays, 1.0))

    def _choose_early_stop(self, kept_fraction: float, evaluated_fraction: float) -> None:
        if not self.density_pass:
            return
        if self.early_stop:  # measured in the window that just ended
            extra = DENSITY_PASS_COST * (evaluated_fraction - 1.0)  # < 0: a cheaper density pass
            self.early_stop = kept_fraction + extra < self.early_stop_below
            self.windows_without = 0
        else:
            self.windows_without += 1
            self.early_stop = self.windows_without >= self.probe_every

    def _choose_prefix(self, kept_per_hit_ray: float, evaluated_per_ray: float,
                       cut_short: float) -> None:
        """The density pass's samples a ray, and its buffer (``evaluated_per_ray`` was measured with
        the current prefix: a longer one may see up to proportionally more)."""
        wanted = self.prefix_factor * kept_per_hit_ray
        if self.prefix and cut_short > MAX_CUT_SHORT:
            wanted = max(wanted, 2 * self.prefix)
        prefix = density_prefix(wanted)
        if prefix >= self.max_per_ray:
            self.prefix = self.density_buffer = None
            return
        growth = max(1.0, prefix / (self.prefix or self.max_per_ray))
        self.prefix = prefix
        self.density_buffer = min(self.marched,
                                  self._round(self.slack * self.n_rays * evaluated_per_ray * growth))
