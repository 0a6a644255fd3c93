"""The deformation stylization: identity at D = 0, ARAP and nearest rotation, a sphere gets cubic."""

import numpy as np
import torch

from picawarp.geometry import extraction, metrics
from picawarp.nerf.field import FieldConfig, RadianceField
from picawarp.stylize import learned


class Sphere(torch.nn.Module):
    """Analytic density: a smooth step from 50 inside to 0 outside a sphere of radius 0.6."""

    def sigma(self, x):
        return 50.0 * torch.sigmoid((0.6 - x.norm(dim=-1)) / 0.02)

    def forward(self, x, d):
        return self.sigma(x), torch.full_like(x, 0.5)


BOX = ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))


def test_zero_deformation_reproduces_the_field():
    torch.manual_seed(0)
    base = RadianceField(FieldConfig(width=32, depth=4, density_activation="softplus"))
    deformed = learned.DeformedField(base, learned.Deformation())
    x, d = torch.rand(500, 3) * 2 - 1, torch.nn.functional.normalize(torch.randn(500, 3), dim=1)
    s0, c0 = base(x, d)
    s1, c1 = deformed(x, d)
    assert torch.equal(s0, s1) and torch.equal(c0, c1)
    assert torch.equal(deformed.sigma(x), base.sigma(x))
    assert not any(p.requires_grad for p in base.parameters())


def test_arap_zero_for_rigid_positive_for_shear():
    theta = 0.7
    R = torch.tensor([[np.cos(theta), -np.sin(theta), 0], [np.sin(theta), np.cos(theta), 0], [0, 0, 1]],
                     dtype=torch.float64)
    x = torch.rand(64, 3, dtype=torch.float64)
    rigid = lambda p: p @ R.T + torch.tensor([0.3, -0.1, 0.2], dtype=torch.float64)  # noqa: E731
    J = learned.jacobian(rigid, x, 1e-3)
    assert torch.allclose(J, R.expand_as(J), atol=1e-8)
    assert float(learned.arap_energy(J)) < 1e-12
    shear = torch.eye(3, dtype=torch.float64)
    shear[0, 1] = 0.5
    J = learned.jacobian(lambda p: p @ shear.T, x, 1e-3)
    assert float(learned.arap_energy(J)) > 1e-2


def test_arap_gradient_is_two_j_minus_r():
    J = (torch.eye(3) + 0.3 * torch.randn(16, 3, 3, generator=torch.Generator().manual_seed(1))).double()
    J.requires_grad_(True)
    learned.arap_energy(J).backward()
    R = learned.nearest_rotation(J.detach())
    assert torch.allclose(J.grad, 2 * (J.detach() - R) / J.shape[0], atol=1e-12)


def test_nearest_rotation_in_so3_and_matches_numpy():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(200, 3, 3))
    R = learned.nearest_rotation(torch.as_tensor(A)).numpy()
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-10)
    assert np.allclose(np.linalg.det(R), 1.0, atol=1e-10)
    for a, r in zip(A, R):
        U, _, Vt = np.linalg.svd(a)
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
        assert np.allclose(r, U @ D @ Vt, atol=1e-10)


def test_inverse_warp_solves_the_fixed_point():
    torch.manual_seed(0)
    d = learned.Deformation()
    torch.nn.init.normal_(d.out.weight, std=0.05)
    p = torch.rand(300, 3) * 2 - 1
    x = learned.inverse_warp(d, p, iters=5)
    with torch.no_grad():
        assert float((x + d(x) - p).abs().max()) < 1e-5


def test_sphere_becomes_cubic_and_keeps_its_volume():
    torch.set_num_threads(1)
    cfg = learned.StylizeConfig(lam=1.0, iters=120, res=40, surface_points=1024, volume_points=1024,
                                pool=4000, lr=5e-3)
    base = Sphere()
    result = learned.stylize(base, BOX, cfg, threshold=25.0)
    before = extraction.extract_mesh(base.sigma, BOX, 25.0, 48).scene_mesh
    after = extraction.extract_mesh(result.field.sigma, BOX, 25.0, 48).scene_mesh
    assert metrics.mesh_cubeness(before) > 1.45
    assert metrics.mesh_cubeness(after) < 1.25
    assert 0.8 < metrics.volume_ratio(after, before) < 1.2
    assert metrics.connected_components(after)[0] == 1


def test_polar_rotation_matches_svd_and_has_a_gradient_at_identity():
    gen = torch.Generator().manual_seed(2)
    J = (torch.eye(3) + 0.2 * torch.randn(50, 3, 3, generator=gen)).double()
    assert torch.allclose(learned.polar_rotation(J), learned.nearest_rotation(J), atol=1e-9)
    I = torch.eye(3, dtype=torch.float64).expand(4, 3, 3).clone().requires_grad_(True)
    learned.polar_rotation(I).sum().backward()
    assert torch.isfinite(I.grad).all()
