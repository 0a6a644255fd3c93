"""Volume rendering of packed samples, and its closed-form backward.

Samples of ray r are ``offsets[r] <= i < offsets[r + 1]`` (dense rays: offsets = r N), in
front-to-back order. With alpha_i = 1 - exp(-sigma_i delta_i):

    T_i = exp(-sum_{j<i} sigma_j delta_j) = prod_{j<i} (1 - alpha_j),   w_i = T_i alpha_i
    C = sum_i w_i c_i + T_{N+1} c_bg,   A = sum_i w_i = 1 - T_{N+1},   D = sum_i w_i t_i

Backward (no autodiff of the loop: Warp's loop adjoint is wrong past 16 unrolled steps).
With S_i = sum_{j>i} w_j c_j + T_{N+1} c_bg and S^D_i = sum_{j>i} w_j t_j:

    dC/dc_i = w_i,   dC/dsigma_i = delta_i (T_{i+1} c_i - S_i)
    dD/dsigma_i = delta_i (T_{i+1} t_i - S^D_i),   dA/dsigma_i = delta_i T_{N+1}

S_i and S^D_i are accumulated in a back-to-front walk (a prefix difference C - sum_{j<=i}
would lose precision where T is tiny).
"""

from typing import Any

import warp as wp

from ._generic import overload_floats


@wp.kernel
def composite_forward(
    sigma: wp.array(dtype=Any),  # (S,)
    rgb: wp.array2d(dtype=Any),  # (S, 3)
    t: wp.array(dtype=Any),  # (S,)
    delta: wp.array(dtype=Any),  # (S,)
    offsets: wp.array(dtype=wp.int32),  # (R + 1,)
    background: wp.array2d(dtype=Any),  # (R, 3)
    color: wp.array2d(dtype=Any),  # out (R, 3)
    opacity: wp.array(dtype=Any),  # out (R,)
    depth: wp.array(dtype=Any),  # out (R,)
    trans: wp.array(dtype=Any),  # out (S,): T_i, kept for the backward
    weights: wp.array(dtype=Any),  # out (S,): w_i
):
    r = wp.tid()
    zero = t.dtype(0.0)
    T = t.dtype(1.0)
    cr = zero
    cg = zero
    cb = zero
    d = zero
    for i in range(offsets[r], offsets[r + 1]):
        decay = wp.exp(-sigma[i] * delta[i])  # 1 - alpha_i
        w = T * (type(T)(1.0) - decay)
        trans[i] = T
        weights[i] = w
        cr += w * rgb[i, 0]
        cg += w * rgb[i, 1]
        cb += w * rgb[i, 2]
        d += w * t[i]
        T = T * decay
    color[r, 0] = cr + T * background[r, 0]
    color[r, 1] = cg + T * background[r, 1]
    color[r, 2] = cb + T * background[r, 2]
    opacity[r] = type(T)(1.0) - T
    depth[r] = d


@wp.kernel
def composite_backward(
    sigma: wp.array(dtype=Any),
    rgb: wp.array2d(dtype=Any),
    t: wp.array(dtype=Any),
    delta: wp.array(dtype=Any),
    offsets: wp.array(dtype=wp.int32),
    background: wp.array2d(dtype=Any),
    opacity: wp.array(dtype=Any),  # forward's A = 1 - T_{N+1}
    trans: wp.array(dtype=Any),  # forward's T_i
    weights: wp.array(dtype=Any),  # forward's w_i
    grad_color: wp.array2d(dtype=Any),  # (R, 3) dL/dC
    grad_opacity: wp.array(dtype=Any),  # (R,) dL/dA
    grad_depth: wp.array(dtype=Any),  # (R,) dL/dD
    grad_sigma: wp.array(dtype=Any),  # out (S,)
    grad_rgb: wp.array2d(dtype=Any),  # out (S, 3)
):
    r = wp.tid()
    one = t.dtype(1.0)
    t_last = one - opacity[r]  # T_{N+1}
    gr = grad_color[r, 0]
    gg = grad_color[r, 1]
    gb = grad_color[r, 2]
    gd = grad_depth[r]
    ga = grad_opacity[r]
    # S_i, S^D_i for i = N: only the background term.
    sr = t_last * background[r, 0]
    sg = t_last * background[r, 1]
    sb = t_last * background[r, 2]
    sd = t.dtype(0.0)
    t_next = t_last  # T_{i+1}
    start = offsets[r]
    end = offsets[r + 1]
    for k in range(end - start):
        i = end - 1 - k
        w = weights[i]
        dc = gr * (t_next * rgb[i, 0] - sr) + gg * (t_next * rgb[i, 1] - sg) + gb * (t_next * rgb[i, 2] - sb)
        dd = gd * (t_next * t[i] - sd)
        grad_sigma[i] = delta[i] * (dc + dd + ga * t_last)
        grad_rgb[i, 0] = w * gr
        grad_rgb[i, 1] = w * gg
        grad_rgb[i, 2] = w * gb
        sr += w * rgb[i, 0]
        sg += w * rgb[i, 1]
        sb += w * rgb[i, 2]
        sd += w * t[i]
        t_next = trans[i]


overload_floats(composite_forward)
overload_floats(composite_backward)
