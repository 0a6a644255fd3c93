"""The local step of cubic stylization (Liu & Jacobson 2019): one rotation per vertex; and the
global step's conjugate-gradient pieces on a device (the end of this file).

Vertex i owns the half-edges (j -> k) of its incident faces ("spokes and rims"), rest edge
vectors d_jk, deformed ones d~_jk, weights W_jk (libigl's ``cotmatrix`` entry of the edge:
1/2 (cot alpha + cot beta) over the edge's two faces, as the authors' code weights them), its
unit area-weighted normal n_i and penalty k_i = lambda_i a_i (a_i: barycentric area). The local
problem is

    min_{R in SO(3)}  1/2 sum_{f ni i} sum_{(j -> k) in f} W_jk ||R d_jk - d~_jk||^2 + k_i ||R n_i||_1

solved by ADMM on the split z = R n_i, with the scaled dual u and penalty rho:

    S   = sum W_jk d_jk d~_jk^T + rho n_i (z - u)^T          (covariance, 3x3)
    R   = argmax_{R in SO(3)} tr(R S) = V U^T  for S = U Sigma V^T  (orthogonal Procrustes)
    z   = shrink(R n_i + u, k_i / rho),   shrink(x, t) = sign(x) max(|x| - t, 0)
    u  += R n_i - z
    r = ||z - R n_i||  (primal residual),  s = rho ||z - z_old||  (dual residual)
    rho *= tau, u /= tau   if r > mu s;     rho /= tau, u *= tau   if s > mu r
    stop when r < sqrt(6) ABSTOL + RELTOL max(||R n_i||, ||z||)
          and s < sqrt(3) ABSTOL + RELTOL ||rho u||
    (the authors' sqrt(2 nz) and sqrt(nz) with nz = 3)

Warp's ``svd3`` returns U and V with determinant +1 and puts the sign of det(S) on the
smallest singular value, so V U^T is already the SO(3) solution (LAPACK's convention needs
V diag(1, 1, det(V U^T)) U^T). z, u and rho are kept between calls (warm start). A vertex whose
ADMM stops at max_iters unconverged gets its last R (the authors' code leaves that rotation
unwritten) and, unless keep_unconverged, keeps the state it started from, as the authors' code
does (it saves z, u and rho only on convergence).

Two kernels, one launch each, a thread per vertex: ``spokes_rims_covariance`` builds the first
term of S from the deformed positions (and sum W (|d|^2 + |d~|^2) / 2); ``admm_rotations`` runs
the whole ADMM and evaluates E_i at its R, as 1/2 sum W (|d|^2 + |d~|^2) - tr(R S0) + k_i ||R n_i||_1
(the authors' per-vertex ``objVal``).
"""

from typing import Any

import warp as wp

from ._generic import overload_floats


@wp.kernel
def spokes_rims_covariance(
    faces: wp.array2d(dtype=wp.int32),  # (F, 3)
    rest_edges: wp.array2d(dtype=Any),  # (F, 3) vec3: d of edges (0->1, 1->2, 2->0)
    weights: wp.array2d(dtype=Any),  # (F, 3): W of those edges (their cotmatrix entries)
    positions: wp.array(dtype=Any),  # (V,) vec3: deformed vertices
    vf_offsets: wp.array(dtype=wp.int32),  # (V + 1,): faces of i are vf_faces[off[i]:off[i+1]]
    vf_faces: wp.array(dtype=wp.int32),
    covariance: wp.array(dtype=Any),  # out (V,) mat33: S0 = sum W_jk d_jk d~_jk^T
    spread: wp.array(dtype=Any),  # out (V,): sum W_jk (|d_jk|^2 + |d~_jk|^2) / 2
):
    i = wp.tid()
    S = covariance.dtype()  # zero 3x3
    q = spread.dtype(0.0)
    for k in range(vf_offsets[i], vf_offsets[i + 1]):
        f = vf_faces[k]
        p0 = positions[faces[f, 0]]
        p1 = positions[faces[f, 1]]
        p2 = positions[faces[f, 2]]
        for e in range(3):
            d = rest_edges[f, e]
            deformed = p1 - p0
            if e == 1:
                deformed = p2 - p1
            elif e == 2:
                deformed = p0 - p2
            S += weights[f, e] * wp.outer(d, deformed)
            q += weights[f, e] * (wp.dot(d, d) + wp.dot(deformed, deformed))
    covariance[i] = S
    spread[i] = q * spread.dtype(0.5)


@wp.func
def shrink(x: Any, t: Any):
    """Soft thresholding sign(x) max(|x| - t, 0), componentwise: x minus its clamp to [-t, t]."""
    box = type(x)(t, t, t)
    return x - wp.min(wp.max(x, -box), box)


@wp.func
def nearest_rotation(S: Any):
    """argmax_{R in SO(3)} tr(R S): V U^T for S = U Sigma V^T (svd3: det U = det V = +1)."""
    U, sigma, V = wp.svd3(S)
    return V * wp.transpose(U)


@wp.kernel
def admm_rotations(
    covariance: wp.array(dtype=Any),  # (V,) mat33: S0 = sum W_jk d_jk d~_jk^T
    spread: wp.array(dtype=Any),  # (V,): sum W_jk (|d_jk|^2 + |d~_jk|^2) / 2
    normals: wp.array(dtype=Any),  # (V,) vec3: unit n_i
    penalty: wp.array(dtype=Any),  # (V,): lambda_i a_i
    z_state: wp.array(dtype=Any),  # (V,) vec3, in/out
    u_state: wp.array(dtype=Any),  # (V,) vec3, in/out: scaled dual
    rho_state: wp.array(dtype=Any),  # (V,), in/out
    max_iters: int,
    abstol: Any,
    reltol: Any,
    mu: Any,
    tau: Any,
    keep_unconverged: int,  # 1: save the state of an unconverged ADMM too; 0: only a converged one's
    rotations: wp.array(dtype=Any),  # out (V,) mat33
    iterations: wp.array(dtype=wp.int32),  # out (V,): ADMM iterations taken
    energy: wp.array(dtype=Any),  # out (V,): E_i(R) = spread - tr(R S0) + k_i ||R n_i||_1
):
    i = wp.tid()
    S0 = covariance[i]
    n = normals[i]
    k = penalty[i]
    z = z_state[i]
    u = u_state[i]
    rho = rho_state[i]
    root3 = wp.sqrt(type(rho)(3.0))
    root6 = wp.sqrt(type(rho)(6.0))
    R = wp.identity(n=3, dtype=type(rho))
    taken = int(0)
    converged = int(0)
    for it in range(max_iters):
        R = nearest_rotation(S0 + rho * wp.outer(n, z - u))
        Rn = R * n
        z_old = z
        z = shrink(Rn + u, k / rho)
        u = u + Rn - z
        r_norm = wp.length(z - Rn)
        s_norm = rho * wp.length(z - z_old)
        if r_norm > mu * s_norm:
            rho = rho * tau
            u = u / tau
        elif s_norm > mu * r_norm:
            rho = rho / tau
            u = u * tau
        taken = it + 1
        eps_pri = root6 * abstol + reltol * wp.max(wp.length(Rn), wp.length(z))
        eps_dual = root3 * abstol + reltol * rho * wp.length(u)
        if r_norm < eps_pri and s_norm < eps_dual:
            converged = 1
            break
    rotations[i] = R
    if converged == 1 or keep_unconverged == 1:
        z_state[i] = z
        u_state[i] = u
        rho_state[i] = rho
    iterations[i] = taken
    Rn = R * n
    energy[i] = spread[i] - wp.ddot(R, wp.transpose(S0)) + k * (wp.abs(Rn[0]) + wp.abs(Rn[1]) + wp.abs(Rn[2]))


def _vec3(T):
    return wp.types.vector(3, T)


def _mat33(T):
    return wp.types.matrix((3, 3), T)


overload_floats(spokes_rims_covariance, lambda T: {
    "rest_edges": _vec3(T), "positions": _vec3(T), "covariance": _mat33(T)})
overload_floats(admm_rotations, lambda T: {
    "covariance": _mat33(T), "normals": _vec3(T), "z_state": _vec3(T), "u_state": _vec3(T),
    "rotations": _mat33(T)})


# ---- the global step on a device: conjugate gradients on L_ff U_f = (K R)_f - L_fp V_p -------
#
# Rows r are the free vertices f_r. From the last positions U_f, the residual b - L_ff U_f is
# solved for a correction (its tolerance relative to that residual: to the step), added to U_f;
# the products with L_ff and its preconditioner are ``kernels/sparse.py``'s. L_ff (CSR) and the right-hand side's coefficients c_ri
# (CSR of vec3: (K R)_k = sum_i R_i c_ki, c_ki[a] = K[k, 3 i + a]) are float64, and so are
# the positions (one vec3 per vertex: x, y and z solved together, L_ff (x) I_3).


@wp.kernel
def free_rotated_rhs(
    offsets: wp.array(dtype=wp.int32),  # (n + 1,): row r's coefficients are [offsets[r], offsets[r + 1])
    vertices: wp.array(dtype=wp.int32),  # the vertex i of each coefficient
    coefficients: wp.array(dtype=wp.vec3d),  # c_ri
    rotations: wp.array(dtype=wp.mat33d),  # (V,) R_i
    pinned_rhs: wp.array(dtype=wp.vec3d),  # (n,) (L_fp V_p)_r
    b: wp.array(dtype=wp.vec3d),  # out (n,): b_r = sum_i R_i c_ri - (L_fp V_p)_r
):
    r = wp.tid()
    s = wp.vec3d()
    for p in range(offsets[r], offsets[r + 1]):
        s += rotations[vertices[p]] * coefficients[p]
    b[r] = s - pinned_rhs[r]


@wp.func
def max_abs(v: wp.vec3d):
    return wp.max(wp.max(wp.abs(v[0]), wp.abs(v[1])), wp.abs(v[2]))


@wp.kernel
def place_free_vertices(
    free: wp.array(dtype=wp.int32),  # (n,) f_r
    correction: wp.array(dtype=wp.vec3d),  # (n,) the conjugate gradients' step of U_f
    rest: wp.array(dtype=wp.vec3d),  # (V,)
    energy: wp.array(dtype=wp.float64),  # (V,) E_i of the local step
    iterations: wp.array(dtype=wp.int32),  # (V,) its ADMM iterations
    threads: int,
    solution: wp.array(dtype=wp.vec3d),  # in/out (n,): U_f -> U_f + correction
    positions: wp.array(dtype=wp.vec3d),  # in/out (V,): U_prev -> U (U[f_r] = U_f[r])
    partial: wp.array2d(dtype=wp.float64),  # out (threads, 4): this thread's share of the stats
):
    """U_f += correction and U[f_r] = U_f[r], each of ``threads`` threads taking every
    threads-th row and vertex, with its share of (sum E_i, sum of ADMM iterations,
    max |U - U_prev|, max |U - V|)."""
    t = wp.tid()
    moved = wp.float64(0.0)
    total = wp.float64(0.0)
    for r in range(t, free.shape[0], threads):
        v = free[r]
        new = solution[r] + correction[r]
        moved = wp.max(moved, max_abs(new - positions[v]))
        total = wp.max(total, max_abs(new - rest[v]))
        solution[r] = new
        positions[v] = new
    e = wp.float64(0.0)
    taken = wp.float64(0.0)
    for i in range(t, energy.shape[0], threads):
        e += energy[i]
        taken += wp.float64(iterations[i])
    partial[t, 0] = e
    partial[t, 1] = taken
    partial[t, 2] = moved
    partial[t, 3] = total


@wp.kernel
def iteration_stats(
    partial: wp.array2d(dtype=wp.float64),  # (threads, 4) of place_free_vertices
    stats: wp.array(dtype=wp.float64),  # out (4,): sums of columns 0, 1 and maxima of 2, 3
):
    s = wp.float64(0.0)
    taken = wp.float64(0.0)
    moved = wp.float64(0.0)
    total = wp.float64(0.0)
    for t in range(partial.shape[0]):
        s += partial[t, 0]
        taken += partial[t, 1]
        moved = wp.max(moved, partial[t, 2])
        total = wp.max(total, partial[t, 3])
    stats[0] = s
    stats[1] = taken
    stats[2] = moved
    stats[3] = total
