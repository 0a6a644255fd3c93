"""The field's MLP in fused launches: evaluated block by block in shared memory with Warp's tile
matmuls (cuBLASDx on a GPU), feature-major: each block takes ``points`` points, h is a
(width, points) tile.

Forward (the density pass is its first half):

    h_0 = gamma(x)                                            (enc, points), zero-padded rows
    h_{l+1} = relu(W_l h_l + b_l)              l = 0 .. depth-1
              relu(W_l [h_l; gamma(x)] + b_l)  at the skip layer (two matmuls into one sum)
    sigma_raw = w_sigma h_depth + b_sigma      (sigma = act(sigma_raw), applied by the caller)
    f = W_f h_depth + b_f,   c = relu(W_c [f; gamma(d)] + b_c),   rgb = sigmoid(W_rgb c + b_rgb)

Backward, from g_sigma = dL/dsigma_raw and g_rgb = dL/d(W_rgb c + b_rgb):

    g_c = (W_rgb^T g_rgb) [c > 0],   g_f = W_c^T g_c (its columns on f)
    dL/dh_depth = W_f^T g_f + w_sigma^T g_sigma
    g_l = dL/dh_{l+1} [h_{l+1} > 0],   dL/dh_l = W_l^T g_l (the skip's columns on h)

Every g is written out: each weight's gradient, dL/dW = g x^T over all points (x the layer's
input), is then one GEMM over the point axis (``picawarp.fused_field``).

The matmuls read their operands in ``dtype`` (bfloat16 in training, float32 or float64 in tests)
and accumulate in float32 (float64 for float64 operands); bias and activation are applied to the
accumulator before it is rounded to ``dtype`` for the next layer, as a cuBLASLt epilogue does.
Within a launch no activation leaves the block but the ones the backward needs.
"""

import functools
from types import SimpleNamespace
from typing import NamedTuple

import warp as wp

POINTS = 64  # points per block by default (the tiles' column count)
THREADS = 128  # threads per block by default: four warps share each tile matmul
HEAD_ROWS = 16  # the sigma head's weight is padded to this many rows (row 0 is sigma)


def encoded_rows(n_freqs: int) -> int:
    """Rows of the encoding tile: 3 (1 + 2L), rounded up to a multiple of 16 (zero rows)."""
    return -(-3 * (1 + 2 * n_freqs) // 16) * 16


def default_kernels():
    """The kernels of the default field (width 128, depth 8, skip at 4, 10 and 4 frequencies)
    in bfloat16."""
    return list(vars(mlp_kernels(wp.bfloat16, DEFAULT_SHAPE, POINTS)).values())


class MLPShape(NamedTuple):
    """Layer sizes of the field's MLP as the kernels take them (encodings padded to 16 rows)."""

    width: int  # hidden units of the position branch
    enc: int  # rows of gamma(x)
    enc_dir: int  # rows of gamma(d)
    depth: int  # position layers
    skip_at: int  # the layer that takes [h; gamma(x)]
    color_width: int  # hidden units of the colour head


DEFAULT_SHAPE = MLPShape(width=128, enc=encoded_rows(10), enc_dir=encoded_rows(4), depth=8,
                         skip_at=4, color_width=64)


@functools.cache
def mlp_kernels(dtype, shape: MLPShape, points: int = POINTS):
    """The field's kernels for operands of ``dtype``, made once per shape:

    - ``encode(x, scale, n_freqs, n_valid, enc_out)``: gamma(x / scale), feature-major;
    - ``position_forward``: the position branch and the sigma head (the density pass), with
      ``save`` storing every layer's output; ``color_forward``: the colour head on h_depth;
    - ``color_backward``, then ``position_backward``: from the gradients at the heads'
      pre-activations, the gradient at every layer's pre-activation (each weight's gradient is
      then one GEMM of it with that layer's input over all points: ``picawarp.fused_field``).

    The tile kernels launch tiled over N / points blocks (any block size). They are four, not
    two, for shared memory: a kernel needs the sum of its shared tiles (a layer loop's tiles
    once), and the whole forward in one kernel needed 237 KB at 64 points, over the 227 KB a
    block may have on an H100 (``tests/test_fused_field.py`` checks the bound).

    Arrays (N a multiple of ``points``; weights (out, in) as nn.Linear keeps them, zero-padded):
    ``enc_in`` (enc, N), ``enc_dir`` (enc_dir, N); ``w_first`` (width, enc); ``w_hidden``
    (depth - 1, width, width): the other layers' weights on h (the skip layer's columns on h);
    ``w_skip`` (width, enc): the skip layer's columns on gamma(x); ``biases`` (depth, width, 1);
    ``w_head`` (HEAD_ROWS, width), ``b_head`` (HEAD_ROWS, 1): row 0 is sigma's;
    ``w_feature`` (width, width), ``b_feature`` (width, 1); ``w_color`` (color_width, width),
    ``w_color_dir`` (color_width, enc_dir), ``b_color`` (color_width, 1): the colour layer on
    [feature; gamma(d)]; ``w_rgb`` (HEAD_ROWS, color_width), ``b_rgb`` (HEAD_ROWS, 1): rows 0-2.
    Biases are float (float64 for float64 operands), as are ``raw`` and ``rgb`` out.
    """
    acc_t = wp.float64 if dtype == wp.float64 else wp.float32  # also the points' float type
    point_t = wp.types.vector(3, acc_t)
    width, enc, enc_dir, depth, skip_at, cw = shape

    @wp.func
    def relu_to(a: acc_t):
        return dtype(wp.max(a, acc_t(0.0)))

    @wp.func
    def relu_grad_to(g: acc_t, out: dtype):
        """The gradient g at a ReLU's input, from its output (relu'(z) = [relu(z) > 0])."""
        if acc_t(out) > acc_t(0.0):
            return dtype(g)
        return dtype(0.0)

    @wp.func
    def sigmoid(a: acc_t):
        return acc_t(1.0) / (acc_t(1.0) + wp.exp(-a))

    @wp.kernel(enable_backward=False, module="unique")
    def position_forward(
        enc_in: wp.array2d(dtype=dtype),
        w_first: wp.array2d(dtype=dtype),
        w_hidden: wp.array3d(dtype=dtype),
        w_skip: wp.array2d(dtype=dtype),
        biases: wp.array3d(dtype=acc_t),
        w_head: wp.array2d(dtype=dtype),
        b_head: wp.array2d(dtype=acc_t),
        n_layers: int,  # = depth, a runtime bound: the layer loop is not unrolled, and its
        save: int,  # tiles reuse one set of shared memory; save 1: store h_1 .. h_depth
        n_valid: wp.array(dtype=wp.int32),  # (1,): points past n_valid[0] are left out
        raw: wp.array2d(dtype=acc_t),  # out (HEAD_ROWS, N): row 0 is sigma's pre-activation
        acts: wp.array3d(dtype=dtype),  # out (depth, width, N) with save: h_1 .. h_depth
    ):
        """The position branch and the sigma head: the density pass, and training's first half."""
        col = wp.tid() * points
        if col >= n_valid[0]:  # the whole block is padding (a buffer's unused capacity)
            return
        gamma = wp.tile_load(enc_in, shape=(enc, points), offset=(0, col), storage="shared")
        # h_1 = relu(W_0 gamma(x) + b_0)
        acc = wp.tile_zeros(shape=(width, points), dtype=acc_t, storage="shared")
        wp.tile_matmul(wp.tile_load(w_first, shape=(width, enc), storage="shared"), gamma, acc)
        b = wp.tile_load(biases[0], shape=(width, 1))
        h = wp.tile_map(relu_to, acc + wp.tile_broadcast(b, shape=(width, points)))
        if save != 0:
            wp.tile_store(acts[0], h, offset=(0, col))
        for layer in range(1, n_layers):  # h_{l+1} = relu(W_l h_l + b_l)
            w = wp.tile_load(w_hidden[layer - 1], shape=(width, width), storage="shared")
            wp.tile_matmul(w, h, acc, acc_t(1.0), acc_t(0.0))  # acc = W_l h (overwritten)
            if layer == skip_at:  # NeRF's skip: W [h; gamma(x)] = W_h h + W_gamma gamma(x)
                ws = wp.tile_load(w_skip, shape=(width, enc), storage="shared")
                wp.tile_matmul(ws, gamma, acc)
            b = wp.tile_load(biases[layer], shape=(width, 1))
            h = wp.tile_map(relu_to, acc + wp.tile_broadcast(b, shape=(width, points)))
            if save != 0:
                wp.tile_store(acts[layer], h, offset=(0, col))
        # the raw density w_sigma h + b_sigma (row 0 of the padded head)
        head = wp.tile_zeros(shape=(HEAD_ROWS, points), dtype=acc_t, storage="shared")
        wp.tile_matmul(wp.tile_load(w_head, shape=(HEAD_ROWS, width), storage="shared"), h, head)
        b = wp.tile_load(b_head, shape=(HEAD_ROWS, 1))
        wp.tile_store(raw, head + wp.tile_broadcast(b, shape=(HEAD_ROWS, points)), offset=(0, col))

    @wp.kernel(enable_backward=False, module="unique")
    def color_forward(
        acts: wp.array3d(dtype=dtype),  # (depth, width, N) from position_forward
        enc_dir_in: wp.array2d(dtype=dtype),
        w_feature: wp.array2d(dtype=dtype),
        b_feature: wp.array2d(dtype=acc_t),
        w_color: wp.array2d(dtype=dtype),
        w_color_dir: wp.array2d(dtype=dtype),
        b_color: wp.array2d(dtype=acc_t),
        w_rgb: wp.array2d(dtype=dtype),
        b_rgb: wp.array2d(dtype=acc_t),
        n_layers: int,
        rgb: wp.array2d(dtype=acc_t),  # out (HEAD_ROWS, N): rows 0-2 are rgb
        feature_out: wp.array2d(dtype=dtype),  # out (width, N)
        color_out: wp.array2d(dtype=dtype),  # out (color_width, N)
    ):
        """The colour head on h_depth: feature, colour layer, rgb (training's second half)."""
        col = wp.tid() * points
        h = wp.tile_load(acts[n_layers - 1], shape=(width, points), offset=(0, col), storage="shared")
        # feature = W_f h + b_f (no activation)
        acc = wp.tile_zeros(shape=(width, points), dtype=acc_t, storage="shared")
        wp.tile_matmul(wp.tile_load(w_feature, shape=(width, width), storage="shared"), h, acc)
        b = wp.tile_load(b_feature, shape=(width, 1))
        feature = wp.tile_astype(acc + wp.tile_broadcast(b, shape=(width, points)), dtype)
        wp.tile_store(feature_out, feature, offset=(0, col))
        # c = relu(W_c [feature; gamma(d)] + b_c)
        cacc = wp.tile_zeros(shape=(cw, points), dtype=acc_t, storage="shared")
        wp.tile_matmul(wp.tile_load(w_color, shape=(cw, width), storage="shared"), feature, cacc)
        gamma_d = wp.tile_load(enc_dir_in, shape=(enc_dir, points), offset=(0, col), storage="shared")
        wp.tile_matmul(wp.tile_load(w_color_dir, shape=(cw, enc_dir), storage="shared"), gamma_d, cacc)
        b = wp.tile_load(b_color, shape=(cw, 1))
        c = wp.tile_map(relu_to, cacc + wp.tile_broadcast(b, shape=(cw, points)))
        wp.tile_store(color_out, c, offset=(0, col))
        # rgb = sigmoid(W_rgb c + b_rgb)
        racc = wp.tile_zeros(shape=(HEAD_ROWS, points), dtype=acc_t, storage="shared")
        wp.tile_matmul(wp.tile_load(w_rgb, shape=(HEAD_ROWS, cw), storage="shared"), c, racc)
        b = wp.tile_load(b_rgb, shape=(HEAD_ROWS, 1))
        wp.tile_store(rgb, wp.tile_map(sigmoid, racc + wp.tile_broadcast(b, shape=(HEAD_ROWS, points))),
                      offset=(0, col))

    @wp.kernel(enable_backward=False, module="unique")
    def color_backward(
        g_head: wp.array2d(dtype=dtype),  # (HEAD_ROWS, N): dL/d(sigma's pre-activation) in row 0
        g_rgb: wp.array2d(dtype=dtype),  # (HEAD_ROWS, N): dL/d(rgb's pre-activation), rows 0-2
        color_in: wp.array2d(dtype=dtype),  # (color_width, N) from color_forward
        w_head: wp.array2d(dtype=dtype),
        w_feature: wp.array2d(dtype=dtype),
        w_color: wp.array2d(dtype=dtype),
        w_rgb: wp.array2d(dtype=dtype),
        g_color: wp.array2d(dtype=dtype),  # out (color_width, N): dL/d(colour pre-activation)
        g_feature: wp.array2d(dtype=dtype),  # out (width, N): dL/d feature
        g_top: wp.array2d(dtype=dtype),  # out (width, N): dL/dh_depth, from both heads
    ):
        """Back through the rgb head, the colour layer and the feature head, and the sigma head."""
        col = wp.tid() * points
        # g_c = (W_rgb^T g_rgb) [c > 0]
        gr = wp.tile_load(g_rgb, shape=(HEAD_ROWS, points), offset=(0, col), storage="shared")
        cacc = wp.tile_zeros(shape=(cw, points), dtype=acc_t, storage="shared")
        wrgb = wp.tile_load(w_rgb, shape=(HEAD_ROWS, cw), storage="shared")
        wp.tile_matmul(wp.tile_transpose(wrgb), gr, cacc)
        c = wp.tile_load(color_in, shape=(cw, points), offset=(0, col))
        gc = wp.tile_map(relu_grad_to, cacc, c)
        wp.tile_store(g_color, gc, offset=(0, col))
        # g_f = W_c^T g_c (the colour layer's columns on the feature)
        acc = wp.tile_zeros(shape=(width, points), dtype=acc_t, storage="shared")
        wc = wp.tile_load(w_color, shape=(cw, width), storage="shared")
        wp.tile_matmul(wp.tile_transpose(wc), gc, acc)
        gf = wp.tile_astype(acc, dtype)
        wp.tile_store(g_feature, gf, offset=(0, col))
        # dL/dh_depth = W_f^T g_f + w_sigma^T g_sigma
        wf = wp.tile_load(w_feature, shape=(width, width), storage="shared")
        wp.tile_matmul(wp.tile_transpose(wf), gf, acc, acc_t(1.0), acc_t(0.0))
        gh = wp.tile_load(g_head, shape=(HEAD_ROWS, points), offset=(0, col), storage="shared")
        whead = wp.tile_load(w_head, shape=(HEAD_ROWS, width), storage="shared")
        wp.tile_matmul(wp.tile_transpose(whead), gh, acc)
        wp.tile_store(g_top, wp.tile_astype(acc, dtype), offset=(0, col))

    @wp.kernel(enable_backward=False, module="unique")
    def position_backward(
        g_top: wp.array2d(dtype=dtype),  # (width, N): dL/dh_depth from color_backward
        acts: wp.array3d(dtype=dtype),  # (depth, width, N) from position_forward
        w_hidden: wp.array3d(dtype=dtype),
        n_layers: int,
        g_acts: wp.array3d(dtype=dtype),  # out (depth, width, N): dL/d(pre-activation of layer l)
    ):
        """Down the position branch: g_l = dL/dh_{l+1} [h_{l+1} > 0], dL/dh_l = W_l^T g_l."""
        col = wp.tid() * points
        acc = wp.tile_zeros(shape=(width, points), dtype=acc_t, storage="shared")
        dh = wp.tile_load(g_top, shape=(width, points), offset=(0, col))
        for i in range(n_layers):
            layer = n_layers - 1 - i
            h = wp.tile_load(acts[layer], shape=(width, points), offset=(0, col))
            g = wp.tile_map(relu_grad_to, wp.tile_astype(dh, acc_t), h)
            wp.tile_store(g_acts[layer], g, offset=(0, col))
            if layer > 0:  # (gamma(x) needs no gradient: the points are not trained)
                w = wp.tile_load(w_hidden[layer - 1], shape=(width, width), storage="shared")
                wp.tile_matmul(wp.tile_transpose(w), g, acc, acc_t(1.0), acc_t(0.0))
                dh = wp.tile_astype(acc, dtype)

    @wp.kernel(enable_backward=False, module="unique")
    def encode_kernel(
        x: wp.array(dtype=point_t),
        scale: acc_t,
        n_freqs: int,
        n_valid: wp.array(dtype=wp.int32),  # (1,): points past n_valid[0] are left out
        enc_out: wp.array2d(dtype=dtype),  # out (enc, N), feature-major; rows past 3 (1 + 2L) stay 0
    ):
        """gamma(x / scale) = (p, sin(2^k pi p) for k < L, cos(2^k pi p) for k < L), p = x / scale,
        in blocks of three rows (x, y, z), as ``field.positional_encoding`` orders them."""
        i = wp.tid()
        if i >= n_valid[0]:
            return
        p = x[i] / scale  # divided, as torch does: the top frequencies amplify a rounding 1000x
        for j in range(3):
            enc_out[j, i] = dtype(p[j])
        for k in range(n_freqs):
            f = wp.pow(acc_t(2.0), acc_t(k)) * acc_t(wp.pi)
            for j in range(3):
                enc_out[3 + 3 * k + j, i] = dtype(wp.sin(p[j] * f))
                enc_out[3 + 3 * (n_freqs + k) + j, i] = dtype(wp.cos(p[j] * f))

    kernels = SimpleNamespace(encode=encode_kernel, position_forward=position_forward,
                              color_forward=color_forward, color_backward=color_backward,
                              position_backward=position_backward)
    for kernel in vars(kernels).values():  # bfloat16 matmuls need this module-wide
        kernel.module.options["enable_backward"] = False
    return kernels
