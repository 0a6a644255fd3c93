"""The guided stylization: the closest-point lattices of a mesh (Warp) against analytic
distances, the bilateral normal filter on a noisy sphere and a noisy cube, the surface density
profile, flat faces rendered flat, a sphere carried onto Liu & Jacobson's cube, the controls
(pins, per-region lambda, the cube's rotation), floaters, and the checkpoint round trip."""

import dataclasses
import math

import numpy as np
import pytest
import torch
import trimesh

from picawarp.geometry import denoise, extraction, metrics
from picawarp.stylize import cubify, guided
from picawarp.stylize.deformed import (GridDeformation, StylizedField, SurfaceProfile,
                                       deformation_state, deformed_from_state)
from picawarp.warp_ops.meshes import closest_point_lattices

BOX = ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))


class Sphere(torch.nn.Module):
    """Analytic density: a smooth step from 50 inside to 0 outside a sphere of radius 0.6;
    colour: the position itself (so that where colour comes from can be read back)."""

    def sigma(self, x):
        return 50.0 * torch.sigmoid((0.6 - x.norm(dim=-1)) / 0.02)

    def forward(self, x, d):
        return self.sigma(x), x.clone()


def lattice_nodes(n: int, box=BOX) -> torch.Tensor:
    """(n, n, n, 3) float64 node positions, node [i, j, k] at lo + (i, j, k) (hi - lo) / (n - 1)."""
    axes = [torch.linspace(lo, hi, n, dtype=torch.float64) for lo, hi in zip(*box)]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1)


def noisy_sphere(rng, radius=0.6, noise=0.01, subdivisions=4):
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    v = m.vertices + noise * rng.normal(size=m.vertices.shape)
    return trimesh.Trimesh(v, m.faces, process=False)


# ---- the Warp closest-point lattices ----------------------------------------------------------

@pytest.mark.parametrize("winding", [False, True])
def test_closest_point_lattices_of_a_sphere_match_the_analytic_distance(winding):
    """Sphere of radius r, moved pose = the rest pose scaled by s: d = |x| - s r (up to the
    facets' chord error) inside the band, +-band beyond with the right sign, and D = the
    point of the rest sphere in the same direction minus the moved one: -(s - 1) r x / |x|."""
    r, s, n, band = 0.5, 1.3, 33, 0.3
    rest = trimesh.creation.icosphere(subdivisions=5, radius=r)
    distance, displacement = closest_point_lattices(rest.vertices * s, rest.faces, BOX, n, band, device="cpu",
                                                    rest_vertices=rest.vertices, winding=winding)
    x = lattice_nodes(n)
    norm = x.norm(dim=-1)
    exact = norm - s * r
    chord = 2e-3  # a subdivision-5 icosphere's facets lie this close to the sphere at radius 0.65
    near = exact.abs() < band - 2 * chord
    assert (distance.double() - exact)[near].abs().max() < chord
    far = exact.abs() > band + 2 * chord
    assert torch.allclose(distance[far].double(), torch.sign(exact[far]) * band, rtol=1e-7, atol=0)
    expected = -(s - 1) * r * x / norm[..., None].clamp(min=1e-9)
    got = displacement.permute(1, 2, 3, 0).double()
    assert (got - expected)[near & (norm > 0.2)].norm(dim=-1).max() < 3 * chord


def test_open_or_folded_surfaces_get_their_sign_from_the_winding_number():
    """Two overlapping spheres (a self-intersecting surface): by the closest face's normal,
    points inside both can come out on the wrong side; the winding number counts them in."""
    a = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    b = a.copy()
    b.apply_translation([0.3, 0, 0])
    both = trimesh.util.concatenate([a, b])
    distance, _ = closest_point_lattices(both.vertices, both.faces, BOX, 21, None, winding=True, device="cpu")
    x = lattice_nodes(21)
    inside = ((x.norm(dim=-1) < 0.45) | ((x - torch.tensor([0.3, 0, 0], dtype=torch.float64)).norm(dim=-1) < 0.45))
    outside = (x.norm(dim=-1) > 0.55) & ((x - torch.tensor([0.3, 0, 0], dtype=torch.float64)).norm(dim=-1) > 0.55)
    assert (distance[inside] <= 0).all() and (distance[outside] > 0).all()  # (0: on a's wall in b)


# ---- denoising -----------------------------------------------------------------------------------

def test_bilateral_normal_filter_smooths_a_noisy_sphere():
    rng = np.random.default_rng()
    m = noisy_sphere(rng)
    clean = denoise.bilateral_normal_filter(m.vertices, m.faces)
    radial = lambda v: np.linalg.norm(v, axis=1).std()  # noqa: E731
    assert radial(clean) < 0.5 * radial(m.vertices)
    assert abs(np.linalg.norm(clean, axis=1).mean() - 0.6) < 0.01  # no shrinking
    def normal_error(v):  # mean angle between the face normals and the sphere's
        mesh = trimesh.Trimesh(v, m.faces, process=False)
        radial = mesh.triangles_center / np.linalg.norm(mesh.triangles_center, axis=1, keepdims=True)
        return np.arccos(np.clip(np.sum(mesh.face_normals * radial, axis=1), -1, 1)).mean()

    assert normal_error(clean) < 0.5 * normal_error(m.vertices)


def test_bilateral_normal_filter_keeps_a_noisy_cube_s_edges():
    """A finely tessellated cube with noise: the filter flattens the faces (cubeness back near
    1) and leaves the corners where they were (their mean error, over the 8 corners, well under
    the noise's 0.0087); Taubin smoothing, for contrast, rounds them (about 0.017)."""
    rng = np.random.default_rng()
    cube = trimesh.creation.box(extents=(1, 1, 1))
    cube = trimesh.Trimesh(*trimesh.remesh.subdivide_to_size(cube.vertices, cube.faces, 0.05), process=True)
    corners = np.nonzero(np.all(np.isclose(np.abs(cube.vertices), 0.5), axis=1))[0]
    assert len(corners) == 8
    noisy = cube.vertices + 0.005 * rng.normal(size=cube.vertices.shape)  # 14% of an edge
    clean = denoise.bilateral_normal_filter(noisy, cube.faces, normal_iters=20, vertex_iters=20)
    assert metrics.mesh_cubeness(trimesh.Trimesh(noisy, cube.faces)) > 1.05
    assert metrics.mesh_cubeness(trimesh.Trimesh(clean, cube.faces)) < 1.02
    error = lambda v: np.linalg.norm(v[corners] - cube.vertices[corners], axis=1).mean()  # noqa: E731
    assert error(clean) < 0.008
    taubin = trimesh.smoothing.filter_taubin(trimesh.Trimesh(noisy, cube.faces, process=False), iterations=20)
    assert error(taubin.vertices) > 1.5 * error(clean)


# ---- the stylized field ---------------------------------------------------------------------------

@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.cuda)])
def test_the_torch_bilateral_filter_is_the_numpy_one(device):
    """The filter in torch (what a GPU runs) gives the numpy filter's vertices, on an open,
    noisy mesh with boundary faces."""
    rng = np.random.default_rng()
    m = noisy_sphere(rng, noise=0.02, subdivisions=3)
    keep = m.vertices[m.faces].mean(axis=1)[:, 2] < 0.4
    faces = m.faces[keep]
    kw = dict(sigma_normal=float(rng.uniform(0.2, 0.6)), normal_iters=int(rng.integers(1, 12)),
              vertex_iters=int(rng.integers(1, 12)))
    expected = denoise.bilateral_normal_filter(m.vertices, faces, **kw)
    got = denoise.torch_bilateral_normal_filter(m.vertices, faces, device=device, **kw)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)


def test_lattice_gradient_at_nodes_is_numpys_gradient():
    rng = np.random.default_rng()
    values = rng.normal(size=tuple(rng.integers(3, 20, 3)))
    h = rng.uniform(0.01, 1.0, 3)
    ijk = np.stack([rng.integers(0, n, 300) for n in values.shape], 1)
    ijk[:20] = [[0 if rng.random() < 0.5 else n - 1 for n in values.shape] for _ in range(20)]
    expected = np.stack(np.gradient(values, *h), -1)[ijk[:, 0], ijk[:, 1], ijk[:, 2]]
    np.testing.assert_allclose(guided.lattice_gradient_at(values, h, ijk), expected, rtol=1e-13, atol=1e-13)


def test_surface_profile_is_the_threshold_on_the_surface():
    p = SurfaceProfile(sigma_inside=60.0, threshold=8.0, width=0.01)
    d = torch.tensor([-1.0, -0.05, 0.0, 0.05, 1.0], dtype=torch.float64)
    s = p(d)
    assert s[2].item() == pytest.approx(8.0, rel=1e-12)
    assert s[0].item() == pytest.approx(60.0, rel=1e-9) and s[-1].item() < 1e-30
    assert torch.all(s[:-1] > s[1:])
    # its slope at the surface: sigma_in p (1 - p) / w, p = tau / sigma_in
    x = torch.zeros(1, dtype=torch.float64, requires_grad=True)
    (g,) = torch.autograd.grad(p(x).sum(), x)
    assert -g.item() == pytest.approx(60.0 * (8 / 60) * (1 - 8 / 60) / 0.01, rel=1e-9)


def stylized_cube(n=41, half=0.5):
    """A StylizedField whose surface is an axis-aligned cube (the identity deformation)."""
    cube = trimesh.creation.box(extents=(2 * half,) * 3)
    distance, displacement = closest_point_lattices(cube.vertices, cube.faces, BOX, n, None, winding=True, device="cpu")
    return StylizedField(Sphere(), GridDeformation(BOX, n, displacement), distance, BOX,
                         SurfaceProfile(50.0, 10.0, 0.02))


def test_flat_faces_of_the_stylized_surface_are_flat_level_sets():
    """The field's level set sigma = tau of a cube's distance lattice is the cube: marching
    cubes of the field gives cubeness 1 on the faces' interior, and along a ray through a face
    the density reaches tau exactly at the face (trilinear distance is exact for a plane)."""
    field = stylized_cube()
    mesh = extraction.extract_mesh(field.sigma, BOX, 10.0, 41).scene_mesh
    centres = mesh.triangles_center
    interior = (np.max(np.abs(centres), axis=1) > 0.45) & (mesh.area_faces > 1e-8)
    interior &= np.sort(np.abs(centres), axis=1)[:, 1] < 0.4  # away from the cube's edges
    normals = mesh.face_normals[interior]
    assert np.abs(normals).max(axis=1).min() > 0.999  # every face there is axis-aligned
    y, z = torch.rand(50, dtype=torch.float64) * 0.6 - 0.3, torch.rand(50, dtype=torch.float64) * 0.6 - 0.3
    on_face = torch.stack([torch.full_like(y, 0.5), y, z], -1)
    assert torch.allclose(field.sigma(on_face), torch.full_like(y, 10.0), rtol=1e-4)


def test_stylized_field_colour_comes_from_where_the_surface_was():
    """rgb'(x) = rgb0(x + D(x)): with the rest surface a sphere of radius 0.5 and the stylized
    one that sphere scaled by 1.4, a point on the stylized sphere takes the colour (here: the
    position) of the rest point in its direction."""
    rest = trimesh.creation.icosphere(subdivisions=5, radius=0.5)
    distance, displacement = closest_point_lattices(rest.vertices * 1.4, rest.faces, BOX, 65, 0.3, device="cpu",
                                                    rest_vertices=rest.vertices, winding=True)
    field = StylizedField(Sphere(), GridDeformation(BOX, 65, displacement), distance, BOX,
                          SurfaceProfile(50.0, 10.0, 0.02))
    u = torch.nn.functional.normalize(torch.randn(100, 3), dim=-1)
    _, colour = field(0.7 * u, u)
    assert (colour - 0.5 * u).norm(dim=-1).max() < 0.01


def test_occupancy_grid_of_a_stylized_field_holds_its_surface():
    """No point of the cube's surface or inside lies in a cell the grid calls empty."""
    field = stylized_cube()
    grid = field.occupancy_grid(32, 0.01)
    pts = torch.rand(20000, 3) - 0.5  # inside and on the cube
    r = 32
    ijk = ((pts - grid.lo) / grid.cell_size).long().clamp(0, r - 1)
    flat = (ijk[:, 0] * r + ijk[:, 1]) * r + ijk[:, 2]
    assert grid.occupied[flat].all()
    assert grid.occupied.float().mean() < 0.3  # and most of the box is empty


# ---- the method ----------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def sphere_result():
    torch.set_num_threads(1)
    return guided.guided_stylization(Sphere(), BOX, 25.0, guided.GuidedConfig(res=40, lam=1.0))


def test_sphere_is_carried_onto_the_cubified_mesh(sphere_result):
    result = sphere_result
    before = extraction.extract_mesh(Sphere().sigma, BOX, 25.0, 40).scene_mesh
    after = extraction.extract_mesh(result.field.sigma, BOX, 25.0, 40).scene_mesh
    target = metrics.mesh_cubeness(result.stylized_mesh)
    assert metrics.mesh_cubeness(before) > 1.45 and target < 1.15  # L&J made a cube of it
    assert abs(metrics.mesh_cubeness(after) - target) < 0.03  # and the field is that surface
    assert metrics.chamfer_distance(after, result.stylized_mesh) < 0.005
    assert metrics.connected_components(after)[0] == 1
    # the profile: the stage-1 field's wall width, at most half a lattice step h = 2 / 39, and
    # a density inside that makes the wall opaque within two widths (at least 4 / width)
    profile = result.field.profile
    slope = 50.0 * 0.25 / 0.02  # the sigmoid's slope at its level 25 (= sigma_in / 2)
    # (measured at the lattice's nodes nearest the surface, up to sqrt(3) h / 2 = 0.04 off a
    # wall 0.02 wide, where the slope is lower: the estimate is wider by up to a third)
    assert profile.width == pytest.approx(25.0 * (1 - 25.0 / 50.0) / slope, rel=0.35)
    assert profile.width <= 0.5 * 2.0 / 39 + 1e-12
    assert profile.sigma_inside == pytest.approx(max(50.0, 4.0 / profile.width), rel=1e-6)
    assert profile.sigma_inside > 150.0  # not the stage-1 field's 50: a sharp silhouette


def test_surface_profile_is_half_a_lattice_step_at_most_for_a_soft_field():
    """A field softer than the lattice (a wall 0.2 wide, four lattice steps) gets a profile of
    half a step, and a density inside of 4 / width."""
    lattice = extraction.density_lattice(
        lambda x: 50.0 * torch.sigmoid((0.6 - x.norm(dim=-1)) / 0.2), BOX, 40)
    mesh = extraction.extract_mesh(lambda x: 50.0 * torch.sigmoid((0.6 - x.norm(dim=-1)) / 0.2),
                                   BOX, 25.0, 40).scene_mesh
    profile = guided.surface_profile(lattice, BOX, 25.0, np.asarray(mesh.vertices))
    h = 2.0 / 39
    assert profile.width == pytest.approx(0.5 * h, rel=1e-9)
    assert profile.sigma_inside == pytest.approx(4.0 / (0.5 * h), rel=1e-9)
    assert profile(torch.tensor([0.0])).item() == pytest.approx(25.0, rel=1e-5)


def test_one_prepared_surface_serves_several_lambdas():
    """The surface, its denoising and Liu & Jacobson's system made once, then stylized at two
    lambdas (with a region of its own): each stylized mesh and field the one a stylization from
    scratch gives; settings other than lambda's, or another threshold, are refused."""
    rng = np.random.default_rng()
    lattice = extraction.density_lattice(Sphere().sigma, BOX, 32)
    region = [-1.0, -1.0, float(rng.uniform(-0.3, 0.3)), 1.0, 1.0, 1.0, 0.0]
    cfg = guided.GuidedConfig(res=32, lam=0.5, pins=[[-1.0, -1.0, -1.0, 1.0, 1.0, -0.5]])
    prepared = guided.prepare_surface(lattice, BOX, 25.0, cfg)
    x = torch.rand(2000, 3, generator=torch.Generator().manual_seed(int(rng.integers(1 << 31)))) * 1.6 - 0.8
    for changes in (dict(lam=1.5), dict(lam=0.3, regions=[region]), dict(max_cubify_iters=5)):
        at = dataclasses.replace(cfg, **changes)
        shared = guided.guided_stylization(Sphere(), BOX, 25.0, at, lattice=lattice, prepared=prepared)
        fresh = guided.guided_stylization(Sphere(), BOX, 25.0, at, lattice=lattice)
        assert np.abs(shared.stylized_mesh.vertices - fresh.stylized_mesh.vertices).max() < 1e-10
        assert torch.equal(shared.field.sigma(x), fresh.field.sigma(x))
        assert shared.summary["cubify_iterations"] == fresh.summary["cubify_iterations"]
    for changes in (dict(denoise_iters=3), dict(res=40), dict(pins=[]), dict(rotation=[0, 0, 10])):
        with pytest.raises(ValueError, match="prepared surface"):
            guided.guided_stylization(Sphere(), BOX, 25.0, dataclasses.replace(cfg, **changes),
                                      lattice=lattice, prepared=prepared)
    with pytest.raises(ValueError, match="prepared surface"):
        guided.guided_stylization(Sphere(), BOX, 24.0, cfg, lattice=lattice, prepared=prepared)


def test_pinned_region_does_not_move_and_lambda_regions_apply():
    """Pins: every vertex of the rest surface in the pinned box keeps its place, while the rest
    is stylized. A region of lambda 0 over half the sphere: that half stays rounder."""
    rng = np.random.default_rng()
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.6)
    pin = [-1.0, -1.0, 0.3, 1.0, 1.0, 1.0]  # the cap above z = 0.3
    cfg = guided.GuidedConfig(lam=1.0, pins=[pin], denoise_iters=0)
    rest, styl, summary = guided.stylize_surface(sphere, cfg)
    pinned = sphere.vertices[:, 2] >= 0.3
    assert summary["pinned_vertices"] == pinned.sum() > 0
    assert np.abs(styl.vertices[pinned] - sphere.vertices[pinned]).max() < 1e-9
    assert np.abs(styl.vertices[~pinned] - sphere.vertices[~pinned]).max() > 0.02
    half = [-1.0, -1.0, -1.0, 1.0, 1.0, 0.0, 0.0]
    lam = guided.vertex_lambdas(sphere.vertices, guided.GuidedConfig(lam=1.0, regions=[half]))
    assert np.all(lam[sphere.vertices[:, 2] <= 0] == 0) and np.all(lam[sphere.vertices[:, 2] > 0] == 1)
    _, styl, _ = guided.stylize_surface(sphere, guided.GuidedConfig(lam=1.0, regions=[half], denoise_iters=0))
    n = styl.vertex_normals
    low, high = sphere.vertices[:, 2] < -0.2, sphere.vertices[:, 2] > 0.2
    assert np.abs(n[high]).sum(1).mean() < np.abs(n[low]).sum(1).mean() - 0.05
    del rng


def test_rotated_cube_stays_a_cube_when_the_axes_follow_it():
    """A cube turned by (20, 30, 40) degrees, stylized about axes turned the same way, barely
    moves; about the scene's axes it is pulled towards them."""
    R = cubify.rotation_from_degrees(20, 30, 40)
    box = trimesh.creation.box(extents=(0.8, 0.8, 0.8))
    box = trimesh.Trimesh(*trimesh.remesh.subdivide_to_size(box.vertices, box.faces, 0.08), process=True)
    turned = trimesh.Trimesh(box.vertices @ R.T, box.faces, process=False)
    follow = guided.stylize_surface(turned, guided.GuidedConfig(lam=1.0, rotation=[20, 30, 40],
                                                                 denoise_iters=0))[1]
    fixed = guided.stylize_surface(turned, guided.GuidedConfig(lam=1.0, denoise_iters=0))[1]
    moved = lambda m: np.linalg.norm(m.vertices - turned.vertices, axis=1).mean()  # noqa: E731
    assert moved(follow) < 0.002 and moved(fixed) > 5 * moved(follow)
    unturned = trimesh.Trimesh(follow.vertices @ R, follow.faces)
    assert metrics.mesh_cubeness(unturned) < 1.01


def test_floaters_are_left_out_of_the_rest_surface():
    """A sphere and a speck far from it: the speck is not part of the surface that is stylized."""

    class SphereAndSpeck(Sphere):
        def sigma(self, x):
            speck = 50.0 * torch.sigmoid((0.08 - (x - torch.tensor([0.8, 0.8, 0.8])).norm(dim=-1)) / 0.01)
            return super().sigma(x) + speck

    lattice = extraction.density_lattice(SphereAndSpeck().sigma, BOX, 40)
    rest, _ = guided.rest_surface(lattice, BOX, 25.0, guided.GuidedConfig(res=40))
    assert metrics.connected_components(rest)[0] == 1
    assert np.linalg.norm(rest.vertices, axis=1).max() < 0.7


def test_smoothing_removes_bumps_below_a_lattice_step_and_keeps_the_sphere():
    """A sphere whose density carries random bumps node to node (as a hash grid's does below a
    pixel): smoothed by a Gaussian of one lattice step, its rest surface is the sphere's again
    (cubeness near a sphere's 1.5, area near 4 pi r^2); unsmoothed, it is crumpled."""
    res, radius = 48, 0.6
    lattice = extraction.density_lattice(Sphere().sigma, BOX, res)
    rng = torch.Generator().manual_seed(int(torch.randint(0, 2**31, (1,))))
    bumpy = lattice * (1 + 0.9 * (torch.rand(lattice.shape, generator=rng) - 0.5))
    sphere_area = 4 * math.pi * radius ** 2
    crumpled, _ = guided.rest_surface(bumpy, BOX, 25.0, guided.GuidedConfig(res=res, smooth=0.0))
    smooth, _ = guided.rest_surface(bumpy, BOX, 25.0, guided.GuidedConfig(res=res, smooth=1.0))
    step = 2.0 / (res - 1)
    assert crumpled.area > 1.06 * sphere_area and metrics.mesh_cubeness(crumpled) > 1.515
    assert np.abs(np.linalg.norm(crumpled.vertices, axis=1) - radius).max() > 0.8 * step
    assert smooth.area == pytest.approx(sphere_area, rel=0.025)
    assert metrics.mesh_cubeness(smooth) == pytest.approx(1.5, abs=0.01)
    # the level set stays where it was: within half a lattice step of the sphere
    assert np.abs(np.linalg.norm(smooth.vertices, axis=1) - radius).max() < 0.5 * step
    # the smoothing is a Gaussian of that many lattice steps (a float64 reference)
    import scipy.ndimage as ndimage
    expected = ndimage.gaussian_filter(bumpy.double().numpy(), 1.0, mode="nearest")
    np.testing.assert_allclose(guided.smoothed(bumpy, 1.0).numpy(), expected, rtol=1e-4, atol=1e-3)


def test_stylized_field_survives_a_checkpoint(sphere_result):
    field = sphere_result.field
    state = deformation_state(field, guided.GuidedConfig(res=40, lam=1.0))
    again = deformed_from_state(state, Sphere())
    x = torch.rand(300, 3) * 2 - 1
    d = torch.nn.functional.normalize(torch.randn(300, 3), dim=-1)
    assert isinstance(again, StylizedField) and again.profile == field.profile
    assert torch.equal(field.sigma(x), again.sigma(x))
    assert torch.equal(field(x, d)[1], again(x, d)[1])
    assert math.isinf(float(again.signed_distance(torch.tensor([[2.0, 0.0, 0.0]]))))
