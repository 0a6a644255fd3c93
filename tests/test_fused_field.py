"""The fused density kernel (kernels/mlp.py via picawarp.fused_density) against the field's torch
layers: exact in float64 (shapes that differ from the default included), within bfloat16's
rounding at the default shape, and dispatched by ``RadianceField.sigma`` only where no gradient
is asked for."""

import pytest
import torch

from picawarp import fused_field as fused_density
from picawarp.field import FieldConfig, RadianceField


def random_field(dtype=torch.float64, **config) -> RadianceField:
    """A field with fresh He-scaled weights and random biases: activations keep their scale
    through the layers and the raw density takes both signs."""
    field = RadianceField(FieldConfig(scene_scale=1.3, **config)).to(dtype)
    with torch.no_grad():
        for name, p in field.named_parameters():
            p.normal_(0.0, (2.0 / p.shape[1]) ** 0.5 if p.dim() == 2 else 0.2)
    return field


def centre_density(field, x) -> None:
    """Shift the sigma head's bias so that the raw density's median over x is 0 (both signs)."""
    with torch.no_grad():
        field.sigma_head.bias -= reference_raw(field, x).median().to(field.sigma_head.bias.dtype)


def reference_raw(field, x):
    """The sigma head's output through the field's own torch layers."""
    with torch.no_grad():
        return field.sigma_head(field._position_branch(x, False)).squeeze(-1)


@pytest.mark.parametrize("config", [dict(width=32), dict(width=16, depth=4, pos_freqs=6),
                                    dict(width=32, depth=6, pos_freqs=4)])
def test_float64_kernel_equals_the_torch_layers(config):
    field = random_field(**config)
    x = torch.rand(203, 3, dtype=torch.float64) * 2.6 - 1.3  # not a multiple of a block's points
    centre_density(field, x)
    ref = reference_raw(field, x)
    got = fused_density.raw_density(field, x, torch.float64)
    assert got.dtype == torch.float64 and got.shape == (203,)
    assert (ref > 0).float().mean() > 0.2 and (ref < 0).float().mean() > 0.2  # both signs seen
    assert torch.allclose(got, ref, rtol=0, atol=1e-11 * ref.abs().max())


@pytest.mark.parametrize("points,threads", [(16, 32), (32, 128)])
def test_other_block_shapes(points, threads):
    field = random_field(width=16, depth=4, pos_freqs=2)
    x = torch.rand(77, 3, dtype=torch.float64) * 2 - 1
    ref = reference_raw(field, x)
    got = fused_density.raw_density(field, x, torch.float64, points=points, threads=threads)
    assert torch.allclose(got, ref, rtol=0, atol=1e-11 * ref.abs().max())


def test_every_layer_matters():
    """A change to any one weight or bias (the skip's columns on gamma(x) included) changes the
    kernel's output as it changes the torch layers'."""
    field = random_field(width=16, depth=4, pos_freqs=3)
    x = torch.rand(64, 3, dtype=torch.float64) * 2 - 1
    base = fused_density.raw_density(field, x, torch.float64)
    for name, p in field.named_parameters():
        if not (name.startswith("position_layers") or name.startswith("sigma_head")):
            continue
        with torch.no_grad():
            p.view(-1)[-1] += 0.5  # the last entry: the skip's gamma(x) columns for its weight
            moved = fused_density.raw_density(field, x, torch.float64)
            ref = reference_raw(field, x)
            p.view(-1)[-1] -= 0.5
        assert not torch.allclose(moved, base), name
        assert torch.allclose(moved, ref, atol=1e-11 * ref.abs().max()), name


def test_bfloat16_kernel_is_within_bfloat16_rounding():
    field = random_field(dtype=torch.float32)
    x = torch.rand(150, 3) * 2.6 - 1.3
    exact = reference_raw(field.double(), x.double())
    field.float()
    got = fused_density.raw_density(field, x, torch.bfloat16)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        autocast = reference_raw(field, x).float()
    scale = exact.abs().max()
    kernel_error = (got.double() - exact).abs().max() / scale
    autocast_error = (autocast.double() - exact).abs().max() / scale
    assert got.dtype == torch.float32
    assert kernel_error < 2e-2
    assert kernel_error < 3 * autocast_error + 1e-3  # no worse than torch's own bf16 layers
    assert kernel_error > 1e-5  # it did round to bfloat16


@pytest.mark.parametrize("activation", ["relu", "softplus"])
def test_field_sigma_dispatches_the_kernel_without_grad(activation):
    field = random_field(dtype=torch.float32, width=32, density_activation=activation)
    field.density_kernel = True
    x = torch.rand(4, 25, 3) * 2 - 1
    centre_density(field, x)
    with torch.no_grad():
        fused = field.sigma(x)
    assert fused.shape == (4, 25)
    raw = fused_density.raw_density(field, x.reshape(-1, 3), torch.bfloat16).reshape(4, 25)
    assert torch.equal(fused, field.activate_density(raw))
    # with a gradient asked for, the torch layers run (the kernel has no backward)
    x.requires_grad_(True)
    sigma = field.sigma(x)
    sigma.sum().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0
    assert torch.allclose(sigma.detach(), fused, atol=0.05 * fused.abs().max())


def test_kernel_is_off_by_default_on_the_cpu():
    field = random_field(dtype=torch.float32, width=32)
    x = torch.rand(10, 3)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        assert torch.equal(field.sigma(x), field._density(field._position_branch(x, False)).float())
