"""The guided stylization: the lattice deformation, its least-squares fit, a sphere carried onto
Liu & Jacobson's cube, and its checkpoint round trip."""

import numpy as np
import torch

from picawarp.geometry import extraction, metrics
from picawarp.stylize import guided
from picawarp.stylize.deformed import (DeformedField, LatticeDensityField, deformation_state,
                                       deformed_from_state)

BOX = ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))


class Sphere(torch.nn.Module):
    """Analytic density: a smooth step from 50 inside to 0 outside a sphere of radius 0.6."""

    def sigma(self, x):
        return 50.0 * torch.sigmoid((0.6 - x.norm(dim=-1)) / 0.02)

    def forward(self, x, d):
        return self.sigma(x), torch.full_like(x, 0.5)


def trilinear_reference(values: np.ndarray, box, p: np.ndarray) -> np.ndarray:
    """float64 trilinear interpolation of (3, n, n, n) node values at points p (P, 3), by hand."""
    n = values.shape[-1]
    lo, hi = (np.asarray(c, np.float64) for c in box)
    u = (p - lo) / (hi - lo) * (n - 1)
    i0 = np.clip(np.floor(u).astype(int), 0, n - 2)
    f = u - i0
    out = np.zeros((len(p), 3))
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                w = ((f[:, 0] if dx else 1 - f[:, 0]) * (f[:, 1] if dy else 1 - f[:, 1])
                     * (f[:, 2] if dz else 1 - f[:, 2]))
                out += w[:, None] * values[:, i0[:, 0] + dx, i0[:, 1] + dy, i0[:, 2] + dz].T
    return out


def test_grid_deformation_is_trilinear_on_an_anisotropic_box():
    rng = np.random.default_rng(0)
    box = ((-1.0, -0.5, 0.0), (1.0, 1.5, 0.5))
    values = rng.normal(size=(3, 7, 7, 7)).astype(np.float32).astype(np.float64)  # as stored
    d = guided.GridDeformation(box, 7, torch.from_numpy(values))
    lo, hi = np.array(box[0]), np.array(box[1])
    p = lo + (hi - lo) * rng.random((400, 3))
    got = d(torch.from_numpy(p)).numpy()  # float64 in, float64 out
    assert np.allclose(got, trilinear_reference(values, box, p), atol=1e-10)
    # and the sparse matrix of the fit is the same interpolation
    A = guided.trilinear_matrix(p, lo, hi, 7)
    assert np.allclose(np.stack([A @ values[c].reshape(-1) for c in range(3)], 1), got, atol=1e-10)
    assert np.allclose(A.sum(1), 1.0)


def test_lattice_fit_recovers_a_smooth_displacement():
    """Points on a sphere displaced by a smooth field t(p): the fit reproduces it there to well
    under 1% of its size, and a heavy smoothness weight flattens it (the weight acts)."""
    rng = np.random.default_rng(1)
    p = rng.normal(size=(6000, 3))
    p = 0.6 * p / np.linalg.norm(p, axis=1, keepdims=True)
    t = 0.1 * np.stack([np.sin(2 * p[:, 1]), p[:, 0] * p[:, 2], np.cos(p[:, 0])], 1)
    w = np.full(len(p), 4 * np.pi * 0.36 / len(p))
    for smooth, bound in ((1e-3, 0.01), (1e3, None)):
        values = guided.fit_deformation(p, t, w, BOX, 32, smooth, 400)
        fit = guided.GridDeformation(BOX, 32, torch.from_numpy(values))(torch.from_numpy(p)).numpy()
        err = np.linalg.norm(fit - t, axis=1).mean() / np.linalg.norm(t, axis=1).mean()
        if bound is not None:
            assert err < bound
        else:
            assert err > 0.3


def test_sphere_is_carried_onto_the_cubified_mesh():
    torch.set_num_threads(1)
    cfg = guided.GuidedConfig(res=40)
    base = Sphere()
    result = guided.guided_deformation(base.sigma, BOX, 25.0, cfg)
    deformed = guided.guided_field(base, result, BOX)
    before = extraction.extract_mesh(base.sigma, BOX, 25.0, 40).scene_mesh
    after = extraction.extract_mesh(deformed.sigma, BOX, 25.0, 40).scene_mesh
    target = metrics.mesh_cubeness(result.stylized_mesh)
    assert metrics.mesh_cubeness(before) > 1.45 and target < 1.2  # L&J made a cube of it
    assert metrics.mesh_cubeness(after) < target + 0.03  # and the field followed
    assert metrics.chamfer_distance(after, result.stylized_mesh) < 0.01
    assert metrics.connected_components(after)[0] == 1
    assert result.summary["fit_residual_mean"] < 0.05 * result.summary["displacement_mean"]


def test_guided_deformation_survives_a_checkpoint():
    rng = np.random.default_rng(3)
    d = guided.GridDeformation(BOX, 5, torch.from_numpy(rng.normal(size=(3, 5, 5, 5)) * 0.05))
    lattice = extraction.density_lattice(Sphere().sigma, BOX, 12)
    keep = np.ones((12, 12, 12), dtype=bool)
    keep[:3] = False
    deformed = DeformedField(LatticeDensityField(Sphere(), lattice, BOX), d, BOX, keep)
    state = deformation_state(deformed, guided.GuidedConfig())
    again = deformed_from_state(state, Sphere())
    x = torch.rand(300, 3) * 2 - 1
    assert torch.equal(deformed.sigma(x), again.sigma(x))
    assert (deformed.sigma(x) == 0).any() and (deformed.sigma(x) > 0).any()
    assert isinstance(again.deformation, guided.GridDeformation)
    assert isinstance(again.base, LatticeDensityField)


def test_lattice_density_interpolates_the_nodes():
    """At the nodes the lattice field is the field itself; between them, trilinear."""
    lattice = extraction.density_lattice(Sphere().sigma, BOX, 9)
    field = LatticeDensityField(Sphere(), lattice, BOX)
    nodes = extraction.lattice_points(BOX, 9, 0, 9 ** 3)
    assert torch.allclose(field.sigma(nodes), lattice.reshape(-1), atol=1e-4)
    p = torch.rand(200, 3, dtype=torch.float64) * 2 - 1
    ref = trilinear_reference(lattice.double().numpy()[None].repeat(3, 0), BOX, p.numpy())[:, 0]
    assert np.allclose(field.sigma(p).numpy(), ref, atol=1e-9)


def test_floaters_are_left_out_and_the_objects_kept():
    """A sphere and a speck far from it: the keep lattice drops the speck, keeps the sphere
    with its margin, and the deformed field has no density at the speck."""

    class SphereAndSpeck(Sphere):
        def sigma(self, x):
            speck = 50.0 * torch.sigmoid((0.08 - (x - torch.tensor([0.8, 0.8, 0.8])).norm(dim=-1)) / 0.01)
            return super().sigma(x) + speck

    base = SphereAndSpeck()
    lattice = extraction.density_lattice(base.sigma, BOX, 40)
    keep = guided.keep_mask(lattice, 25.0, 0.01, 2)
    pts = extraction.lattice_points(BOX, 40, 0, 40 ** 3).reshape(40, 40, 40, 3)
    inside_sphere = pts.norm(dim=-1) < 0.6
    assert keep[inside_sphere.numpy()].all()
    speck_nodes = (pts - torch.tensor([0.8, 0.8, 0.8])).norm(dim=-1) < 0.06
    assert speck_nodes.any() and not keep[speck_nodes.numpy()].any()
    identity = guided.GridDeformation(BOX, 4)
    deformed = DeformedField(base, identity, BOX, keep)
    probe = torch.tensor([[0.8, 0.8, 0.8], [0.0, 0.0, 0.0]])
    assert deformed.sigma(probe)[0] == 0 and deformed.sigma(probe)[1] > 45
    assert metrics.connected_components(extraction.extract_mesh(deformed.sigma, BOX, 25.0, 40).scene_mesh)[0] == 1
