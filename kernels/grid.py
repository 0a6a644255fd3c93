"""The PicaNeRF grid: jittered cell samples, the central-difference stencil, and its gradient.

The domain [-W/2, W/2]^3 is cut into G^3 cubic cells of side a = W/G. Cell c (0 <= c < G^3)
has integer coordinates (i, j, k) = (c // G^2, (c // G) % G, c % G) and one sample

    p_c = -W/2 + ((i, j, k) + u_c) a,   u_c ~ U[0, 1)^3

drawn from Warp's counter-based RNG seeded with (seed, c): three draws of one state, so
p_c depends on (seed, c) alone, never on how the cells are split into chunks. (In float32 a
sample within an ulp of its cell's upper face may round onto it; float64 keeps it inside.)

Central differences, with e_k the unit vector of axis k and step h:

    stencil: q_{6c + 2k} = p_c + h e_k,   q_{6c + 2k + 1} = p_c - h e_k,   k = 0, 1, 2
    grad_k sigma(p_c) ~= (sigma(q_{6c+2k}) - sigma(q_{6c+2k+1})) / 2h      (error h^2/6 sigma''')

The assembly is linear in sigma, so its backward is the transpose:

    dL/dsigma(q_{6c+2k}) = dL/dg_{c,k} / 2h,   dL/dsigma(q_{6c+2k+1}) = -dL/dg_{c,k} / 2h

Skipping empty space: ``near_occupied`` marks the cells whose extent, grown by a margin (the
stencil's reach and some slack), meets a cell that an occupancy grid marks occupied; it reads a
summed-area table of the occupancy grid, so a cell costs 8 lookups whatever its size.
"""

from typing import Any

import warp as wp

from ._generic import overload_floats

STENCIL_POINTS = wp.constant(6)  # points of the central-difference stencil per cell


@wp.kernel
def cell_samples(
    cells: wp.array(dtype=wp.int32),  # (n,) cell indices c
    grid: int,  # G
    width: Any,  # W
    seed: int,
    p: wp.array2d(dtype=Any),  # out (n, 3): sample of cell cells[tid]
):
    t = wp.tid()
    c = cells[t]
    a = width / type(width)(grid)  # cell side W / G
    lo = -width / type(width)(2.0)
    ijk = wp.vec3i(c // (grid * grid), (c // grid) % grid, c % grid)
    state = wp.rand_init(seed, c)
    for k in range(3):
        u = type(width)(wp.randf(state))  # U[0, 1)
        p[t, k] = lo + (type(width)(ijk[k]) + u) * a  # -W/2 + (ijk + u) a


@wp.kernel
def stencil(
    p: wp.array2d(dtype=Any),  # (n, 3) cell samples
    h: Any,  # step
    q: wp.array2d(dtype=Any),  # out (6n, 3): q[6c + 2k] = p_c + h e_k, q[6c + 2k + 1] = p_c - h e_k
):
    c, k = wp.tid()
    plus = STENCIL_POINTS * c + 2 * k
    for m in range(3):
        q[plus, m] = p[c, m]
        q[plus + 1, m] = p[c, m]
    q[plus, k] = p[c, k] + h
    q[plus + 1, k] = p[c, k] - h


@wp.kernel
def fd_gradient(
    sigma: wp.array(dtype=Any),  # (6n,) sigma at the stencil points
    h: Any,
    g: wp.array2d(dtype=Any),  # out (n, 3)
):
    c, k = wp.tid()
    plus = STENCIL_POINTS * c + 2 * k
    g[c, k] = (sigma[plus] - sigma[plus + 1]) / (type(h)(2.0) * h)  # (sigma(p + h e_k) - sigma(p - h e_k)) / 2h


@wp.kernel
def fd_gradient_backward(
    grad_g: wp.array2d(dtype=Any),  # (n, 3) dL/dg
    h: Any,
    grad_sigma: wp.array(dtype=Any),  # out (6n,) dL/dsigma at the stencil points
):
    c, k = wp.tid()
    plus = STENCIL_POINTS * c + 2 * k
    d = grad_g[c, k] / (type(h)(2.0) * h)
    grad_sigma[plus] = d  # d g_k / d sigma(p + h e_k) = 1 / 2h
    grad_sigma[plus + 1] = -d  # d g_k / d sigma(p - h e_k) = -1 / 2h


@wp.func
def _axis_range(x0: float, x1: float, lo: float, inv_cell: float, res: int) -> wp.vec2i:
    """Half-open range [a, b) of the occupancy cells along one axis that meet [x0, x1]."""
    a = wp.clamp(int(wp.floor((x0 - lo) * inv_cell)), 0, res)
    b = wp.clamp(int(wp.floor((x1 - lo) * inv_cell)) + 1, 0, res)
    return wp.vec2i(a, b)


@wp.kernel
def near_occupied(
    start: int,  # first cubeness cell of the block
    grid: int,  # G
    width: float,  # W
    margin: float,  # how far outside its cell a cell's evaluations reach (stencil h + slack)
    counts: wp.array3d(dtype=wp.int32),  # (R+1)^3 summed-area table: occupied cells < (i, j, k)
    lo: wp.vec3,  # occupancy grid box corner
    inv_cell: wp.vec3,  # 1 / occupancy cell size
    near: wp.array(dtype=wp.uint8),  # out (n,): 1 where cubeness cell start + tid meets an occupied cell
):
    """Cubeness cell c spans [-W/2 + ijk a, -W/2 + (ijk + 1) a] (a = W/G); grown by ``margin``
    it meets the occupancy cells [i0, i1) x [j0, j1) x [k0, k1); their occupied count is

        S[i1,j1,k1] - S[i0,j1,k1] - S[i1,j0,k1] - S[i1,j1,k0] + S[i0,j0,k1] + S[i0,j1,k0] + S[i1,j0,k0] - S[i0,j0,k0]
    """
    t = wp.tid()
    c = start + t
    a = width / float(grid)
    ijk = wp.vec3i(c // (grid * grid), (c // grid) % grid, c % grid)
    res = wp.vec3i(counts.shape[0] - 1, counts.shape[1] - 1, counts.shape[2] - 1)
    r = wp.vec3i(0, 0, 0)
    s = wp.vec3i(0, 0, 0)
    for k in range(3):
        x0 = -0.5 * width + float(ijk[k]) * a - margin
        ab = _axis_range(x0, x0 + a + 2.0 * margin, lo[k], inv_cell[k], res[k])
        r[k] = ab[0]
        s[k] = ab[1]
    n = (counts[s[0], s[1], s[2]] - counts[r[0], s[1], s[2]] - counts[s[0], r[1], s[2]]
         - counts[s[0], s[1], r[2]] + counts[r[0], r[1], s[2]] + counts[r[0], s[1], r[2]]
         + counts[s[0], r[1], r[2]] - counts[r[0], r[1], r[2]])
    near[t] = wp.uint8(0)
    if n > 0:
        near[t] = wp.uint8(1)


overload_floats(cell_samples)
overload_floats(stencil)
overload_floats(fd_gradient)
overload_floats(fd_gradient_backward)
