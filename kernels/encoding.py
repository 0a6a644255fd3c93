"""NeRF's positional encoding, written in one launch into the MLP's padded input rows.

For points p (N, 3) and L frequencies, columns ``first`` onwards of each row of ``out``:

    gamma(p) = (p, sin(2^0 pi p), ..., sin(2^(L-1) pi p), cos(2^0 pi p), ..., cos(2^(L-1) pi p)),

then zeros to the end of the row; column first + 3 + 3k + a holds sin(2^k pi p_a) and the cos
block follows the sin block (``picawarp.field.positional_encoding``'s layout). The angle
2^k pi p_a is rounded as torch rounds it: (2^k pi, in float32) * p_a, then sin and cos in float32,
rounded once to out's dtype. One thread per output element, so that writes are coalesced.
Columns before ``first`` are left alone (the caller's, e.g. a feature vector).
"""

from typing import Any

import warp as wp

PI = wp.constant(wp.float32(3.141592653589793))
OUT_TYPES = (wp.float32, wp.bfloat16)


def encoded_size(n_freqs: int) -> int:
    """Columns of gamma(p) for L = n_freqs: 3 (1 + 2 L)."""
    return 3 * (1 + 2 * n_freqs)


@wp.kernel
def encode_positions(
    p: wp.array2d(dtype=wp.float32),  # (N, 3)
    n_freqs: int,  # L
    first: int,  # the column where gamma(p) begins
    out: wp.array2d(dtype=Any),  # (N, C), C >= first + 3 (1 + 2 L); written from column first on
):
    i, j = wp.tid()  # row, column - first
    k3 = 3 * n_freqs
    value = float(0.0)  # the padding past gamma(p)
    if j < 3:
        value = p[i, j]
    elif j < 3 + 2 * k3:
        block = (j - 3) // k3  # 0: sin, 1: cos
        within = (j - 3) - block * k3  # 3 k + a
        scale = float(1 << (within // 3)) * PI  # 2^k pi, rounded to float32 as torch rounds it
        angle = scale * p[i, within % 3]
        if block == 0:
            value = wp.sin(angle)
        else:
            value = wp.cos(angle)
    out[i, first + j] = out.dtype(value)


encode_positions.out_overloads = {
    T: wp.overload(encode_positions, {"p": wp.array2d(dtype=wp.float32), "n_freqs": int,
                                      "first": int, "out": wp.array2d(dtype=T)})
    for T in OUT_TYPES}
