import json
import subprocess
import sys

import numpy as np
import pytest
import trimesh
import warp as wp
from scipy.spatial.transform import Rotation

from picawarp.cli import cubify_mesh
from picawarp.geometry import metrics
from picawarp.kernels import cubify as kernels
from picawarp.stylize import cubify
from picawarp.warp_ops import bridge

# ---- an independent float64 reference of the local step -------------------------------------

def admm_reference(S0, n, k, z, u, rho, max_iters=100, abstol=1e-6, reltol=1e-3, mu=10.0, tau=2.0):
    """Liu & Jacobson's per-vertex ADMM in numpy: LAPACK SVD with the explicit det fix."""
    z, u = z.copy(), u.copy()
    R, taken = np.eye(3), 0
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
        if (r < np.sqrt(3) * abstol + reltol * max(np.linalg.norm(Rn), np.linalg.norm(z))
                and s < np.sqrt(3) * abstol + reltol * rho * np.linalg.norm(u)):
            break
    return R, z, u, rho, taken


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


def run_kernel(S0, n, k, z, u, rho, T, device="cpu"):
    vec3, mat33 = wp.types.vector(3, T), wp.types.matrix((3, 3), T)
    count = len(S0)
    put = lambda x, dtype: wp.array(x, dtype=dtype, device=device)  # noqa: E731
    state = [put(z, vec3), put(u, vec3), put(rho, T)]
    R = wp.zeros(count, dtype=mat33, device=device)
    taken = wp.zeros(count, dtype=wp.int32, device=device)
    wp.launch(kernels.admm_rotations, dim=count, device=device,
              inputs=[put(S0, mat33), put(n, vec3), put(k, T), *state,
                      100, T(1e-6), T(1e-3), T(10.0), T(2.0), R, taken])
    return R.numpy().astype(np.float64), *(a.numpy() for a in state), taken.numpy()


needs_cuda = pytest.mark.skipif(not bridge.cuda_available(), reason="no CUDA device")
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
    np.testing.assert_allclose(rho, np.array([r[3] for r in ref]), rtol=1e-12)
    identity = np.broadcast_to(np.eye(3), R.shape)
    np.testing.assert_allclose(np.einsum("nab,nac->nbc", R, R), identity, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    # float32 kernel: proper rotations as well, close to the float64 ones
    R32 = run_kernel(*problems, wp.float32, device)[0]
    np.testing.assert_allclose(np.linalg.det(R32), 1.0, atol=1e-5)
    assert np.median(np.abs(R32 - R).max(axis=(1, 2))) < 1e-3


def test_covariance_kernel_sums_the_spokes_and_rims():
    mesh = trimesh.creation.icosphere(subdivisions=1)
    solver = cubify.CubicStylizer(mesh.vertices, mesh.faces, 0.2)
    rng = np.random.default_rng(0)
    solver.U = solver.rest + 0.02 * rng.normal(size=solver.rest.shape)
    solver.local_step()
    S = solver.wp_covariance.numpy()
    deformed = cubify.edge_vectors(solver.U, solver.faces)
    for i in (0, 7, 41):
        expected = np.zeros((3, 3))
        for f in np.nonzero((solver.faces == i).any(axis=1))[0]:
            for e in range(3):
                expected += solver.weights[f, e] * np.outer(solver.rest_edges[f, e], deformed[f, e])
        np.testing.assert_allclose(S[i], expected, atol=1e-15)


def test_global_step_minimizes_the_energy_for_fixed_rotations():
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
            assert abs(solver.energy(plus, R) - solver.energy(minus, R)) / (2 * h) < 1e-7
    assert np.array_equal(U[solver.pins], solver.rest[solver.pins])
    # the energy through L and K (used while iterating) is the per-face sum
    assert solver.quadratic_energy(U, R) == pytest.approx(solver.energy(U, R), rel=1e-10)
    assert solver.quadratic_energy(solver.rest, R) == pytest.approx(solver.energy(solver.rest, R), rel=1e-10)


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
    assert metrics.mesh_cubeness(out) <= 1.15
    assert 0.75 <= metrics.volume_ratio(out, sphere) <= 1.0


def test_energy_at_convergence_is_below_the_start(icosphere_result):
    _, result = icosphere_result
    assert result.energies[-1] < result.initial_energy
    assert result.energies[-1] <= min(result.energies) + 1e-6 * result.initial_energy


@needs_cuda
def test_icosphere_on_cuda():
    sphere = trimesh.creation.icosphere(subdivisions=4)
    result = cubify.cubify(sphere.vertices, sphere.faces, 0.2, device="cuda")
    out = (result.vertices, sphere.faces)
    assert result.converged and metrics.mesh_cubeness(out) <= 1.15
    assert 0.75 <= metrics.volume_ratio(out, sphere) <= 1.0
    assert result.energies[-1] < result.initial_energy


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
    still = cubify.cubify(sphere.vertices, sphere.faces, np.zeros(V), max_iters=10)
    assert still.converged
    np.testing.assert_allclose(still.vertices, sphere.vertices, atol=1e-10)
    upper = sphere.vertices[:, 2] > 0
    half = cubify.cubify(sphere.vertices, sphere.faces, np.where(upper, 0.3, 0.0)).vertices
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
    result = cubify.cubify(both.vertices, both.faces, 0.2, max_iters=30)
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


def test_an_unpinned_result_keeps_its_area_weighted_centroid():
    """The energy ignores translations; the result is placed where the rest shape was (area-
    weighted centroid, per component), whichever vertex the solver pinned: the same shape
    with its vertices in another order lands in the same place."""
    rng = np.random.default_rng()
    sphere = trimesh.creation.icosphere(subdivisions=3)
    sphere.vertices[:, 0] *= 1.4  # an ellipsoid: L&J move it a lot
    order = rng.permutation(len(sphere.vertices))
    inverse = np.argsort(order)
    a = cubify.cubify(sphere.vertices, sphere.faces, 1.0).vertices
    b = cubify.cubify(sphere.vertices[order], inverse[sphere.faces], 1.0).vertices[inverse]
    areas = cubify.barycentric_areas(sphere.vertices, sphere.faces)
    centroid = lambda v: areas @ v / areas.sum()  # noqa: E731
    assert np.abs(centroid(a) - centroid(sphere.vertices)).max() < 1e-9
    assert np.abs(a - b).max() < 1e-4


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
    np.savetxt(tmp_path / "lam.txt", np.full(len(sphere.vertices), 0.25))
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
    assert np.allclose(result.vertices.mean(0), sphere.vertices.mean(0), atol=0.3)  # same place
    assert "cubeness" in out


def test_cli_lambda_from_a_ply_vertex_attribute(tmp_path, capsys):
    sphere = trimesh.creation.icosphere(subdivisions=2)
    sphere.vertex_attributes["stiff"] = np.zeros(len(sphere.vertices), dtype=np.float32)
    sphere.export(tmp_path / "ball.ply")
    code, _, err = run_cli(capsys, tmp_path / "ball.ply", tmp_path / "out.ply", "--lambda-attribute", "stiff")
    assert code == 0, err
    still = trimesh.load(tmp_path / "out.ply", process=False)
    np.testing.assert_allclose(still.vertices, sphere.vertices, atol=1e-6)  # lambda 0: no change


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
