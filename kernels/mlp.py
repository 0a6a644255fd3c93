"""The density MLP in one launch: the position branch of the field and its sigma head, evaluated
block by block in shared memory with Warp's tile matmuls (cuBLASDx on a GPU).

Each block of threads takes ``points`` points, feature-major: h is a (width, points) tile.

    h_0 = gamma(x)                                          (ENC, points), zero-padded rows
    h_{l+1} = relu(W_l h_l + b_l)            l = 0 .. depth-1
              relu(W_l [h_l; gamma(x)] + b_l)  at the skip layer (two matmuls into one sum)
    sigma = relu(w_sigma h_depth + b_sigma)

The matmuls read their operands in ``dtype`` (bfloat16 in training, float32 or float64 in tests)
and accumulate in float32 (float64 for float64 operands); bias and ReLU are added to the
accumulator before it is rounded to ``dtype`` for the next layer, as a cuBLASLt ReLU epilogue
does. No activation leaves the block: a layer costs a pass over shared memory, not global memory.

Only the no-grad density pass (early termination, grid updates) runs here; training keeps
torch's layers, whose backward torch provides.
"""

import functools

import warp as wp

POINTS = 64  # points per block by default (the tiles' column count)
THREADS = 128  # threads per block by default: four warps share each tile matmul
HEAD_ROWS = 16  # the sigma head's weight is padded to this many rows (row 0 is sigma)


def encoded_rows(n_freqs: int) -> int:
    """Rows of the encoding tile: 3 (1 + 2L), rounded up to a multiple of 16 (zero rows)."""
    return -(-3 * (1 + 2 * n_freqs) // 16) * 16


def default_kernels():
    """The kernels of the default field (width 128, depth 8, skip at 4, 10 frequencies), bf16."""
    return density_mlp(wp.bfloat16, 128, encoded_rows(10), 8, 4, POINTS)


@functools.cache
def density_mlp(dtype, width: int, enc: int, depth: int, skip_at: int, points: int = POINTS):
    """(encode, mlp): the kernels for operands of ``dtype`` and these layer sizes (made once).

    ``encode`` writes gamma(x) of N points into ``enc_in``; ``mlp``, launched tiled over
    N / points blocks (of THREADS threads, or any block size), takes ``enc_in`` (enc, N), the
    encoded points, feature-major, N a multiple of ``points``;
    ``w_first`` (width, enc); ``w_hidden`` (depth - 1, width, width): the other layers' weights
    on h (for the skip layer, its columns on h); ``w_skip`` (width, enc): the skip layer's
    columns on gamma(x); ``biases`` (depth, width, 1) float; ``w_head`` (HEAD_ROWS, width) and
    ``b_head`` (HEAD_ROWS, 1) float: the head, row 0 of them sigma's; ``n_layers`` = depth;
    out ``raw`` (HEAD_ROWS, N) float: row 0 is the pre-activation of sigma.
    """
    acc_t = wp.float64 if dtype == wp.float64 else wp.float32  # also the points' float type
    point_t = wp.types.vector(3, acc_t)

    @wp.func
    def relu_to(a: acc_t):
        return dtype(wp.max(a, acc_t(0.0)))

    @wp.kernel(enable_backward=False, module="unique")
    def density_mlp_kernel(
        enc_in: wp.array2d(dtype=dtype),
        w_first: wp.array2d(dtype=dtype),
        w_hidden: wp.array3d(dtype=dtype),
        w_skip: wp.array2d(dtype=dtype),
        biases: wp.array3d(dtype=acc_t),
        w_head: wp.array2d(dtype=dtype),
        b_head: wp.array2d(dtype=acc_t),
        n_layers: int,  # = depth; a runtime bound, so that the layer loop is not unrolled and
        raw: wp.array2d(dtype=acc_t),  # its tiles reuse one set of shared memory
    ):
        col = wp.tid() * points
        gamma = wp.tile_load(enc_in, shape=(enc, points), offset=(0, col), storage="shared")
        # h_1 = relu(W_0 gamma(x) + b_0)
        acc = wp.tile_zeros(shape=(width, points), dtype=acc_t, storage="shared")
        wp.tile_matmul(wp.tile_load(w_first, shape=(width, enc), storage="shared"), gamma, acc)
        b = wp.tile_load(biases[0], shape=(width, 1))
        h = wp.tile_map(relu_to, acc + wp.tile_broadcast(b, shape=(width, points)))
        for layer in range(1, n_layers):
            w = wp.tile_load(w_hidden[layer - 1], shape=(width, width), storage="shared")
            wp.tile_matmul(w, h, acc, acc_t(1.0), acc_t(0.0))  # acc = W_l h (overwritten)
            if layer == skip_at:  # NeRF's skip: W [h; gamma(x)] = W_h h + W_gamma gamma(x)
                ws = wp.tile_load(w_skip, shape=(width, enc), storage="shared")
                wp.tile_matmul(ws, gamma, acc)
            b = wp.tile_load(biases[layer], shape=(width, 1))
            h = wp.tile_map(relu_to, acc + wp.tile_broadcast(b, shape=(width, points)))
        # the raw density w_sigma h + b_sigma (row 0 of the padded head)
        head = wp.tile_zeros(shape=(HEAD_ROWS, points), dtype=acc_t, storage="shared")
        wp.tile_matmul(wp.tile_load(w_head, shape=(HEAD_ROWS, width), storage="shared"), h, head)
        b = wp.tile_load(b_head, shape=(HEAD_ROWS, 1))
        wp.tile_store(raw, head + wp.tile_broadcast(b, shape=(HEAD_ROWS, points)), offset=(0, col))

    @wp.kernel(enable_backward=False, module="unique")
    def encode_kernel(
        x: wp.array(dtype=point_t),
        inv_scale: acc_t,
        n_freqs: int,
        enc_out: wp.array2d(dtype=dtype),  # out (enc, N), feature-major; rows past 3 (1 + 2L) stay 0
    ):
        """gamma(x / scale) = (p, sin(2^k pi p) for k < L, cos(2^k pi p) for k < L), p = x / scale,
        in blocks of three rows (x, y, z), as ``field.positional_encoding`` orders them."""
        i = wp.tid()
        p = x[i] * inv_scale
        for j in range(3):
            enc_out[j, i] = dtype(p[j])
        for k in range(n_freqs):
            f = wp.pow(acc_t(2.0), acc_t(k)) * acc_t(wp.pi)
            for j in range(3):
                enc_out[3 + 3 * k + j, i] = dtype(wp.sin(p[j] * f))
                enc_out[3 + 3 * (n_freqs + k) + j, i] = dtype(wp.cos(p[j] * f))

    for kernel in (encode_kernel, density_mlp_kernel):  # bfloat16 matmuls need this module-wide
        kernel.module.options["enable_backward"] = False
    return encode_kernel, density_mlp_kernel
