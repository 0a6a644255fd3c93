import math

import numpy as np
import pytest
import torch
import trimesh

from picawarp.geometry import metrics


def rotation_z(degrees):
    t = math.radians(degrees)
    return np.array([[math.cos(t), -math.sin(t), 0], [math.sin(t), math.cos(t), 0], [0, 0, 1]])


@pytest.fixture(scope="module")
def sphere():
    return trimesh.creation.icosphere(subdivisions=5)


# ---- cubeness ------------------------------------------------------------------------------

def test_cubeness_of_a_fine_icosphere_is_one_and_a_half(sphere):
    assert metrics.mesh_cubeness(sphere) == pytest.approx(1.5, rel=0.01)


def test_cubeness_of_a_cube_is_one():
    assert metrics.mesh_cubeness(trimesh.creation.box()) == pytest.approx(1.0, abs=1e-12)


def test_cubeness_of_a_cube_turned_45_degrees_about_z():
    box = trimesh.creation.box()
    turned = (box.vertices @ rotation_z(45).T, box.faces)
    assert metrics.mesh_cubeness(turned) == pytest.approx((math.sqrt(2) * 4 + 2) / 6, abs=1e-6)


def test_cubeness_is_invariant_to_scaling_and_translation(sphere):
    vertices = sphere.vertices @ rotation_z(17).T  # an irregular orientation
    before = metrics.mesh_cubeness((vertices, sphere.faces))
    for scale, shift in [(1e-3, (5, -2, 1)), (250.0, (-40, 0, 7))]:
        after = metrics.mesh_cubeness((vertices * scale + np.array(shift), sphere.faces))
        assert after == pytest.approx(before, rel=1e-10)


# ---- distances, volumes ----------------------------------------------------------------------

def test_surface_samples_lie_on_the_surface_and_repeat_with_the_seed():
    box = trimesh.creation.box()
    p = metrics.surface_samples(box, 5000, seed=3)
    assert p.shape == (5000, 3)
    assert np.allclose(np.abs(p).max(axis=1), 0.5)
    assert np.array_equal(p, metrics.surface_samples(box, 5000, seed=3))
    assert not np.array_equal(p, metrics.surface_samples(box, 5000, seed=4))
    # uniform by area: each of the six faces gets about a sixth
    face = np.argmax(np.abs(p), axis=1) * 2 + (p[np.arange(5000), np.argmax(np.abs(p), axis=1)] > 0)
    assert np.allclose(np.bincount(face, minlength=6) / 5000, 1 / 6, atol=0.02)


def test_chamfer_and_hausdorff_of_a_mesh_with_itself_are_zero(sphere):
    assert metrics.chamfer_distance(sphere, sphere) == 0.0
    assert metrics.hausdorff_distance(sphere, sphere) == 0.0


def test_chamfer_of_spheres_of_two_radii_is_the_radius_gap(sphere):
    inner = (sphere.vertices * 1.0, sphere.faces)
    outer = (sphere.vertices * 1.2, sphere.faces)
    diag = metrics.bbox_diagonal(outer)
    expected = 0.2 / diag  # every point of one sphere is |r1 - r2| from the other
    # (kd-tree queries slow down as the surfaces part: 20k samples keep this under a second)
    assert metrics.chamfer_distance(inner, outer, n=20000) == pytest.approx(expected, rel=0.005)
    assert metrics.hausdorff_distance(inner, outer, n=20000) == pytest.approx(expected, rel=0.01)
    # units of the reference's diagonal: swapping the roles rescales by the diagonals' ratio
    swapped = metrics.chamfer_distance(outer, inner, n=20000)
    assert swapped == pytest.approx(0.2 / metrics.bbox_diagonal(inner), rel=0.005)


def test_volume_and_area_ratios_of_scaled_spheres(sphere):
    small = (sphere.vertices * 0.5, sphere.faces)
    assert metrics.volume_ratio(small, sphere) == pytest.approx(0.125, rel=1e-12)
    assert metrics.area_ratio(small, sphere) == pytest.approx(0.25, rel=1e-12)
    assert metrics.signed_volume(sphere) == pytest.approx(4 / 3 * math.pi, rel=0.01)


# ---- topology -------------------------------------------------------------------------------

def test_components_count_and_largest_area_fraction():
    a = trimesh.creation.box(extents=(1, 1, 1))
    b = trimesh.creation.box(extents=(2, 2, 2))
    b.vertices += 5
    both = trimesh.util.concatenate([a, b])
    count, largest = metrics.connected_components(both)
    assert count == 2
    assert largest == pytest.approx(24 / 30)
    assert metrics.connected_components(a) == (1, 1.0)


def test_watertight():
    box = trimesh.creation.box()
    assert metrics.is_watertight(box)
    assert not metrics.is_watertight((box.vertices, box.faces[1:]))  # a hole
    flipped = box.faces.copy()
    flipped[0] = flipped[0, ::-1]
    assert not metrics.is_watertight((box.vertices, flipped))  # inconsistent orientation


def test_shape_report_holds_every_metric(sphere):
    report = metrics.shape_report((sphere.vertices * 1.1, sphere.faces), sphere, n=2000)
    for key in ("cubeness", "reference_cubeness", "chamfer", "hausdorff", "volume_ratio",
                "area_ratio", "components", "largest_component_area_fraction", "watertight"):
        assert key in report
    assert report["volume_ratio"] == pytest.approx(1.331)
    assert report["components"] == 1 and report["watertight"]


# ---- images ---------------------------------------------------------------------------------

def test_psnr_of_a_known_mse_is_exact(rng):
    a = torch.rand(32, 24, 3, generator=rng, dtype=torch.float64) * 0.6 + 0.2
    signs = torch.where(torch.rand(a.shape, generator=rng) < 0.5, -1.0, 1.0).double()
    b = a + 0.1 * signs  # MSE = 0.01 exactly
    assert metrics.psnr(a, b) == pytest.approx(20.0, abs=1e-9)
    assert metrics.psnr(a.float(), a.float()) == math.inf
    assert metrics.psnr(a.numpy(), (a + 0.01).numpy()) == pytest.approx(40.0, abs=1e-9)


def ssim_by_windows(a, b):
    """SSIM by brute force: every valid 11x11 window, weighted statistics written out."""
    x = np.arange(11) - 5.0
    g = np.exp(-(x**2) / (2 * 1.5**2))
    w = np.outer(g, g) / np.outer(g, g).sum()
    c1, c2 = 0.01**2, 0.03**2
    values = []
    for ch in range(a.shape[2]):
        for i in range(a.shape[0] - 10):
            for j in range(a.shape[1] - 10):
                pa, pb = a[i:i + 11, j:j + 11, ch], b[i:i + 11, j:j + 11, ch]
                ma, mb = (w * pa).sum(), (w * pb).sum()
                va, vb = (w * (pa - ma) ** 2).sum(), (w * (pb - mb) ** 2).sum()
                cov = (w * (pa - ma) * (pb - mb)).sum()
                values.append((2 * ma * mb + c1) * (2 * cov + c2) / ((ma**2 + mb**2 + c1) * (va + vb + c2)))
    return float(np.mean(values))


def test_ssim_of_an_image_with_itself_is_one(rng):
    a = torch.rand(20, 17, 3, generator=rng)
    assert metrics.ssim(a, a) == pytest.approx(1.0, abs=1e-12)
    assert metrics.ssim(a[..., 0], a[..., 0]) == pytest.approx(1.0, abs=1e-12)


def test_ssim_matches_window_by_window_reference_and_drops_with_noise(rng):
    base = torch.linspace(0, 1, 19 * 23, dtype=torch.float64).reshape(19, 23, 1).repeat(1, 1, 3)
    base = (base + 0.2 * torch.rand(base.shape, generator=rng, dtype=torch.float64)).clamp(0, 1)
    previous = 1.0
    for level in (0.02, 0.1, 0.3):
        noisy = (base + level * torch.randn(base.shape, generator=rng, dtype=torch.float64)).clamp(0, 1)
        value = metrics.ssim(base, noisy)
        assert value == pytest.approx(ssim_by_windows(base.numpy(), noisy.numpy()), abs=1e-10)
        assert value < previous
        previous = value
    assert previous < 0.8
