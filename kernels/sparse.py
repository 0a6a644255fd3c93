"""Sparse linear algebra on vec3 vectors (float64): x, y and z of n points solved together,
A (x) I_3 for a scalar n x n matrix A in CSR (row r's entries [offsets[r], offsets[r + 1])).

    csr_product     z = alpha A x + beta y
    jacobi_product  z = alpha D^-1 x + beta y            (D the diagonal of A)
    jacobi_sweep    z = x + omega D^-1 (b - A x)        (one damped Jacobi step for A x = b)
    dense_product   z = M x                             (M dense, row-major n x m)

z may be y in the first two (each thread reads its own row's y before writing z); it must be
neither x nor b in the sweep.
"""

import warp as wp


@wp.kernel
def csr_product(
    offsets: wp.array(dtype=wp.int32),  # (n + 1,)
    columns: wp.array(dtype=wp.int32),
    values: wp.array(dtype=wp.float64),
    x: wp.array(dtype=wp.vec3d),
    y: wp.array(dtype=wp.vec3d),
    alpha: wp.float64,
    beta: wp.float64,
    z: wp.array(dtype=wp.vec3d),  # out: z = alpha A x + beta y
):
    r = wp.tid()
    s = wp.vec3d()
    for p in range(offsets[r], offsets[r + 1]):
        s += values[p] * x[columns[p]]
    if beta == wp.float64(0.0):
        z[r] = alpha * s
    else:
        z[r] = alpha * s + beta * y[r]


@wp.kernel
def jacobi_product(
    inverse_diagonal: wp.array(dtype=wp.float64),  # 1 / A_rr
    x: wp.array(dtype=wp.vec3d),
    y: wp.array(dtype=wp.vec3d),
    alpha: wp.float64,
    beta: wp.float64,
    z: wp.array(dtype=wp.vec3d),  # out: z = alpha D^-1 x + beta y
):
    r = wp.tid()
    if beta == wp.float64(0.0):
        z[r] = alpha * inverse_diagonal[r] * x[r]
    else:
        z[r] = alpha * inverse_diagonal[r] * x[r] + beta * y[r]


@wp.kernel
def jacobi_sweep(
    offsets: wp.array(dtype=wp.int32),
    columns: wp.array(dtype=wp.int32),
    values: wp.array(dtype=wp.float64),
    inverse_diagonal: wp.array(dtype=wp.float64),
    omega: wp.float64,
    x: wp.array(dtype=wp.vec3d),
    b: wp.array(dtype=wp.vec3d),
    z: wp.array(dtype=wp.vec3d),  # out: z = x + omega D^-1 (b - A x)
):
    r = wp.tid()
    s = wp.vec3d()
    for p in range(offsets[r], offsets[r + 1]):
        s += values[p] * x[columns[p]]
    z[r] = x[r] + omega * inverse_diagonal[r] * (b[r] - s)


@wp.kernel
def dense_product(
    matrix: wp.array2d(dtype=wp.float64),  # (n, m)
    x: wp.array(dtype=wp.vec3d),  # (m,)
    z: wp.array(dtype=wp.vec3d),  # out (n,): z = M x
):
    r = wp.tid()
    s = wp.vec3d()
    for c in range(matrix.shape[1]):
        s += matrix[r, c] * x[c]
    z[r] = s
