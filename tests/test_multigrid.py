"""The smoothed-aggregation V-cycle (stylize.multigrid) against a numpy V-cycle of its own
levels, its symmetry and definiteness, its hierarchy, and conjugate gradients with it against
Jacobi preconditioning."""

import numpy as np
import pytest
import scipy.sparse as sp
import trimesh
import warp as wp
import warp.optim.linear
from scipy.spatial.transform import Rotation

from picawarp.stylize import cubify, multigrid


def laplacian(rng, subdivisions=3):
    """L_ff of the global step of a randomly jittered, stretched icosphere (one pinned vertex)."""
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    edge = float(np.mean(sphere.edges_unique_length))
    v = sphere.vertices * rng.uniform(0.5, 2.0, 3) + rng.uniform(-edge, edge, sphere.vertices.shape) / 4
    v = v @ Rotation.random(random_state=rng.integers(1 << 31)).as_matrix().T
    return cubify.CubifySystem(v, sphere.faces).L_free.tocsr()


def numpy_cycle(levels, b, level=0):
    """z = M b by the module docstring's three lines, in numpy."""
    L = levels[level]
    if L.inverse is not None:
        return L.inverse @ b
    x = L.omega * L.inverse_diagonal[:, None] * b
    x = x + L.P @ numpy_cycle(levels, L.R @ (b - L.A @ x), level + 1)
    return x + L.omega * L.inverse_diagonal[:, None] * (b - L.A @ x)


def apply(cycle, b):
    out = wp.zeros(len(b), dtype=wp.vec3d, device=cycle.device)
    cycle.operator.matvec(wp.array(b, dtype=wp.vec3d, device=cycle.device), out, out, 1.0, 0.0)
    return out.numpy()


DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.cuda)]


def test_the_hierarchy_coarsens_a_laplacian_and_keeps_the_constants():
    rng = np.random.default_rng()
    A = laplacian(rng, subdivisions=4)
    levels = multigrid.hierarchy(A, coarsest=50)
    sizes = [level.A.shape[0] for level in levels]
    assert len(levels) >= 3 and all(a > 3 * b for a, b in zip(sizes, sizes[1:]))
    assert sizes[-1] <= 50 and np.allclose(levels[-1].inverse @ levels[-1].A.toarray(), np.eye(sizes[-1]), atol=1e-8)
    for fine, coarse in zip(levels, levels[1:]):
        assert abs(fine.R - fine.P.T).max() == 0
        assert abs(coarse.A - fine.R @ fine.A @ fine.P).max() < 1e-12 * abs(fine.A).max()
        label, count = multigrid.aggregates(fine.A)
        assert count == coarse.A.shape[0] and label.min() == 0 and np.bincount(label).min() >= 1
        # each aggregate is joined up in A's graph
        for agg in rng.choice(count, 10, replace=False):
            members = np.nonzero(label == agg)[0]
            sub = fine.A[members][:, members]
            assert sp.csgraph.connected_components(sub, directed=False)[0] == 1
        assert 0 < fine.omega < 4.0 / 3.0


@pytest.mark.parametrize("device", DEVICES)
def test_the_device_v_cycle_is_numpys_and_symmetric_positive_definite(device):
    rng = np.random.default_rng()
    A = laplacian(rng)
    cycle = multigrid.VCycle(A, device)
    b, c = rng.normal(size=(2, A.shape[0], 3))
    Mb, Mc = apply(cycle, b), apply(cycle, c)
    np.testing.assert_allclose(Mb, numpy_cycle(cycle.levels, b), rtol=1e-10, atol=1e-10 * np.abs(Mb).max())
    assert np.sum(Mb * c) == pytest.approx(np.sum(b * Mc), rel=1e-9)
    assert np.einsum("ij,ij->j", Mb, b).min() > 0
    # the general form z = alpha M x + beta y
    z = wp.array(c, dtype=wp.vec3d, device=device)
    cycle.operator.matvec(wp.array(b, dtype=wp.vec3d, device=device), z, z, -0.5, 2.0)
    np.testing.assert_allclose(z.numpy(), -0.5 * Mb + 2.0 * c, rtol=1e-10, atol=1e-10)


def test_conjugate_gradients_with_the_v_cycle_take_far_fewer_iterations_than_with_jacobi():
    rng = np.random.default_rng()
    A = laplacian(rng, subdivisions=4)
    exact = rng.normal(size=(A.shape[0], 3))
    b = wp.array(A @ exact, dtype=wp.vec3d)
    n = A.shape[0]
    step = cubify.DeviceGlobalStep.__new__(cubify.DeviceGlobalStep)  # its product alone
    step.device = wp.get_device("cpu")
    step.offsets, step.columns, step.values = (wp.array(a, dtype=t) for a, t in (
        (A.indptr.astype(np.int32), wp.int32), (A.indices.astype(np.int32), wp.int32), (A.data, wp.float64)))
    step.inverse_diagonal = wp.array(1.0 / A.diagonal(), dtype=wp.float64)
    operator = warp.optim.linear.LinearOperator((n, n), wp.float64, "cpu", step.product)
    taken = {}
    for name, M in (("multigrid", multigrid.VCycle(A, "cpu").operator),
                    ("jacobi", warp.optim.linear.LinearOperator((n, n), wp.float64, "cpu", step.jacobi))):
        x = wp.zeros(n, dtype=wp.vec3d)
        iterations, _, _ = warp.optim.linear.cg(operator, b, x, tol=1e-8, atol=0.0, M=M, check_every=1)
        assert np.abs(x.numpy() - exact).max() < 1e-5 * np.abs(exact).max()
        taken[name] = iterations
    assert taken["multigrid"] * 5 < taken["jacobi"]
