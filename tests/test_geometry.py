"""Mesh extraction from analytic fields: accuracy, cubeness, topology, coordinates, threshold."""

import math

import numpy as np
import pytest
import torch
import trimesh

from picawarp.checks import UserError
from picawarp.cli import extract
from picawarp.data import scenes
from picawarp.geometry import extraction, metrics

BOX = ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))


def sphere_sdf(center, radius, scale=10.0):
    c = torch.tensor(center, dtype=torch.float32)
    return lambda x: scale * (radius - (x - c).norm(dim=-1))


def box_field(half):
    """min_k (a_k - |x_k|): positive inside the box [-a, a], its gradient axis-aligned."""
    a = torch.tensor(half, dtype=torch.float32)
    return lambda x: (a - x.abs()).min(dim=-1).values


def near_lattice_plane(values, box, res, fraction=0.01):
    """Each value moved to just beyond (by ``fraction`` of a cell) the nearest lattice plane.

    Marching cubes cuts every box edge with a chamfer as wide as the faces' distance past the
    last inner node plane: with the faces 0.01 cell past one, the chamfers are negligible.
    """
    lo = np.asarray(box[0])
    h = extraction.lattice_spacing(box, res)
    return lo + (np.round((np.asarray(values) - lo) / h) + fraction) * h


# ---- the lattice ---------------------------------------------------------------------------

def test_lattice_layout_and_chunking():
    box = ((-1.0, 0.0, 2.0), (1.0, 3.0, 2.5))
    batches = []

    def f(x):
        batches.append(x.shape[0])
        return x[:, 0] + 10 * x[:, 1] + 100 * x[:, 2]

    whole = extraction.density_lattice(f, box, 5, chunk=1000)
    batches.clear()
    chunked = extraction.density_lattice(f, box, 5, chunk=7)
    assert torch.equal(whole, chunked)
    assert max(batches) == 7 and sum(batches) == 125  # the field never sees more than a chunk
    x, y, z = (np.linspace(box[0][k], box[1][k], 5) for k in range(3))
    expected = x[:, None, None] + 10 * y[None, :, None] + 100 * z[None, None, :]
    np.testing.assert_allclose(whole.numpy(), expected, rtol=1e-6)
    assert extraction.lattice_chunks(5, 7) == math.ceil(125 / 7)


def test_lattice_is_evaluated_without_gradients():
    w = torch.ones(3, requires_grad=True)
    lattice = extraction.density_lattice(lambda x: x @ w, BOX, 4)
    assert not lattice.requires_grad


# ---- marching cubes on analytic fields ------------------------------------------------------

def test_sphere_radius_error_below_a_cell():
    res, center, radius = 40, (0.1, -0.2, 0.15), 0.6
    e = extraction.extract_mesh(sphere_sdf(center, radius), BOX, 0.0, res)
    cell = extraction.lattice_spacing(BOX, res).max()
    r = np.linalg.norm(e.mesh.vertices - np.asarray(center), axis=1)
    assert np.abs(r - radius).max() < cell
    assert metrics.is_watertight(e.mesh)
    # faces outward: positive enclosed volume, close to the ball's
    assert metrics.signed_volume(e.mesh) == pytest.approx(4 / 3 * math.pi * radius**3, rel=0.02)
    assert e.mesh_cubeness == pytest.approx(1.5, rel=0.01)
    assert e.field_cubeness == pytest.approx(1.5, rel=0.01)


def test_box_cubeness_is_one_and_watertight():
    res = 33
    half = near_lattice_plane([0.5, 0.3, 0.7], BOX, res)
    e = extraction.extract_mesh(box_field(half), BOX, 0.0, res)
    assert e.mesh_cubeness == pytest.approx(1.0, abs=1e-3)
    assert e.field_cubeness == pytest.approx(1.0, abs=1e-3)
    assert metrics.is_watertight(e.mesh)
    assert metrics.connected_components(e.mesh)[0] == 1
    np.testing.assert_allclose(e.mesh.bounds, [-half, half], atol=1e-5)


def test_surface_touching_the_box_is_closed():
    """Density above the threshold up to the box's faces: the mesh is closed along the box."""
    e = extraction.extract_mesh(lambda x: 1.0 - x[:, 2], BOX, 0.5, 9)  # solid below z = 0.5
    assert metrics.is_watertight(e.mesh)
    assert metrics.signed_volume(e.mesh) > 0
    assert e.mesh.bounds[1, 2] == pytest.approx(0.5, abs=1e-5)


def test_largest_component_keeps_the_bigger_sphere():
    a, b = sphere_sdf((-0.5, 0, 0), 0.35), sphere_sdf((0.55, 0, 0), 0.2)
    f = lambda x: torch.maximum(a(x), b(x))  # noqa: E731
    both = extraction.extract_mesh(f, BOX, 0.0, 36)
    one = extraction.extract_mesh(f, BOX, 0.0, 36, largest=True)
    assert metrics.connected_components(both.mesh)[0] == 2
    assert metrics.connected_components(one.mesh)[0] == 1
    assert one.mesh.vertices[:, 0].max() < 0  # only the sphere at x = -0.5 is left
    assert len(one.mesh.vertices) == len(np.unique(one.mesh.faces))  # no unused vertices
    assert metrics.is_watertight(one.mesh)


# ---- cavities ------------------------------------------------------------------------------

def hollow_ball(inner=0.3, outer=0.7, channel=0.0, scale=10.0):
    """A shell inner < r < outer (density > 0), with a channel of radius ``channel`` about the
    +x axis drilled from its cavity to the outside."""
    def f(x):
        r = x.norm(dim=-1)
        shell = scale * torch.minimum(outer - r, r - inner)
        if channel > 0:
            drilled = (x[:, 0] > 0) & (x[:, 1:].norm(dim=-1) < channel)
            shell = torch.where(drilled, torch.full_like(shell, -1.0), shell)
        return shell
    return f


def ball_volume(r):
    return 4 / 3 * math.pi * r ** 3


def test_a_bubble_inside_a_solid_is_filled_unless_kept():
    res = 32
    raw = extraction.extract_mesh(hollow_ball(), BOX, 0.0, res, cavities=True)
    solid = extraction.extract_mesh(hollow_ball(), BOX, 0.0, res)
    assert metrics.connected_components(raw.mesh)[0] == 2  # the outer and the inner surface
    assert raw.cavity_nodes_filled == 0
    assert metrics.signed_volume(raw.mesh) == pytest.approx(ball_volume(0.7) - ball_volume(0.3), rel=0.05)
    assert metrics.connected_components(solid.mesh)[0] == 1
    assert metrics.is_watertight(solid.mesh)
    assert metrics.signed_volume(solid.mesh) == pytest.approx(ball_volume(0.7), rel=0.03)
    lattice = extraction.density_lattice(hollow_ball(), BOX, res)
    nodes = (extraction.lattice_points(BOX, res, 0, res ** 3).norm(dim=-1) < 0.3).sum()
    assert solid.cavity_nodes_filled == int(nodes) == int(extraction.cavity_mask(lattice, 0.0).sum())
    # the cavity's nodes take the density of the nearest occupied node (the shell's inner
    # layer: above the threshold, below the shell's peak); the others keep theirs
    filled, count = extraction.fill_cavities(lattice, 0.0)
    cavity = torch.from_numpy(extraction.cavity_mask(lattice, 0.0))
    inner = (lattice > 0) & (extraction.lattice_points(BOX, res, 0, res ** 3).reshape(res, res, res, 3)
                             .norm(dim=-1) < 0.3 + 2 * 2 / 31)
    assert count == int(nodes)
    assert float(filled[cavity].min()) >= float(lattice[inner].min()) > 0.0
    assert float(filled[cavity].max()) <= float(lattice[inner].max())
    assert torch.equal(filled[~cavity], lattice[~cavity])


def test_a_bubble_holding_a_viewpoint_stays():
    """A camera inside the cavity sees its inner surface: that cavity is kept, others not."""
    inside, outside = [[0.05, 0.0, 0.0]], [[3.0, 0.0, 0.0]]
    seen = extraction.extract_mesh(hollow_ball(), BOX, 0.0, 32, viewpoints=np.array(inside + outside))
    unseen = extraction.extract_mesh(hollow_ball(), BOX, 0.0, 32, viewpoints=np.array(outside))
    assert seen.cavity_nodes_filled == 0 and metrics.connected_components(seen.mesh)[0] == 2
    assert unseen.cavity_nodes_filled > 0 and metrics.connected_components(unseen.mesh)[0] == 1


def test_a_crack_is_sealed_but_an_opening_is_not():
    """The lattice's step is 2/31; a channel of radius 0.05 is two nodes wide (sealed: the cavity
    behind it is filled), one of radius 0.15 four (an opening: the cavity stays, open)."""
    res, h = 32, 2 / 31
    crack = extraction.extract_mesh(hollow_ball(channel=0.05), BOX, 0.0, res)
    assert metrics.connected_components(crack.mesh)[0] == 1
    assert metrics.signed_volume(crack.mesh) == pytest.approx(ball_volume(0.7), rel=0.03)
    unsealed, count = extraction.fill_cavities(
        extraction.density_lattice(hollow_ball(channel=0.05), BOX, res), 0.0, seal=0)
    assert count == 0  # without the seal, the crack joins the cavity to the outside
    opening = extraction.extract_mesh(hollow_ball(channel=0.15), BOX, 0.0, res)
    hollow = ball_volume(0.7) - ball_volume(0.3)
    assert metrics.signed_volume(opening.mesh) < hollow + ball_volume(0.3) / 4
    assert opening.cavity_nodes_filled < 0.2 * ball_volume(0.3) / h ** 3


def test_filling_leaves_a_solid_without_cavities_unchanged():
    f = sphere_sdf((0.1, -0.2, 0.15), 0.6)
    raw = extraction.extract_mesh(f, BOX, 0.0, 30, cavities=True)
    solid = extraction.extract_mesh(f, BOX, 0.0, 30)
    assert solid.cavity_nodes_filled == 0
    np.testing.assert_array_equal(raw.mesh.faces, solid.mesh.faces)
    np.testing.assert_array_equal(raw.mesh.vertices, solid.mesh.vertices)


def test_vertex_colours_are_seen_along_the_inward_normal():
    """rgb(x, d) = (1 - d) / 2: seen along d = -n it is (1 + n) / 2, n = the sphere's normal."""
    sigma = sphere_sdf((0, 0, 0), 0.6)

    def field(x, d):
        return sigma(x), 0.5 * (1.0 - d)

    e = extraction.extract_mesh(sigma, BOX, 0.0, 32, field_fn=field)
    colors = np.asarray(e.mesh.visual.vertex_colors)[:, :3] / 255.0
    n = extraction.vertex_normals(e.mesh.vertices, e.mesh.faces)
    np.testing.assert_allclose(colors, 0.5 * (1 + n), atol=0.5 / 255 + 1e-6)  # 8-bit rounding
    radial = e.mesh.vertices / np.linalg.norm(e.mesh.vertices, axis=1, keepdims=True)
    np.testing.assert_allclose(colors, 0.5 * (1 + radial), atol=0.05)  # n is outward


@pytest.mark.cuda
def test_marching_cubes_on_cuda_matches_cpu():
    f = sphere_sdf((0.1, 0, 0), 0.5)
    cpu = extraction.extract_mesh(f, BOX, 0.0, 24)
    gpu = extraction.extract_mesh(lambda x: f(x.cpu()).to(x.device), BOX, 0.0, 24, device="cuda")
    assert len(gpu.mesh.faces) == len(cpu.mesh.faces)
    assert gpu.mesh_cubeness == pytest.approx(cpu.mesh_cubeness, abs=1e-5)


# ---- coordinates ---------------------------------------------------------------------------

def test_normalization_round_trip_gives_source_coordinates():
    """A box mesh far from the origin, normalized into the scene as datasets are: the field of
    the normalized box, extracted with the normalization, lines up with the source mesh."""
    source = trimesh.creation.box(extents=(2.0, 3.0, 4.0))
    source.apply_translation((5.0, -2.0, 1.0))
    scene_mesh, norm = scenes.normalize_mesh(source)
    box = tuple(map(tuple, scenes.scene_box(scene_mesh)))
    res = 41
    half = near_lattice_plane(scene_mesh.bounds[1], box, res)
    e = extraction.extract_mesh(box_field(half), box, 0.0, res, normalization=norm)
    cell = extraction.lattice_spacing(box, res).max() / norm["scale"]
    np.testing.assert_allclose(e.mesh.bounds, source.bounds, atol=cell)
    assert metrics.chamfer_distance(e.mesh, source, n=20_000) < 0.01
    np.testing.assert_allclose(e.scene_mesh.bounds, [-half, half], atol=1e-5)  # scene copy kept


# ---- the threshold -------------------------------------------------------------------------

def test_default_threshold_formula():
    box = ((-1.5, -1.5, -1.5), (1.5, 1.5, 1.5))
    delta = math.sqrt(27) / 48
    assert extraction.step_length(box, 48) == pytest.approx(delta)
    tau = extraction.default_threshold(box, 48)
    assert tau == pytest.approx(math.log(2) / delta)
    assert 1 - math.exp(-tau * delta) == pytest.approx(0.5)  # one step half opaque


def test_default_threshold_finds_the_surface_of_a_soft_solid_and_ignores_haze():
    """sigma = s_max sigmoid((R - r) / w) + a haze of 0.9 tau: the default level set is the
    sphere r* = R + w ln(s_max / tau - 1) (within a cell), one training step from R at most;
    the haze, never half opaque in one step, leaves no surface."""
    samples, R, w, s_max = 64, 0.55, 0.01, 200.0
    tau = extraction.default_threshold(BOX, samples)
    haze = lambda x: 0.9 * tau * torch.exp(-((x - 0.8) ** 2).sum(-1) / 0.02)  # noqa: E731
    field = lambda x: s_max * torch.sigmoid((R - x.norm(dim=-1)) / w) + haze(x)  # noqa: E731
    e = extraction.extract_mesh(field, BOX, tau, 48)
    r_star = R + w * math.log(s_max / tau - 1)
    r = np.linalg.norm(e.mesh.vertices, axis=1)
    assert np.abs(r - r_star).max() < extraction.lattice_spacing(BOX, 48).max()
    assert abs(r_star - R) < extraction.step_length(BOX, samples)
    assert metrics.connected_components(e.mesh)[0] == 1


@pytest.mark.parametrize("threshold, words", [(2.0, "below it everywhere"), (0.5, "above it everywhere")])
def test_empty_level_set_is_a_user_error(threshold, words):
    with pytest.raises(UserError, match=words):
        extraction.extract_mesh(lambda x: torch.ones(x.shape[0]), BOX, threshold, 8)


def test_bad_resolution_is_a_user_error():
    with pytest.raises(UserError, match="resolution"):
        extraction.density_lattice(lambda x: x[:, 0], BOX, 1)


# ---- files ---------------------------------------------------------------------------------

@pytest.mark.parametrize("ext", ["ply", "obj", "glb"])
def test_export_by_extension(ext, tmp_path):
    e = extraction.extract_mesh(sphere_sdf((0, 0, 0), 0.5), BOX, 0.0, 12)
    path = tmp_path / f"m.{ext}"
    extraction.export_mesh(e.mesh, path)
    back = scenes.load_mesh(path)
    assert len(back.faces) == len(e.mesh.faces)
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temporary left


def test_export_refuses_unknown_extension(tmp_path):
    e = extraction.extract_mesh(sphere_sdf((0, 0, 0), 0.5), BOX, 0.0, 8)
    with pytest.raises(UserError, match="unknown mesh format"):
        extraction.export_mesh(e.mesh, tmp_path / "m.stl")


@pytest.mark.parametrize("args, words", [
    (["{missing}"], "does not exist"),
    (["{run}", "--out", "{run}/m.xyz"], "unknown mesh format"),
    (["{run}", "--res", "1"], "at least 2"),
    (["{run}", "--threshold", "nan"], "--threshold"),
])
def test_extract_cli_bad_input_is_one_line(args, words, tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    argv = [a.format(run=run, missing=tmp_path / "nope") for a in args]
    with pytest.raises(SystemExit) as exit_info:
        extract.main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert words in err[-1] and err[-1].startswith(("error:", "python -m picawarp.extract: error"))
    assert not any("Traceback" in line for line in err)
