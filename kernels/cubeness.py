"""PicaNeRF's cubeness term per grid cell: threshold, normalize, L1, and its explicit backward.

For the density gradient g of cell c, the cell volume v = (W/G)^3 and the threshold s:

    l_c = v |g|_1 / |g|   if |g| > s   (|g|_1 / |g| = |n|_1, n = g / |g| the unit normal)
    l_c = 0               otherwise    (no normal: empty space, or g = 0)

and L_n = sum_c l_c (summed by the caller). The backward, with d|g|_1/dg_k = sign(g_k) and
d|g|/dg_k = g_k / |g|:

    dl_c/dg_k = v (sign(g_k) / |g| - |g|_1 g_k / |g|^3) = v (sign(g_k) - |n|_1 n_k) / |g|

and 0 where |g| <= s. Here sign(0) = 0 (the subgradient torch's abs uses too).

Never NaN or inf: |g| is computed as m sqrt(sum_k (g_k / m)^2) with m = max_k |g_k|, which
neither overflows nor underflows, and a cell also counts as empty where |g| <= eps (the
caller passes eps = sqrt of the dtype's smallest normal number, ~1e-19 in float32), so the
1/|g| of the backward stays finite. A cell with |g| exactly s is empty: the test is strict.

Each cell writes its own l_c and torch sums them. Measured on the CPU backend for 2^18 cells
(float32, warm): per-cell buffer + torch.sum 2.0 ms, one wp.atomic_add scalar 1.9 ms, but the
serial float32 atomic sum was off by 4e-6 relative where torch's pairwise sum was not; on a GPU
the atomic would also sum in a nondeterministic order. The buffer costs n floats per chunk.
"""

from typing import Any

import warp as wp

from ._generic import overload_floats


@wp.func
def _sign(x: Any):
    """sign(x) with sign(0) = 0."""
    zero = type(x)(0.0)
    if x > zero:
        return type(x)(1.0)
    if x < zero:
        return type(x)(-1.0)
    return zero


@wp.func
def _norm3(x: Any, y: Any, z: Any):
    """|(x, y, z)| = m sqrt((x/m)^2 + (y/m)^2 + (z/m)^2), m = max |.|: no overflow or underflow."""
    m = wp.max(wp.max(wp.abs(x), wp.abs(y)), wp.abs(z))
    if m == type(x)(0.0):
        return m
    a = x / m
    b = y / m
    c = z / m
    return m * wp.sqrt(a * a + b * b + c * c)


@wp.kernel
def cubeness_forward(
    g: wp.array2d(dtype=Any),  # (n, 3) density gradients
    threshold: wp.array(dtype=Any),  # (1,) s
    eps: Any,  # |g| <= eps counts as empty too
    volume: Any,  # v = (W/G)^3
    l: wp.array(dtype=Any),  # out (n,) v |n|_1 where |g| > s, else 0
):
    c = wp.tid()
    gx = g[c, 0]
    gy = g[c, 1]
    gz = g[c, 2]
    norm = _norm3(gx, gy, gz)
    if norm > threshold[0] and norm > eps:
        l[c] = volume * (wp.abs(gx / norm) + wp.abs(gy / norm) + wp.abs(gz / norm))  # v |g / |g||_1
    else:
        l[c] = type(volume)(0.0)


@wp.kernel
def cubeness_backward(
    g: wp.array2d(dtype=Any),  # (n, 3)
    threshold: wp.array(dtype=Any),  # (1,)
    eps: Any,
    volume: Any,
    grad_l: wp.array(dtype=Any),  # (n,) dL/dl_c
    grad_g: wp.array2d(dtype=Any),  # out (n, 3) dL/dg
):
    c = wp.tid()
    gx = g[c, 0]
    gy = g[c, 1]
    gz = g[c, 2]
    zero = type(volume)(0.0)
    norm = _norm3(gx, gy, gz)
    if norm > threshold[0] and norm > eps:
        nx = gx / norm
        ny = gy / norm
        nz = gz / norm
        l1 = wp.abs(nx) + wp.abs(ny) + wp.abs(nz)  # |n|_1
        scale = grad_l[c] * volume / norm
        grad_g[c, 0] = scale * (_sign(gx) - l1 * nx)  # v (sign(g_k) - |n|_1 n_k) / |g|
        grad_g[c, 1] = scale * (_sign(gy) - l1 * ny)
        grad_g[c, 2] = scale * (_sign(gz) - l1 * nz)
    else:
        grad_g[c, 0] = zero
        grad_g[c, 1] = zero
        grad_g[c, 2] = zero


overload_floats(cubeness_forward)
overload_floats(cubeness_backward)
