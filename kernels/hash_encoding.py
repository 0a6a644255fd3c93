"""Instant-NGP's multiresolution hash encoding (Mueller et al. 2022), forward and backward.

A point u in the unit cube [0, 1]^3 (points outside are clamped onto it) is looked up in L
grids of resolutions N_0 < ... < N_{L-1}. At level l its cell is c = clamp(floor(u N_l), 0,
N_l - 1), its place in the cell r = u N_l - c in [0, 1]^3, and the level's F features are the
trilinear interpolation of the features stored at the cell's 8 corners v = c + b, b in {0,1}^3:

    y_l(u) = sum_b w_b(r) theta_l[idx_l(c + b)],   w_b(r) = prod_a (b_a r_a + (1 - b_a)(1 - r_a))

Level l owns rows offset_l .. offset_l + T_l of one table theta (rows of F features). A coarse
level whose (N_l + 1)^3 corners fit its T_l rows is dense, idx_l(v) = v_x + (N_l + 1)(v_y +
(N_l + 1) v_z); a finer one hashes, as instant-NGP does (uint32 arithmetic, wrapping):

    idx_l(v) = (v_x * 1  XOR  v_y * 2654435761  XOR  v_z * 805459861)  mod  T_l

(a hashed level's T_l is a power of 2, so the mod is a mask).

The encoding is y(u) = (y_0, ..., y_{L-1}), L F columns, level-major. Its derivatives:

    d y_l / d theta_l[idx_l(c + b)] = w_b(r)            (scattered with atomic adds: corners of
                                                         many points share rows, collisions too)
    d y_l / d u_a = N_l sum_b (d w_b / d r_a) theta_l[idx_l(c + b)]   (0 where u_a was clamped)

One thread per (level, point) for the forward and the table gradient, level-major, so that
neighbouring threads (neighbouring samples of a ray) read neighbouring rows of one level's
table, which the cache keeps (point-major threads jump between all L tables: on one CPU core
the forward took 2.x longer); one per point (all levels) for the point gradient, so that it
needs no atomics. A row of F features is one Warp
vector (F in :data:`FEATURE_COUNTS`), so that a corner's features are read, weighted and summed
in registers; every kernel is declared for each F and for float32 and float64.
"""

from typing import Any

import warp as wp

from ._generic import FLOAT_TYPES

FEATURE_COUNTS = (1, 2, 4, 8)
PRIME_Y = wp.constant(wp.uint32(2654435761))
PRIME_Z = wp.constant(wp.uint32(805459861))


@wp.func
def corner_index(vx: int, vy: int, vz: int, resolution: int, size: int, dense: int):
    """idx_l(v): the row of corner v within its level's T_l rows."""
    if dense != 0:
        side = resolution + 1
        return vx + side * (vy + side * vz)
    h = wp.uint32(vx) ^ (wp.uint32(vy) * PRIME_Y) ^ (wp.uint32(vz) * PRIME_Z)
    return int(h & wp.uint32(size - 1))  # mod T_l: a hashed level's T_l is a power of 2


@wp.func
def corner_weight(bit: int, r: Any):
    """The 1-d factor of w_b: r where the corner's bit is 1, 1 - r where it is 0."""
    if bit != 0:
        return r
    return type(r)(1.0) - r


@wp.func
def axis_cell(x: Any, res: int):
    """(c, r) along one axis at resolution N: c = clamp(floor(x N), 0, N - 1) of x clamped onto
    [0, 1], and r = x N - c, the place in the cell."""
    p = wp.clamp(x, type(x)(0.0), type(x)(1.0)) * type(x)(float(res))
    c = wp.clamp(int(wp.floor(p)), 0, res - 1)
    return c, p - type(x)(float(c))


@wp.func
def corner_row(b: int, cx: int, cy: int, cz: int, res: int, offset: int, size: int, dense: int):
    """The table row of corner c + b of cell c, b's bits (x, y, z) = (b & 1, b >> 1 & 1, b >> 2)."""
    return offset + corner_index(cx + (b & 1), cy + ((b >> 1) & 1), cz + ((b >> 2) & 1), res,
                                 size, dense)


@wp.func
def corner_w(b: int, rx: Any, ry: Any, rz: Any):
    """w_b(r) of corner b."""
    wx = corner_weight(b & 1, rx)
    return wx * corner_weight((b >> 1) & 1, ry) * corner_weight((b >> 2) & 1, rz)


@wp.kernel
def hash_encode(
    u: wp.array2d(dtype=Any),  # (N, 3) points in the unit cube
    resolutions: wp.array(dtype=wp.int32),  # (L,) N_l
    offsets: wp.array(dtype=wp.int32),  # (L,) first row of each level
    sizes: wp.array(dtype=wp.int32),  # (L,) T_l
    dense: wp.array(dtype=wp.int32),  # (L,) 1: dense level, 0: hashed
    table: wp.array(dtype=Any),  # (rows,) of F-vectors: theta
    out: wp.array2d(dtype=Any),  # out (N, L) of F-vectors: y_l(u) = sum_b w_b theta_l[idx]
):
    l, i = wp.tid()  # level-major: neighbouring threads, neighbouring points of one level
    res = resolutions[l]
    cx, rx = axis_cell(u[i, 0], res)
    cy, ry = axis_cell(u[i, 1], res)
    cz, rz = axis_cell(u[i, 2], res)
    acc = out.dtype()
    for b in range(8):
        row = corner_row(b, cx, cy, cz, res, offsets[l], sizes[l], dense[l])
        acc = acc + corner_w(b, rx, ry, rz) * table[row]
    out[i, l] = acc


@wp.kernel
def hash_encode_table_grad(
    u: wp.array2d(dtype=Any),  # (N, 3)
    resolutions: wp.array(dtype=wp.int32),
    offsets: wp.array(dtype=wp.int32),
    sizes: wp.array(dtype=wp.int32),
    dense: wp.array(dtype=wp.int32),
    grad_out: wp.array2d(dtype=Any),  # (N, L) of F-vectors: dLoss / dy
    grad_table: wp.array(dtype=Any),  # in/out (rows,) of F-vectors: += w_b dLoss / dy_l
    skip_zero: int,  # 1: a point whose dLoss / dy_l is 0 adds nothing (no atomic adds)
):
    l, i = wp.tid()  # level-major: neighbouring threads, neighbouring points of one level
    g = grad_out[i, l]
    if skip_zero != 0 and wp.max(wp.abs(g)) == u.dtype(0.0):
        # e.g. the padding of a fixed-size sample buffer: one point, outside the box, so that
        # its atomic adds of 0 would all go to the same 8 rows of each level
        return
    res = resolutions[l]
    cx, rx = axis_cell(u[i, 0], res)
    cy, ry = axis_cell(u[i, 1], res)
    cz, rz = axis_cell(u[i, 2], res)
    for b in range(8):
        row = corner_row(b, cx, cy, cz, res, offsets[l], sizes[l], dense[l])
        wp.atomic_add(grad_table, row, corner_w(b, rx, ry, rz) * g)


@wp.kernel
def hash_encode_point_grad(
    u: wp.array2d(dtype=Any),  # (N, 3)
    resolutions: wp.array(dtype=wp.int32),
    offsets: wp.array(dtype=wp.int32),
    sizes: wp.array(dtype=wp.int32),
    dense: wp.array(dtype=wp.int32),
    table: wp.array(dtype=Any),  # (rows,) of F-vectors
    grad_out: wp.array2d(dtype=Any),  # (N, L) of F-vectors
    grad_u: wp.array2d(dtype=Any),  # out (N, 3): sum_l sum_f dLoss/dy_lf d y_lf / d u
):
    i = wp.tid()
    one = u.dtype(1.0)
    zero = u.dtype(0.0)
    g = wp.vector(zero, zero, zero)
    for l in range(resolutions.shape[0]):
        res = resolutions[l]
        scale = u.dtype(float(res))
        cx, rx = axis_cell(u[i, 0], res)
        cy, ry = axis_cell(u[i, 1], res)
        cz, rz = axis_cell(u[i, 2], res)
        go = grad_out[i, l]
        for b in range(8):
            bx = b & 1
            by = (b >> 1) & 1
            bz = (b >> 2) & 1
            wx = corner_weight(bx, rx)
            wy = corner_weight(by, ry)
            wz = corner_weight(bz, rz)
            row = corner_row(b, cx, cy, cz, res, offsets[l], sizes[l], dense[l])
            value = wp.dot(go, table[row])  # sum_f dLoss/dy_lf theta[row, f]
            # d w_b / d r_a: the a-th factor replaced by +1 (bit 1) or -1 (bit 0)
            g[0] += scale * u.dtype(float(2 * bx - 1)) * wy * wz * value
            g[1] += scale * wx * u.dtype(float(2 * by - 1)) * wz * value
            g[2] += scale * wx * wy * u.dtype(float(2 * bz - 1)) * value
    for a in range(3):
        if u[i, a] < zero or u[i, a] > one:  # clamped: the encoding does not move with u_a
            g[a] = zero
        grad_u[i, a] = g[a]


def feature_type(T, n_features: int):
    """The Warp vector type of a table row: F features of scalar type T."""
    return wp.types.vector(length=n_features, dtype=T)


def _declare(kernel, vector_args):
    """kernel.overloads_by[(T, F)]: ``kernel`` declared for scalar T and F features, the
    arguments named in ``vector_args`` arrays of F-vectors."""
    kernel.overloads_by = {}
    for T in FLOAT_TYPES:
        for F in FEATURE_COUNTS:
            signature = {}
            for name, a in kernel.func.__annotations__.items():
                if name == "return":
                    continue
                if getattr(a, "dtype", None) is Any:
                    a = wp.array(dtype=feature_type(T, F) if name in vector_args else T, ndim=a.ndim)
                signature[name] = a
            kernel.overloads_by[(T, F)] = wp.overload(kernel, signature)


_declare(hash_encode, ("table", "out"))
_declare(hash_encode_table_grad, ("grad_out", "grad_table"))
_declare(hash_encode_point_grad, ("table", "grad_out"))
