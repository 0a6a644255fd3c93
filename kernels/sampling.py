"""Stratified sampling along rays.

[near, far] of ray r is cut into N equal bins of length L / N (L = far - near) and one
uniform sample is drawn in each (NeRF's stratified sampling):

    t_i = near + (i + u_i) L / N,   u_i ~ U[0, 1),   i = 0 .. N-1
    delta_i = t_{i+1} - t_i,        with t_N := far

so the deltas tile [t_0, far]. The sample's position is x_i = o + t_i d, its direction d.
``u_i`` comes from Warp's counter-based RNG seeded with (seed, r N + i): the same seed gives
the same samples on every run and device; ``jitter = 0`` puts every sample at its bin centre
(u_i = 1/2), which is what evaluation renders use.
"""

from typing import Any

import warp as wp

from ._generic import overload_floats


@wp.kernel
def stratified_samples(
    origins: wp.array2d(dtype=Any),  # (R, 3)
    dirs: wp.array2d(dtype=Any),  # (R, 3)
    near: wp.array(dtype=Any),  # (R,)
    far: wp.array(dtype=Any),  # (R,)
    n_samples: int,
    seed: int,
    jitter: int,  # 1: uniform in each bin, 0: bin centres
    t: wp.array(dtype=Any),  # out (R * N,)
    delta: wp.array(dtype=Any),  # out (R * N,)
    positions: wp.array2d(dtype=Any),  # out (R * N, 3)
    directions: wp.array2d(dtype=Any),  # out (R * N, 3)
):
    r = wp.tid()
    t0 = near[r]
    bin_len = (far[r] - t0) / type(t0)(n_samples)
    base = r * n_samples
    t_prev = t0
    for i in range(n_samples):
        u = type(t0)(0.5)
        if jitter != 0:
            state = wp.rand_init(seed, base + i)
            u = type(t0)(wp.randf(state))
        t_i = t0 + (type(t0)(i) + u) * bin_len
        t[base + i] = t_i
        if i > 0:
            delta[base + i - 1] = t_i - t_prev
        t_prev = t_i
        for k in range(3):
            positions[base + i, k] = origins[r, k] + t_i * dirs[r, k]
            directions[base + i, k] = dirs[r, k]
    delta[base + n_samples - 1] = far[r] - t_prev


overload_floats(stratified_samples)
