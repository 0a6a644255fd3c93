import json
import subprocess
import sys

import numpy as np
import torch
import pytest
import trimesh
import warp as wp
from scipy.spatial.transform import Rotation

from picawarp.cli import cubify_mesh
from picawarp.geometry import metrics
from picawarp.kernels import cubify as kernels
from picawarp.stylize import cubify

# ---- an independent float64 reference of the local step -------------------------------------

def admm_reference(S0, n, k, z, u, rho, max_iters=100, abstol=1e-5, reltol=1e-3, mu=10.0, tau=2.0):
    """The authors' per-vertex ADMM (fit_rotations_l1.cpp) in numpy: LAPACK SVD with the explicit
    det fix. (R, z, u, rho, iterations, converged), the state (z, u, rho) as saved: the one it
    started from where it did not converge."""
    z0, u0, rho0 = z.copy(), u.copy(), rho
    z, u = z.copy(), u.copy()
    R, taken, converged = np.eye(3), 0, False
    for it in range(max_iters):
        Us, _, Vt = np.linalg.svd(S0 + rho * np.outer(n, z - u))
        R = Vt.T @ np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ Us.T))]) @ Us.T
        Rn = R @ n
        z_old = z
        x = Rn + u
        z = np.sign(x) * np.maximum(np.abs(x) - k / rho, 0.0)
        u = u + Rn - z
        r, s = np.linalg.norm(z - Rn), rho * np.linalg.norm(z - z_old)
        if r > mu * s:
            rho, u = rho * tau, u / tau
        elif s > mu * r:
            rho, u = rho / tau, u * tau
        taken = it + 1
        if (r < np.sqrt(6) * abstol + reltol * max(np.linalg.norm(Rn), np.linalg.norm(z))
                and s < np.sqrt(3) * abstol + reltol * rho * np.linalg.norm(u)):
            converged = True
            break
    if not converged:
        z, u, rho = z0, u0, rho0
    return R, z, u, rho, taken, converged


def random_local_problems(seed, count):
    """Covariances of noisy rotated spokes, unit normals, penalties at the unit-box scale."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(count, 6, 3)) * 0.03
    turn = Rotation.random(count, random_state=seed).as_matrix()
    deformed = np.einsum("nab,nkb->nka", turn, d) + rng.normal(size=(count, 6, 3)) * 0.01
    S0 = np.einsum("nk,nka,nkb->nab", rng.uniform(0.1, 1.0, (count, 6)), d, deformed)
    n = rng.normal(size=(count, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    k = rng.uniform(0.0, 1e-3, count)
    z = n + 0.1 * rng.normal(size=(count, 3))
    u = 0.01 * rng.normal(size=(count, 3))
    rho = rng.uniform(5e-4, 2e-3, count)
    return S0, n, k, z, u, rho


def run_kernel(S0, n, k, z, u, rho, T, device="cpu", max_iters=100):
    vec3, mat33 = wp.types.vector(3, T), wp.types.matrix((3, 3), T)
    count = len(S0)
    put = lambda x, dtype: wp.array(x, dtype=dtype, device=device)  # noqa: E731
    state = [put(z, vec3), put(u, vec3), put(rho, T)]
    R = wp.zeros(count, dtype=mat33, device=device)
    taken = wp.zeros(count, dtype=wp.int32, device=device)
    energy = wp.zeros(count, dtype=T, device=device)
    wp.launch(kernels.admm_rotations, dim=count, device=device,
              inputs=[put(S0, mat33), put(np.zeros(count), T), put(n, vec3), put(k, T), *state,
                      max_iters, T(1e-5), T(1e-3), T(10.0), T(2.0), 0, R, taken, energy])
    return R.numpy().astype(np.float64), *(a.numpy() for a in state), taken.numpy()


needs_cuda = pytest.mark.cuda
DEVICES = ["cpu", pytest.param("cuda", marks=needs_cuda)]


@pytest.mark.parametrize("device", DEVICES)
def test_local_step_matches_float64_numpy_admm_and_is_in_so3(device):
    seed = int(np.random.default_rng().integers(1 << 31))
    print(f"numpy seed {seed}")
    problems = random_local_problems(seed, 400)
    R, z, u, rho, taken = run_kernel(*problems, wp.float64, device)
    ref = [admm_reference(*(p[i] for p in problems)) for i in range(400)]
    assert np.array_equal(taken, [r[4] for r in ref])
    np.testing.assert_allclose(R, np.array([r[0] for r in ref]), atol=1e-10)
    np.testing.assert_allclose(z, np.array([r[1] for r in ref]), atol=1e-10)
    np.testing.assert_allclose(u, np.array([r[2] for r in ref]), atol=1e-10)
    np.testing.assert_allclose(rho, np.array([r[3] for r in ref]), rtol=1e-12)
    # an ADMM stopped unconverged keeps the state it started from (its rotation is written)
    R3, z3, u3, rho3, taken3 = run_kernel(*problems, wp.float64, device, max_iters=3)
    ref3 = [admm_reference(*(p[i] for p in problems), max_iters=3) for i in range(400)]
    stopped = ~np.array([r[5] for r in ref3])
    assert stopped.sum() > 50 and np.all(taken3[stopped] == 3)
    np.testing.assert_array_equal(z3[stopped], problems[3][stopped])
    np.testing.assert_array_equal(rho3[stopped], problems[5][stopped])
    np.testing.assert_allclose(R3, np.array([r[0] for r in ref3]), atol=1e-10)
    np.testing.assert_allclose(z3, np.array([r[1] for r in ref3]), atol=1e-10)
    identity = np.broadcast_to(np.eye(3), R.shape)
    np.testing.assert_allclose(np.einsum("nab,nac->nbc", R, R), identity, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    # float32 kernel: proper rotations as well, close to the float64 ones
    R32 = run_kernel(*problems, wp.float32, device)[0]
    np.testing.assert_allclose(np.linalg.det(R32), 1.0, atol=1e-5)
    assert np.median(np.abs(R32 - R).max(axis=(1, 2))) < 1e-3


def random_mesh(rng, subdivisions=2, open_cap=False):
    """An icosphere with its vertices moved at random (by up to a third of an edge) and turned,
    and optionally a cap cut off (boundary edges: one face each)."""
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    edge = float(np.mean(sphere.edges_unique_length))
    vertices = sphere.vertices * rng.uniform(0.5, 2.0, 3) + rng.uniform(-edge, edge, sphere.vertices.shape) / 3
    vertices = vertices @ Rotation.random(random_state=rng.integers(1 << 31)).as_matrix().T
    faces = sphere.faces
    if open_cap:
        keep = sphere.vertices[faces].mean(axis=1)[:, 2] < 0.6
        faces = faces[keep]
        used = np.unique(faces)
        remap = np.full(len(vertices), -1)
        remap[used] = np.arange(len(used))
        vertices, faces = vertices[used], remap[faces]
    return vertices, faces


def angle_at(p, a, b):
    """The angle at p of the triangle (p, a, b), from arccos of the unit edge vectors."""
    u, v = (a - p) / np.linalg.norm(a - p), (b - p) / np.linalg.norm(b - p)
    return np.arccos(np.clip(u @ v, -1.0, 1.0))


@pytest.mark.parametrize("open_cap", [False, True])
def test_local_weights_are_the_cotmatrix_entries_of_the_edges(open_cap):
    """W of a half-edge (j -> k) = 1/2 sum of cot(angle opposite) over every face of the edge
    (libigl's cotmatrix entry), computed here from angles, face by face; w (the global step's)
    is that face's own cot / 2."""
    seed = int(np.random.default_rng().integers(1 << 31))
    print(f"numpy seed {seed}")
    vertices, faces = random_mesh(np.random.default_rng(seed), open_cap=open_cap)
    solver = cubify.CubicStylizer(vertices, faces, 0.2)
    rest, F = solver.rest, solver.faces
    faces_of_edge = {}
    for f, tri in enumerate(F):
        for e in range(3):
            faces_of_edge.setdefault(frozenset((tri[e], tri[(e + 1) % 3])), []).append(f)
    boundary = 0
    for f, tri in enumerate(F):
        for e in range(3):
            j, k = tri[e], tri[(e + 1) % 3]
            cots = []
            for g in faces_of_edge[frozenset((j, k))]:
                opposite = next(x for x in F[g] if x not in (j, k))
                cots.append(1.0 / np.tan(angle_at(rest[opposite], rest[j], rest[k])))
                if g == f:
                    own = cots[-1]
            boundary += len(cots) == 1
            assert solver.local_weights[f, e] == pytest.approx(0.5 * sum(cots), rel=1e-9, abs=1e-12)
            assert solver.weights[f, e] == pytest.approx(0.5 * own, rel=1e-9, abs=1e-12)
    assert (boundary > 0) == open_cap
    interior = ~np.isclose(solver.local_weights, solver.weights, rtol=1e-6)
    assert interior.sum() >= 3 * len(F) - boundary - 3  # two faces: the weights differ


def test_local_step_energy_covariance_normals_and_areas_against_a_float64_reference():
    """Per vertex, from the mesh directly: a_i = a third of the areas of its faces, n_i = the
    normalized sum of their normals times their areas (libigl's per_vertex_normals, default
    weighting), S0 = sum W d d~^T over the half-edges of its faces, and the kernel's energy
    E_i(R_i) = 1/2 sum W |R_i d - d~|^2 + lambda a_i |R_i n_i|_1 at the rotations it returns."""
    seed = int(np.random.default_rng().integers(1 << 31))
    print(f"numpy seed {seed}")
    rng = np.random.default_rng(seed)
    vertices, faces = random_mesh(rng, open_cap=bool(rng.integers(2)))
    lam = rng.uniform(0.1, 2.0, len(vertices))
    solver = cubify.CubicStylizer(vertices, faces, lam)
    rest, F = solver.rest, solver.faces
    solver.U = rest + 0.02 * rng.normal(size=rest.shape)
    R = solver.local_step()
    S = solver.wp_covariance.numpy()
    energy = solver.wp_energy.numpy()
    for i in rng.choice(len(rest), 25, replace=False):
        around = [tri for tri in F if i in tri]
        area = normal = 0.0
        S_ref = np.zeros((3, 3))
        E_arap = 0.0
        for tri in around:
            a, b, c = rest[tri]
            cross = np.cross(b - a, c - a)
            area += np.linalg.norm(cross) / 2 / 3
            normal = normal + cross  # unit normal times twice the area
            for e in range(3):
                j, k = tri[e], tri[(e + 1) % 3]
                W = 0.0
                for other in F:
                    if j in other and k in other:
                        opposite = next(x for x in other if x not in (j, k))
                        W += 0.5 / np.tan(angle_at(rest[opposite], rest[j], rest[k]))
                d, deformed = rest[k] - rest[j], solver.U[k] - solver.U[j]
                S_ref += W * np.outer(d, deformed)
                E_arap += 0.5 * W * np.sum((R[i] @ d - deformed) ** 2)
        n = normal / np.linalg.norm(normal)
        assert solver.areas[i] == pytest.approx(area, rel=1e-12)
        np.testing.assert_allclose(solver.normals[i], n, atol=1e-12)
        np.testing.assert_allclose(S[i], S_ref, rtol=1e-9, atol=1e-14)
        expected = E_arap + lam[i] * area * np.abs(R[i] @ n).sum()
        assert energy[i] == pytest.approx(expected, rel=1e-8, abs=1e-14)
    # the reported total is the per-face sum of the same energy
    assert solver.last_energy == pytest.approx(solver.energy(solver.U, R), rel=1e-9)


def test_repeated_faces_count_as_often_as_listed():
    """The authors' kleinBottle.obj lists every face twice: accepted (not a non-manifold edge),
    every copy counted, as libigl counts it: the cotmatrix entries and areas double."""
    sphere = trimesh.creation.icosphere(subdivisions=2)
    twice = np.r_[sphere.faces, sphere.faces[:, [1, 2, 0]]]
    cubify.check_mesh(sphere.vertices, twice)
    one = cubify.CubicStylizer(sphere.vertices, sphere.faces, 0.2)
    two = cubify.CubicStylizer(sphere.vertices, twice, 0.2)
    np.testing.assert_allclose(two.local_weights[:len(sphere.faces)], 2 * one.local_weights, rtol=1e-12)
    np.testing.assert_allclose(two.areas, 2 * one.areas, rtol=1e-12)
    np.testing.assert_allclose(two.normals, one.normals, atol=1e-12)
    result = cubify.cubify(sphere.vertices, twice, 1.0)
    assert result.converged and np.all(np.isfinite(result.vertices))
    assert metrics.mesh_cubeness((result.vertices, sphere.faces)) < 1.4


def test_the_authors_admm_start_is_eigens_setrandom_on_glibc_rand():
    """z and u of the first vertices as CubicStylization_Cpp starts them (Eigen 3.4, glibc):
    uniform numbers -1 + 2 rand() / RAND_MAX, z's 3 V first, column by column."""
    z, u = cubify.authors_admm_start(4)
    np.testing.assert_allclose(z[:2], [[0.68037543430941905, -0.21123414636181392, 0.56619844751721171],
                                       [0.59688006695214657, 0.82329471587356862, -0.60489726141323208]],
                               rtol=0, atol=1e-16)
    np.testing.assert_allclose(u[0], [-0.27043105441631332, 0.026801820391231024, 0.90445945034942565],
                               rtol=0, atol=1e-16)
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return
    libc.srand(1)
    assert np.array_equal(cubify.glibc_rand(2000), [libc.rand() for _ in range(2000)])


def test_global_step_minimizes_its_energy_for_fixed_rotations():
    mesh = trimesh.creation.icosphere(subdivisions=2)
    solver = cubify.CubicStylizer(mesh.vertices, mesh.faces, 0.2)
    R = Rotation.from_rotvec(np.random.default_rng(1).normal(size=(len(mesh.vertices), 3)) * 0.3).as_matrix()
    U = solver.global_step(R)
    h = 1e-6
    for i in solver.free[[0, 50, 150]]:
        for a in range(3):
            plus, minus = U.copy(), U.copy()
            plus[i, a] += h
            minus[i, a] -= h
            slope = (solver.energy(plus, R, solver.weights) - solver.energy(minus, R, solver.weights)) / (2 * h)
            assert abs(slope) < 1e-7
    assert np.array_equal(U[solver.pins], solver.rest[solver.pins])


# ---- the algorithm --------------------------------------------------------------------------

@pytest.fixture(scope="module")
def icosphere_result():
    sphere = trimesh.creation.icosphere(subdivisions=4)
    assert len(sphere.vertices) == 2562
    return sphere, cubify.cubify(sphere.vertices, sphere.faces, 0.2)


def test_icosphere_becomes_cubic(icosphere_result):
    sphere, result = icosphere_result
    out = (result.vertices, sphere.faces)
    assert metrics.mesh_cubeness(sphere) == pytest.approx(1.5, abs=0.005)
    assert result.converged
    assert metrics.mesh_cubeness(out) <= 1.2
    assert 0.8 <= metrics.volume_ratio(out, sphere) <= 1.0


def test_energy_at_convergence_is_below_the_start(icosphere_result):
    _, result = icosphere_result
    assert result.energies[-1] < result.initial_energy
    assert result.energies[-1] <= min(result.energies) + 1e-6 * result.initial_energy


@needs_cuda
def test_icosphere_on_cuda():
    sphere = trimesh.creation.icosphere(subdivisions=4)
    result = cubify.cubify(sphere.vertices, sphere.faces, 0.2, device="cuda")
    out = (result.vertices, sphere.faces)
    assert result.converged and metrics.mesh_cubeness(out) <= 1.2
    assert 0.8 <= metrics.volume_ratio(out, sphere) <= 1.0
    assert result.energies[-1] < result.initial_energy


# ---- one system for several lambdas; the global step by conjugate gradients ------------------

def test_a_shared_system_gives_the_vertices_of_a_fresh_one():
    """The lambda-independent part (weights, pins, L, K and L's factor) made once serves
    several lambdas: each result is the one a stylization of its own gives (to 1e-10), with
    pins and turned axes too; a system of another mesh, other pins or axes is refused."""
    rng = np.random.default_rng()
    vertices, faces = random_mesh(rng, subdivisions=3)
    pinned = np.nonzero(vertices[:, 0] > np.quantile(vertices[:, 0], 0.95))[0]
    axes = cubify.rotation_from_degrees(*rng.uniform(-30, 30, 3))
    system = cubify.CubifySystem(vertices, faces, pinned=pinned, axes_rotation=axes)
    lambdas = rng.permutation([0.1, 0.5, 1.0])
    for lam in lambdas:
        shared = cubify.cubify(vertices, faces, lam, pinned=pinned, axes_rotation=axes, system=system)
        fresh = cubify.cubify(vertices, faces, lam, pinned=pinned, axes_rotation=axes)
        assert shared.iterations == fresh.iterations
        assert np.abs(shared.vertices - fresh.vertices).max() < 1e-10
    assert system.factor is system.factor  # factored once
    moved = vertices.copy()
    moved[0] += 1e-3
    for bad in (dict(vertices=moved), dict(pinned=pinned[1:]), dict(axes_rotation=None)):
        args = {**dict(vertices=vertices, pinned=pinned, axes_rotation=axes), **bad}
        with pytest.raises(ValueError, match="CubifySystem"):
            cubify.CubicStylizer(args["vertices"], faces, 0.2, pinned=args["pinned"],
                                 axes_rotation=args["axes_rotation"], system=system)


def test_device_global_step_pieces_against_scipy():
    """The conjugate-gradient global step's right-hand side and product, from their own
    arrays, against the CPU step's: sum_i R_i c_ri - L_fp V_p = (K R)_f - L_fp V_p for random
    rotations, and L_ff x for a random x."""
    rng = np.random.default_rng()
    vertices, faces = random_mesh(rng, open_cap=bool(rng.integers(2)))
    solver = cubify.CubicStylizer(vertices, faces, 0.2, global_solve="cg")
    step = solver.system.device_step("cpu")
    R = Rotation.random(len(vertices), random_state=rng.integers(1 << 31)).as_matrix()
    rotations = wp.array(R, dtype=wp.mat33d)
    n = len(solver.free)
    b = wp.zeros(n, dtype=wp.vec3d)
    wp.launch(kernels.free_rotated_rhs, dim=n, inputs=[step.rhs_offsets, step.rhs_vertices, step.rhs_coefficients,
                                                      rotations, step.pinned_rhs], outputs=[b])
    expected = solver.rotated_rhs(R)[solver.free] - solver.pinned_rhs
    np.testing.assert_allclose(b.numpy(), expected, rtol=1e-12, atol=1e-12 * np.abs(expected).max())
    x = rng.normal(size=(n, 3))
    y = rng.normal(size=(n, 3))
    z = wp.zeros(n, dtype=wp.vec3d)
    step.product(wp.array(x, dtype=wp.vec3d), wp.array(y, dtype=wp.vec3d), z, -2.0, 0.5)
    L = solver.L[solver.free][:, solver.free]
    np.testing.assert_allclose(z.numpy(), -2.0 * (L @ x) + 0.5 * y, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("device", DEVICES)
def test_conjugate_gradient_global_step_matches_the_factor(device, rng):
    """The whole iteration on the device (conjugate gradients from the last positions)
    stylizes as SuperLU's factor on the CPU does: cubeness within 0.005 and the vertices
    within 0.2% of the bounding box's diagonal, in as many iterations to within 10%.
    (The suite's seeded ``rng``: a failure replays with the seed it printed.)"""
    rng = np.random.default_rng(int(torch.randint(2 ** 31, (1,), generator=rng)))
    for _ in range(5):  # a random mesh on which the factor's iterations converge (some oscillate)
        vertices, faces = random_mesh(rng, subdivisions=3)
        lam = float(rng.uniform(0.2, 1.0))
        factor = cubify.cubify(vertices, faces, lam, global_solve="factor")
        if factor.converged:
            break
    cg = cubify.cubify(vertices, faces, lam, device=device, global_solve="cg")
    assert factor.converged and cg.converged
    assert abs(cg.iterations - factor.iterations) <= max(2, 0.1 * factor.iterations)
    diagonal = np.linalg.norm(np.ptp(vertices, axis=0))
    assert np.linalg.norm(cg.vertices - factor.vertices, axis=1).max() < 2e-3 * diagonal
    assert abs(metrics.mesh_cubeness((cg.vertices, faces)) - metrics.mesh_cubeness((factor.vertices, faces))) < 0.005
    np.testing.assert_allclose(cg.energies[:3], factor.energies[:3], rtol=1e-3)
    assert cubify.default_global_solve(device) == ("cg" if device == "cuda" else "factor")


def test_finely_tessellated_cube_stays_a_cube():
    box = trimesh.creation.box()
    for _ in range(4):
        box = box.subdivide()
    result = cubify.cubify(box.vertices, box.faces, 0.2)
    out = (result.vertices, box.faces)
    assert metrics.mesh_cubeness(out) <= 1.001
    assert metrics.chamfer_distance(out, box) <= 0.01


def test_eight_vertex_cube_does_not_stay_a_cube():
    """Its vertex normals point along the diagonals: the L1 term turns the corners."""
    box = trimesh.creation.box()
    result = cubify.cubify(box.vertices, box.faces, 0.2)
    assert metrics.mesh_cubeness((result.vertices, box.faces)) > 1.01


def test_output_is_in_the_input_coordinates():
    sphere = trimesh.creation.icosphere(subdivisions=2)
    base = cubify.cubify(sphere.vertices, sphere.faces, 0.2, max_iters=20).vertices
    moved = cubify.cubify(sphere.vertices * 7.0 + [3.0, -1.0, 20.0], sphere.faces, 0.2, max_iters=20).vertices
    np.testing.assert_allclose(moved, base * 7.0 + [3.0, -1.0, 20.0], atol=1e-8)


def test_axes_rotation_stylizes_in_the_rotated_frame():
    sphere = trimesh.creation.icosphere(subdivisions=2)
    Q = cubify.rotation_from_degrees(10, 20, 30)
    base = cubify.cubify(sphere.vertices, sphere.faces, 0.2, max_iters=20).vertices
    turned = cubify.cubify(sphere.vertices @ Q.T, sphere.faces, 0.2, max_iters=20, axes_rotation=Q).vertices
    np.testing.assert_allclose(turned, base @ Q.T, atol=1e-8)
    assert metrics.mesh_cubeness((turned @ Q, sphere.faces)) < metrics.mesh_cubeness((turned, sphere.faces))


def test_per_vertex_lambda():
    sphere = trimesh.creation.icosphere(subdivisions=2)
    V = len(sphere.vertices)
    same = cubify.cubify(sphere.vertices, sphere.faces, np.full(V, 0.2), max_iters=10).vertices
    np.testing.assert_allclose(same, cubify.cubify(sphere.vertices, sphere.faces, 0.2, max_iters=10).vertices)
    # lambda 0: ARAP alone keeps the shape, exactly from the ADMM start z = n, u = 0; from the
    # authors' random start the first steps' rotations are off by the rho n (z - u)^T term
    exact = cubify.ADMMSettings(authors_start=False)
    still = cubify.cubify(sphere.vertices, sphere.faces, np.zeros(V), max_iters=10, admm=exact)
    assert still.converged
    np.testing.assert_allclose(still.vertices, sphere.vertices, atol=1e-10)
    nearly = cubify.cubify(sphere.vertices, sphere.faces, np.zeros(V))
    assert nearly.converged
    np.testing.assert_allclose(nearly.vertices, sphere.vertices, atol=1e-4)
    upper = sphere.vertices[:, 2] > 0
    half = cubify.cubify(sphere.vertices, sphere.faces, np.where(upper, 1.0, 0.0)).vertices
    top, bottom = (sphere.faces[side[sphere.faces].all(axis=1)] for side in (upper, ~upper))
    assert metrics.mesh_cubeness((half, top)) < metrics.mesh_cubeness((half, bottom)) - 0.05
    assert metrics.mesh_cubeness((half, bottom)) > 1.49


def test_every_connected_component_is_pinned():
    """With one pin for two spheres the Laplacian would be singular."""
    a = trimesh.creation.icosphere(subdivisions=2)
    b = trimesh.creation.icosphere(subdivisions=2)
    b.vertices += [3.0, 0.0, 0.0]
    both = trimesh.util.concatenate([a, b])
    solver = cubify.CubicStylizer(both.vertices, both.faces, 0.2)
    assert len(solver.pins) == 2
    assert np.array_equal(solver.pins, [both.faces[0, 0], both.faces[len(a.faces), 0]])
    result = cubify.cubify(both.vertices, both.faces, 0.5, max_iters=30)
    assert np.all(np.isfinite(result.vertices))
    for half in (slice(0, len(a.faces)), slice(len(a.faces), None)):
        assert metrics.mesh_cubeness((result.vertices, both.faces[half])) < 1.45


def test_pinned_vertices_stay_and_their_component_is_not_moved():
    """User pins keep their rest positions exactly (and replace the component's own pin);
    the free vertices are stylized around them."""
    sphere = trimesh.creation.icosphere(subdivisions=3)
    pinned = np.nonzero(sphere.vertices[:, 0] > 0.8)[0]
    solver = cubify.CubicStylizer(sphere.vertices, sphere.faces, 0.5, pinned=pinned)
    assert np.array_equal(solver.pins, pinned)  # no extra pin: the component has some
    result = cubify.cubify(sphere.vertices, sphere.faces, 0.5, pinned=pinned)
    assert np.abs(result.vertices[pinned] - sphere.vertices[pinned]).max() < 1e-12
    free = np.setdiff1d(np.arange(len(sphere.vertices)), pinned)
    assert np.abs(result.vertices[free] - sphere.vertices[free]).max() > 0.05
    with pytest.raises(ValueError):
        cubify.CubicStylizer(sphere.vertices, sphere.faces, 0.2, pinned=[len(sphere.vertices)])


def test_one_vertex_is_pinned_by_default_and_the_result_turns_about_it():
    """As in the authors' code: F(0, 0) (the first face's first corner) stays exactly where it
    was, and nothing holds the orientation: an ellipsoid turned by 20 degrees about z turns
    back towards the axes as it becomes a box."""
    sphere = trimesh.creation.icosphere(subdivisions=3)
    Q = cubify.rotation_from_degrees(0, 0, 20)
    vertices = (sphere.vertices * [1.6, 1.0, 0.8]) @ Q.T
    faces = np.roll(sphere.faces, 1, axis=0)
    result = cubify.cubify(vertices, faces, 1.0)
    assert np.array_equal(result.pins, [faces[0, 0]])
    assert np.array_equal(result.vertices[faces[0, 0]], vertices[faces[0, 0]])
    def major_axis_angle(v):  # degrees between the x axis and the longest principal axis
        w, vec = np.linalg.eigh(np.cov((v - v.mean(0)).T))
        return np.degrees(np.arccos(abs(vec[0, -1])))
    assert major_axis_angle(vertices) == pytest.approx(20, abs=0.5)
    assert major_axis_angle(result.vertices) < 18


def test_keep_centroid_keeps_the_area_weighted_centroid():
    """With keep_centroid the result is placed where the rest shape was (area-weighted centroid,
    per component), whichever vertex the solver pinned: the same shape with its vertices and
    faces in another order lands in the same place."""
    rng = np.random.default_rng()
    sphere = trimesh.creation.icosphere(subdivisions=3)
    sphere.vertices[:, 0] *= 1.4  # an ellipsoid: L&J move it a lot
    order = rng.permutation(len(sphere.vertices))
    inverse = np.argsort(order)
    a = cubify.cubify(sphere.vertices, sphere.faces, 1.0, keep_centroid=True).vertices
    b = cubify.cubify(sphere.vertices[order], inverse[sphere.faces], 1.0, keep_centroid=True).vertices[inverse]
    areas = cubify.barycentric_areas(sphere.vertices, sphere.faces)
    centroid = lambda v: areas @ v / areas.sum()  # noqa: E731
    assert np.abs(centroid(a) - centroid(sphere.vertices)).max() < 1e-9
    assert np.abs(a - b).max() < 1e-3
    plain = cubify.cubify(sphere.vertices, sphere.faces, 1.0).vertices
    assert np.abs(centroid(plain) - centroid(sphere.vertices)).max() > 1e-3


def test_bad_meshes_are_refused():
    box = trimesh.creation.box()
    with pytest.raises(cubify.MeshError, match="no triangle faces"):
        cubify.check_mesh(box.vertices, np.zeros((0, 3), dtype=np.int64))
    fan = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1.0]])
    with pytest.raises(cubify.MeshError, match="shared by more than two faces"):
        cubify.check_mesh(fan, np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]]))
    with pytest.raises(cubify.MeshError, match="zero area"):
        cubify.check_mesh(fan, np.array([[0, 1, 2], [0, 1, 1], [2, 3, 4]]))
    with pytest.raises(ValueError, match="lambda"):
        cubify.CubicStylizer(box.vertices, box.faces, -0.1)


# ---- the command line -----------------------------------------------------------------------

def run_cli(capsys, *argv):
    """(exit code, stdout, stderr) of the CLI, in process."""
    try:
        cubify_mesh.run([str(a) for a in argv])
        code = 0
    except SystemExit as e:
        code = e.code
    out, err = capsys.readouterr()
    return code, out, err


def test_cli_writes_the_mesh_and_the_metrics(tmp_path, capsys):
    sphere = trimesh.creation.icosphere(subdivisions=2)
    sphere.vertices = sphere.vertices * 3.0 + [1.0, 2.0, 3.0]
    src = tmp_path / "ball.ply"
    sphere.export(src)
    np.savetxt(tmp_path / "lam.txt", np.full(len(sphere.vertices), 0.5))
    code, out, err = run_cli(capsys, src, tmp_path / "ball_cubic.obj", "--lambda-file", tmp_path / "lam.txt",
                             "--axes-rotation", "0 0 45")
    assert code == 0, err
    table = json.loads((tmp_path / "ball_cubic.json").read_text())
    assert table["cubeness_after"] < table["cubeness_before"] - 0.05
    assert table["iterations"] >= 1 and table["seconds"] > 0
    for key in ("chamfer", "hausdorff", "volume_ratio"):
        assert np.isfinite(table[key])
    result = trimesh.load(tmp_path / "ball_cubic.obj", process=False)
    assert len(result.faces) == len(sphere.faces)
    assert np.allclose(result.vertices[sphere.faces[0, 0]], sphere.vertices[sphere.faces[0, 0]], atol=1e-6)
    assert table["pinned_vertices"] == 1 and table["keep_centroid"] is False
    assert "cubeness" in out


def test_cli_lambda_from_a_ply_vertex_attribute(tmp_path, capsys):
    sphere = trimesh.creation.icosphere(subdivisions=2)
    sphere.vertex_attributes["stiff"] = np.zeros(len(sphere.vertices), dtype=np.float32)
    sphere.export(tmp_path / "ball.ply")
    code, _, err = run_cli(capsys, tmp_path / "ball.ply", tmp_path / "out.ply", "--lambda-attribute", "stiff")
    assert code == 0, err
    still = trimesh.load(tmp_path / "out.ply", process=False)
    np.testing.assert_allclose(still.vertices, sphere.vertices, atol=1e-4)  # lambda 0: no change


BAD_CASES = {
    "unreadable": lambda d: ((d / "bad.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\n"
                                                          b"property float x\nend_header\n1 2\nxx"),
                             [d / "bad.ply", d / "o.ply"]),
    "missing": lambda d: (None, [d / "nope.ply", d / "o.ply"]),
    "no faces": lambda d: (trimesh.PointCloud(np.random.rand(10, 3)).export(d / "pc.ply"),
                           [d / "pc.ply", d / "o.ply"]),
    "non-manifold": lambda d: (trimesh.Trimesh(
        [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1]], [[0, 1, 2], [1, 0, 3], [0, 1, 4]],
        process=False).export(d / "fan.ply"), [d / "fan.ply", d / "o.ply"]),
    "negative lambda": lambda d: (trimesh.creation.box().export(d / "box.ply"),
                                  [d / "box.ply", d / "o.ply", "--lambda", "-0.5"]),
    "exists": lambda d: ((trimesh.creation.box().export(d / "box.ply"), (d / "o.ply").write_text("x")),
                         [d / "box.ply", d / "o.ply"]),
    "extension": lambda d: (trimesh.creation.box().export(d / "box.ply"), [d / "box.ply", d / "o.xyz"]),
    "lambda file length": lambda d: ((trimesh.creation.box().export(d / "box.ply"),
                                      np.savetxt(d / "l.txt", np.ones(3))),
                                     [d / "box.ply", d / "o.ply", "--lambda-file", d / "l.txt"]),
    "axes": lambda d: (trimesh.creation.box().export(d / "box.ply"),
                       [d / "box.ply", d / "o.ply", "--axes-rotation", "1 2"]),
}


@pytest.mark.parametrize("case", list(BAD_CASES))
def test_cli_bad_input_is_one_line_and_exit_2(tmp_path, capsys, case):
    _, argv = BAD_CASES[case](tmp_path)
    code, out, err = run_cli(capsys, *argv)
    assert code == 2
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "Traceback" not in err, err
    if case not in ("negative lambda", "axes"):  # argparse's own errors print the usage first
        assert err.strip() == errors[0]
    assert not (tmp_path / "o.ply").exists() or case == "exists"


def test_cli_error_through_python_m(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "picawarp.cubify_mesh", str(tmp_path / "nope.ply"),
                           str(tmp_path / "o.ply")], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [f"error: mesh file {tmp_path / 'nope.ply'} does not exist"]


# ---- face winding ---------------------------------------------------------------------------

def _two_components():
    """A sphere and a box beside it: two closed components, outward faces."""
    box = trimesh.creation.box(extents=(1.0, 0.7, 0.5))
    box.vertices = box.vertices + [2.0, 0.0, 0.0]
    return trimesh.util.concatenate([trimesh.creation.icosphere(subdivisions=2), box])


def test_orient_faces_makes_every_component_consistent_and_outward():
    from picawarp.data.orientation import orient_faces
    from picawarp.geometry.metrics import signed_volume

    mesh = _two_components()
    rng = np.random.default_rng(3)
    flipped = mesh.faces.copy()
    some = rng.random(len(flipped)) < 0.3
    flipped[some] = flipped[some][:, ::-1]
    assert np.array_equal(orient_faces(mesh.vertices, flipped), mesh.faces)
    assert np.array_equal(orient_faces(mesh.vertices, mesh.faces[:, ::-1]), mesh.faces)  # outward
    half = len(mesh.faces) - 12  # the box alone turned inside out
    inverted_box = np.r_[mesh.faces[:half], mesh.faces[half:, ::-1]]
    assert np.array_equal(orient_faces(mesh.vertices, inverted_box), mesh.faces)
    assert signed_volume(trimesh.Trimesh(mesh.vertices, inverted_box, process=False)) < signed_volume(mesh)
    # an open surface: its few flipped faces follow the winding most of it has, either way
    sphere = trimesh.creation.icosphere(subdivisions=2)
    cap = trimesh.Trimesh(sphere.vertices, sphere.faces[sphere.triangles_center[:, 2] > 0.2], process=False)
    for faces in (cap.faces, cap.faces[:, ::-1]):
        spoiled = faces.copy()
        few = rng.random(len(faces)) < 0.2
        spoiled[few] = spoiled[few][:, ::-1]
        assert np.array_equal(orient_faces(cap.vertices, spoiled), faces)


@pytest.mark.parametrize("reverse", ["rows", "corners 1 and 2"])
def test_cli_result_does_not_depend_on_the_face_winding(tmp_path, capsys, reverse):
    """The same geometry with a third of its faces wound the other way stylizes the same: the
    area-weighted normals of the cubeness term come from consistently wound faces."""
    mesh = _two_components()
    flipped = mesh.faces.copy()
    some = np.random.default_rng(0).random(len(flipped)) < 0.3
    flipped[some] = flipped[some][:, ::-1] if reverse == "rows" else flipped[some][:, [0, 2, 1]]
    assert not trimesh.Trimesh(mesh.vertices, flipped, process=False).is_winding_consistent
    results = []
    for name, faces in (("clean", mesh.faces), ("flipped", flipped)):
        trimesh.Trimesh(mesh.vertices, faces, process=False).export(tmp_path / f"{name}.ply")
        code, _, err = run_cli(capsys, tmp_path / f"{name}.ply", tmp_path / f"{name}_cubic.ply", "--iters", "20")
        assert code == 0, err
        results.append(trimesh.load(tmp_path / f"{name}_cubic.ply", process=False))
        results[-1].metrics = json.loads((tmp_path / f"{name}_cubic.json").read_text())
    clean, spoiled = results
    assert np.allclose(spoiled.vertices, clean.vertices, rtol=0, atol=1e-9)
    assert spoiled.is_winding_consistent and spoiled.metrics["volume_ratio"] > 0
    for key in ("cubeness_after", "volume_ratio", "iterations"):
        assert spoiled.metrics[key] == pytest.approx(clean.metrics[key], rel=1e-9, abs=1e-12), key
    # (the Chamfer distance samples points on each face from its corners, in their order)
    assert spoiled.metrics["chamfer"] == pytest.approx(clean.metrics["chamfer"], rel=0.02)


def test_loaded_meshes_are_consistently_wound_with_their_vertices_and_colours_kept(tmp_path):
    """scenes.load_mesh (cubify_mesh, make_dataset, the report's reference mesh) reverses faces
    wound against their neighbours; vertices, face order and face colours stay as stored."""
    from picawarp.data import scenes
    from picawarp.geometry.metrics import signed_volume

    mesh = _two_components()
    faces = mesh.faces.copy()
    some = np.random.default_rng(1).random(len(faces)) < 0.3
    faces[some] = faces[some][:, ::-1]
    colours = np.random.default_rng(2).integers(0, 255, (len(faces), 4), dtype=np.uint8)
    spoiled = trimesh.Trimesh(mesh.vertices, faces, face_colors=colours, process=False)
    spoiled.export(tmp_path / "spoiled.ply")
    loaded = scenes.load_mesh(tmp_path / "spoiled.ply")
    assert np.allclose(loaded.vertices, mesh.vertices, atol=1e-6)  # (PLY stores float32)
    assert np.array_equal(loaded.faces, mesh.faces)
    assert loaded.is_winding_consistent and signed_volume(loaded) == pytest.approx(signed_volume(mesh))
    assert np.array_equal(loaded.visual.face_colors, colours)
