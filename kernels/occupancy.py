"""Occupancy-grid ray marching: samples only where the grid says the scene may be.

The grid has res_x * res_y * res_z cells over the scene box [lo, hi]; ``occupied[c]`` is 1 for a
cell that may hold density. A ray marches from its near to its far distance with a fixed step
dt, the first sample at near + u dt (u ~ U[0, 1) per ray, seeded: stratified across steps):

    t_k = near + (u + k) dt,   k = 0, 1, ... < max_steps  while t_k < far
    a sample is emitted at t_k iff occupied[cell(o + t_k d)];   its interval is delta_k = dt

(t_k is the midpoint of [t_k - dt/2, t_k + dt/2]; ``max_steps`` = the box diagonal / dt + 2
bounds every ray, whatever its near and far: a degenerate camera's infinite or NaN interval
ends there instead of never). ``march`` runs twice with the same t_k: it
first counts each ray's samples, a prefix sum gives the offsets, then it writes them packed
(ray r owns offsets[r]:offsets[r+1]), as compositing expects. The packed buffer has a fixed
``capacity``: samples past it are not written (a training step then needs no host sync to
size it; the rays cut off are left out of the loss).

Early ray termination keeps, per ray, the samples in front of the point where transmittance
T_i = exp(-sum_{j<i} sigma_j delta_j) falls below a threshold (the rest contribute less than
it): ``early_stop_counts`` counts that prefix of each ray, ``compact_prefix`` packs the prefixes
into a buffer of fixed capacity (as the index of each kept sample in the marched buffer).
The density may be known for only the first samples of each ray (a cheaper no-grad pass): a
ray whose T falls below the threshold within them keeps what is in front of that point; one
whose T does not keeps all its samples, so no sample with T_i >= threshold is ever dropped.

Early termination can also come from the grid alone, with no density pass: ``march`` with
``grid_stop`` accumulates each cell's opacity estimate ``opacity[c]`` (a running max of
sigma dt over the cell, picawarp/occupancy.py) along the ray, and stops ``margin`` samples
after the grid's transmittance falls below the threshold:

    T^grid_k = exp(-sum_{j<k} opacity[cell_j])   over the emitted samples j < k;
    sample k is emitted iff T^grid_m >= threshold for some m >= k - margin

(the margin covers a surface anywhere inside the first cell that the grid calls opaque, as a
cell's value is the max over it).
"""

from typing import Any

import warp as wp

from ._generic import overload_floats


@wp.func
def cell_index(p: wp.vec3, lo: wp.vec3, inv_cell: wp.vec3, res: wp.vec3i) -> int:
    """Flat index (x-major: (i * res_y + j) * res_z + k) of the cell holding p, or -1 outside."""
    fx = (p[0] - lo[0]) * inv_cell[0]
    fy = (p[1] - lo[1]) * inv_cell[1]
    fz = (p[2] - lo[2]) * inv_cell[2]
    if fx < 0.0 or fy < 0.0 or fz < 0.0:
        return -1
    i = int(fx)
    j = int(fy)
    k = int(fz)
    if i >= res[0] or j >= res[1] or k >= res[2]:
        return -1
    return (i * res[1] + j) * res[2] + k


@wp.func
def first_sample(seed: int, ray: int, near: float, dt: float, jitter: int) -> float:
    u = 0.5
    if jitter != 0:
        state = wp.rand_init(seed, ray)
        u = wp.randf(state)
    return near + u * dt


@wp.kernel
def march(
    origins: wp.array(dtype=wp.vec3),
    dirs: wp.array(dtype=wp.vec3),
    near: wp.array(dtype=float),
    far: wp.array(dtype=float),
    occupied: wp.array(dtype=wp.uint8),
    lo: wp.vec3,
    inv_cell: wp.vec3,
    res: wp.vec3i,
    dt: float,
    seed: int,
    jitter: int,
    emit: int,  # 0: count each ray's samples into counts; 1: write them from offsets[r] on
    capacity: int,  # when emitting: samples at packed index >= capacity are not written
    grid_stop: int,  # 1: early termination from the grid's opacity (see the module's doc)
    opacity: wp.array(dtype=float),  # (cells,) with grid_stop: sigma dt estimated per cell
    stop_depth: float,  # with grid_stop: -ln(threshold)
    margin: int,  # with grid_stop: samples kept past the grid's stop
    max_steps: int,  # the most steps of any ray (a chord of the box is at most its diagonal)
    counts: wp.array(dtype=wp.int32),  # out (R,) when counting
    offsets: wp.array(dtype=wp.int32),  # (R + 1,), the counts' prefix sum, when emitting
    t_out: wp.array(dtype=float),  # out (S,) when emitting
    delta_out: wp.array(dtype=float),  # out (S,)
    ray_ids: wp.array(dtype=wp.int32),  # out (S,)
):
    r = wp.tid()
    o = origins[r]
    d = dirs[r]
    t = first_sample(seed, r, near[r], dt, jitter)
    i = int(0)
    if emit != 0:
        i = offsets[r]
    optical_depth = float(0.0)  # sum of the grid's opacity over the samples emitted so far
    past_stop = int(0)  # samples emitted after the grid's transmittance fell below the threshold
    for _k in range(max_steps):
        if not (t < far[r]):
            break
        c = cell_index(o + t * d, lo, inv_cell, res)
        if c >= 0:
            if occupied[c] != wp.uint8(0):
                if optical_depth > stop_depth:  # T^grid < threshold (never without grid_stop)
                    if past_stop >= margin:
                        break
                    past_stop += 1
                if emit != 0 and i < capacity:
                    t_out[i] = t
                    delta_out[i] = dt
                    ray_ids[i] = r
                i += 1
                if grid_stop != 0:
                    optical_depth += opacity[c]
        t += dt
    if emit == 0:
        counts[r] = i


@wp.kernel
def early_stop_counts(
    sigma: wp.array(dtype=Any),  # density at the evaluated samples
    delta: wp.array(dtype=Any),  # their intervals
    first: wp.array(dtype=wp.int32),  # (R,) ray r's evaluated samples, the first of its own:
    end: wp.array(dtype=wp.int32),  # (R,) sigma[first[r]:end[r]]
    offsets: wp.array(dtype=wp.int32),  # (R + 1,) all of ray r's samples
    min_transmittance: float,
    kept: wp.array(dtype=wp.int32),  # out (R,)
):
    """kept[r] = #{i of ray r : T_i >= min_transmittance}, T_i = exp(-sum_{j<i} sigma_j delta_j),
    where T falls below the threshold within the evaluated samples; else all of ray r's samples
    (those past the evaluated ones are not known to be hidden). T only falls along a ray, so the
    kept samples are its first kept[r]."""
    r = wp.tid()
    optical_depth = sigma.dtype(0.0)
    limit = -wp.log(sigma.dtype(min_transmittance))  # T_i < thr  <=>  sum_{j<i} sigma_j delta_j > -ln thr
    n = int(0)
    for i in range(first[r], end[r]):
        if optical_depth > limit:
            break
        n += 1
        optical_depth += sigma[i] * delta[i]
    if optical_depth <= limit:  # not stopped within the evaluated samples: keep them all
        n = offsets[r + 1] - offsets[r]
    kept[r] = n


overload_floats(early_stop_counts)


@wp.kernel
def compact_prefix(
    offsets: wp.array(dtype=wp.int32),  # (R + 1,) of the source buffer
    kept: wp.array(dtype=wp.int32),  # (R,) each ray keeps its first kept[r] samples
    new_offsets: wp.array(dtype=wp.int32),  # (R + 1,) prefix sum of kept
    capacity: int,
    source: wp.array(dtype=wp.int32),  # out (capacity,): source[new_offsets[r] + k] = offsets[r] + k
):
    r = wp.tid()
    for k in range(kept[r]):
        j = new_offsets[r] + k
        if j < capacity:
            source[j] = offsets[r] + k
