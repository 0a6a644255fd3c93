"""A smoothed-aggregation multigrid V-cycle (Vanek, Mandel & Brezina 1996) for a symmetric
positive definite sparse matrix A: the preconditioner of Liu & Jacobson's global step when it
is solved by conjugate gradients on a device (``stylize.cubify``).

Set up once on the host (scipy), level by level until at most ``COARSEST`` unknowns remain:

- aggregates: greedy, on the graph of A's off-diagonal entries: every node whose neighbours
  are all free roots an aggregate of itself and them; the nodes left join the neighbouring
  aggregate they are most strongly joined to (|A_ij|), or root one of their own;
- T (n x n_c): 1 / sqrt(|aggregate|) at (i, aggregate of i) (the constants, a Laplacian's
  near null space, kept exactly on the coarse level);
- P = (I - omega D^-1 A) T, omega = 4 / (3 rho(D^-1 A)) (rho by power iteration): T smoothed
  by one Jacobi step; R = P^T; the coarse matrix A_c = R A P; on the coarsest, A^-1 (dense).

The V-cycle z = M b of each level, applied on the device (``kernels/sparse.py``, x, y and z of
vec3 unknowns together):

    x = omega D^-1 b                      (one damped Jacobi step from 0)
    x = x + P M_c (R (b - A x))           (the coarse correction; M_c the next level's cycle)
    z = x + omega D^-1 (b - A x)          (one more Jacobi step)

Both Jacobi steps are the same symmetric smoother, so M is symmetric positive definite, as
conjugate gradients need. What it saves against Jacobi preconditioning: docs/stylization.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import warp as wp
import warp.optim.linear

from picawarp.kernels import sparse as kernels

COARSEST = 400  # unknowns of the coarsest level, solved by its dense inverse
MAX_LEVELS = 12
POWER_ITERATIONS = 20  # for rho(D^-1 A)


def aggregates(A: sp.csr_matrix) -> tuple[np.ndarray, int]:
    """((n,) the aggregate of every node, the number of aggregates): greedy, on A's graph."""
    n = A.shape[0]
    indptr, indices = A.indptr, A.indices
    strength = np.abs(A.data)
    label = np.full(n, -1, dtype=np.int64)
    count = 0
    for i in range(n):  # pass 1: roots whose neighbourhoods are free
        if label[i] >= 0:
            continue
        around = indices[indptr[i]:indptr[i + 1]]
        if np.all(label[around] < 0):
            label[around] = count
            label[i] = count
            count += 1
    for i in np.nonzero(label < 0)[0]:  # pass 2: the rest join the strongest-joined neighbour's
        around = indices[indptr[i]:indptr[i + 1]]
        joined = label[around] >= 0
        if joined.any():
            label[i] = label[around[joined][np.argmax(strength[indptr[i]:indptr[i + 1]][joined])]]
        else:
            label[i] = count
            count += 1
    return label, count


def spectral_radius(M: sp.csr_matrix, iterations: int = POWER_ITERATIONS, seed: int = 0) -> float:
    """rho(M) of a matrix similar to a symmetric positive semi-definite one, by power iteration
    (from below: a few percent under at worst)."""
    x = np.random.default_rng(seed).normal(size=M.shape[0])
    rho = 0.0
    for _ in range(iterations):
        y = M @ x
        rho = float(np.linalg.norm(y) / np.linalg.norm(x))
        x = y / max(np.linalg.norm(y), 1e-300)
    return rho


@dataclass
class Level:
    A: sp.csr_matrix
    inverse_diagonal: np.ndarray | None = None
    omega: float = 0.0
    P: sp.csr_matrix | None = None
    R: sp.csr_matrix | None = None
    inverse: np.ndarray | None = None  # the coarsest level's dense A^-1


def hierarchy(A, coarsest: int = COARSEST, max_levels: int = MAX_LEVELS) -> list[Level]:
    """The levels of the smoothed-aggregation V-cycle of A (module docstring)."""
    A = sp.csr_matrix(A, dtype=np.float64)
    A.sort_indices()
    levels = []
    while A.shape[0] > coarsest and len(levels) < max_levels - 1:
        n = A.shape[0]
        inverse_diagonal = 1.0 / A.diagonal()
        label, count = aggregates(A)
        if count >= n:  # nothing to coarsen (no edges)
            break
        size = np.bincount(label, minlength=count).astype(np.float64)
        T = sp.csr_matrix((1.0 / np.sqrt(size[label]), (np.arange(n), label)), shape=(n, count))
        DA = (sp.diags(inverse_diagonal) @ A).tocsr()
        omega = 4.0 / (3.0 * spectral_radius(DA))
        P = (T - omega * (DA @ T)).tocsr()
        R = P.T.tocsr()
        P.sort_indices()
        R.sort_indices()
        levels.append(Level(A, inverse_diagonal, omega, P, R))
        A = (R @ A @ P).tocsr()
        A.sort_indices()
    levels.append(Level(A, inverse=np.linalg.inv(A.toarray())))
    return levels


def _csr_arrays(M: sp.csr_matrix, device):
    return (wp.array(M.indptr.astype(np.int32), dtype=wp.int32, device=device),
            wp.array(M.indices.astype(np.int32), dtype=wp.int32, device=device),
            wp.array(M.data.astype(np.float64), dtype=wp.float64, device=device))


class VCycle:
    """The V-cycle of :func:`hierarchy` on a Warp device, as the ``warp.optim.linear``
    preconditioner ``operator`` (z = alpha M x + beta y)."""

    def __init__(self, A, device):
        self.device = d = wp.get_device(device)
        self.levels = hierarchy(A)
        self.arrays = []
        for level in self.levels:
            n = level.A.shape[0]
            arrays = {"n": n, "b": wp.zeros(n, dtype=wp.vec3d, device=d), "x": wp.zeros(n, dtype=wp.vec3d, device=d),
                      "out": wp.zeros(n, dtype=wp.vec3d, device=d)}
            if level.inverse is None:
                arrays.update(A=_csr_arrays(level.A, d), P=_csr_arrays(level.P, d), R=_csr_arrays(level.R, d),
                              inverse_diagonal=wp.array(level.inverse_diagonal, dtype=wp.float64, device=d),
                              omega=wp.float64(level.omega),
                              residual=wp.zeros(n, dtype=wp.vec3d, device=d))
            else:
                arrays["inverse"] = wp.array(level.inverse, dtype=wp.float64, device=d)
            self.arrays.append(arrays)
        n = self.levels[0].A.shape[0]
        self.operator = warp.optim.linear.LinearOperator((n, n), wp.float64, d, self.matvec)

    def cycle(self, b, out, level: int = 0):
        """out = M_level b (out distinct from b)."""
        a, d = self.arrays[level], self.device
        if "inverse" in a:
            wp.launch(kernels.dense_product, dim=a["n"], device=d, inputs=[a["inverse"], b], outputs=[out])
            return
        x, residual, coarse = a["x"], a["residual"], self.arrays[level + 1]
        wp.launch(kernels.jacobi_product, dim=a["n"], device=d,
                  inputs=[a["inverse_diagonal"], b, b, a["omega"], wp.float64(0.0)], outputs=[x])
        wp.launch(kernels.csr_product, dim=a["n"], device=d,
                  inputs=[*a["A"], x, b, wp.float64(-1.0), wp.float64(1.0)], outputs=[residual])
        wp.launch(kernels.csr_product, dim=coarse["n"], device=d,
                  inputs=[*a["R"], residual, coarse["b"], wp.float64(1.0), wp.float64(0.0)], outputs=[coarse["b"]])
        self.cycle(coarse["b"], coarse["out"], level + 1)
        wp.launch(kernels.csr_product, dim=a["n"], device=d,
                  inputs=[*a["P"], coarse["out"], x, wp.float64(1.0), wp.float64(1.0)], outputs=[x])
        wp.launch(kernels.jacobi_sweep, dim=a["n"], device=d,
                  inputs=[*a["A"], a["inverse_diagonal"], a["omega"], x, b], outputs=[out])

    def matvec(self, x, y, z, alpha, beta):
        """z = alpha M x + beta y."""
        if alpha == 1.0 and beta == 0.0 and z.ptr != x.ptr:
            self.cycle(x, z)
            return
        top = self.arrays[0]
        self.cycle(x, top["out"])
        wp.launch(kernels.jacobi_product, dim=top["n"], device=self.device,  # (D^-1 as the identity)
                  inputs=[self._ones(), top["out"], y, wp.float64(alpha), wp.float64(beta)], outputs=[z])

    def _ones(self):
        if not hasattr(self, "_one"):
            self._one = wp.full(self.arrays[0]["n"], 1.0, dtype=wp.float64, device=self.device)
        return self._one
