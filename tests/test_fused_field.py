"""The fused kernels (kernels/mlp.py via picawarp.fused_field) against the field's torch layers:
the density pass and the training pass (outputs and every parameter's gradient) exact in float64
(shapes that differ from the default included), within bfloat16's rounding at the default shape,
gradcheck of the training pass's backward, and the field's dispatch to them."""

import pytest
import torch

from picawarp import fused_field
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
        centre = reference_raw(field, x).median() - 1e-3  # no point at a ReLU's kink
        field.sigma_head.bias -= centre.to(field.sigma_head.bias.dtype)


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
    got = fused_field.raw_density(field, x, torch.float64)
    assert got.dtype == torch.float64 and got.shape == (203,)
    assert (ref > 0).float().mean() > 0.2 and (ref < 0).float().mean() > 0.2  # both signs seen
    assert torch.allclose(got, ref, rtol=0, atol=1e-11 * ref.abs().max())


@pytest.mark.parametrize("points,threads", [(16, 32), (32, 128)])
def test_other_block_shapes(points, threads):
    field = random_field(width=16, depth=4, pos_freqs=2)
    x = torch.rand(77, 3, dtype=torch.float64) * 2 - 1
    ref = reference_raw(field, x)
    got = fused_field.raw_density(field, x, torch.float64, points=points, threads=threads)
    assert torch.allclose(got, ref, rtol=0, atol=1e-11 * ref.abs().max())


def test_density_skips_the_blocks_past_the_valid_count():
    field = random_field(width=16, depth=4, pos_freqs=2)
    x = torch.rand(300, 3, dtype=torch.float64) * 2 - 1
    full = fused_field.raw_density(field, x, torch.float64, points=16, threads=16)
    count = torch.tensor([70], dtype=torch.int32)  # blocks of 16: rows 70..79 in a valid block
    part = fused_field.raw_density(field, x, torch.float64, points=16, threads=16, n_valid=count)
    assert torch.equal(part[:70], full[:70])
    assert torch.all(part[80:] == 0) and not torch.all(full[80:] == 0)  # skipped blocks
    x[70:] = float("nan")  # never read
    again = fused_field.raw_density(field, x, torch.float64, points=16, threads=16, n_valid=count)
    assert torch.equal(again[:70], full[:70]) and not again.isnan().any()


def test_every_layer_matters():
    """A change to any one weight or bias of the position branch or the sigma head (and to the
    skip layer's columns on gamma(x) alone) changes the kernel's output as it changes the torch
    layers'."""
    field = random_field(width=16, depth=4, pos_freqs=3)
    x = torch.rand(64, 3, dtype=torch.float64) * 2 - 1
    base = fused_field.raw_density(field, x, torch.float64)
    skip_gamma = field.position_layers[field.skip_at].weight[:, field.config.width:]
    parts = [(name, p) for name, p in field.named_parameters()
             if name.startswith(("position_layers", "sigma_head"))] + [("skip on gamma(x)", skip_gamma)]
    for name, part in parts:
        change = 0.3 * torch.randn_like(part)
        with torch.no_grad():
            part += change
            moved = fused_field.raw_density(field, x, torch.float64)
            ref = reference_raw(field, x)
            part -= change
        assert not torch.allclose(moved, base), name
        assert torch.allclose(moved, ref, atol=1e-11 * ref.abs().max()), name


def test_bfloat16_kernel_is_within_bfloat16_rounding():
    field = random_field(dtype=torch.float32)
    x = torch.rand(150, 3) * 2.6 - 1.3
    exact = reference_raw(field.double(), x.double())
    field.float()
    got = fused_field.raw_density(field, x, torch.bfloat16)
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
        fused = field.sigma(x)  # float32 operands, as x
        with torch.autocast("cpu", dtype=torch.bfloat16):
            fused_bf16 = field.sigma(x)  # bfloat16 operands, as autocast
    assert fused.shape == fused_bf16.shape == (4, 25)
    for dtype, got in ((torch.float32, fused), (torch.bfloat16, fused_bf16)):
        raw = fused_field.raw_density(field, x.reshape(-1, 3), dtype).reshape(4, 25)
        assert torch.equal(got, field.activate_density(raw))
    assert not torch.equal(fused, fused_bf16)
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


def training_pass(field, x, d, fn):
    """Outputs and parameter gradients of a fixed random linear loss of (sigma, rgb)."""
    gen = torch.Generator().manual_seed(7)
    w_sigma = torch.randn(x.shape[0], generator=gen, dtype=x.dtype)
    w_rgb = torch.randn(x.shape[0], 3, generator=gen, dtype=x.dtype)
    field.zero_grad()
    sigma, rgb = fn(x, d)
    ((sigma * w_sigma).sum() + (rgb * w_rgb).sum()).backward()
    return [sigma.detach(), rgb.detach()] + [p.grad.clone() for p in field.parameters()]


def directions(n, dtype=torch.float64):
    return torch.nn.functional.normalize(torch.randn(n, 3, dtype=dtype), dim=-1)


@pytest.mark.parametrize("config", [dict(width=32), dict(width=16, depth=4, pos_freqs=6, dir_freqs=2),
                                    dict(width=32, depth=6, density_activation="softplus")])
def test_float64_training_pass_equals_the_torch_layers(config):
    field = random_field(**config)
    x = torch.rand(141, 3, dtype=torch.float64) * 2.6 - 1.3
    d = directions(141)
    centre_density(field, x)
    ref = training_pass(field, x, d, field._forward)
    got = training_pass(field, x, d, lambda x, d: fused_field.fused_forward(field, x, d, torch.float64))
    names = ["sigma", "rgb"] + [name for name, _ in field.named_parameters()]
    for name, a, b in zip(names, ref, got):
        assert a.shape == b.shape, name
        assert a.abs().max() > 0, name
        assert torch.allclose(b, a, rtol=0, atol=1e-11 * a.abs().max()), name


def test_training_pass_gradcheck():
    field = random_field(width=8, depth=2, pos_freqs=1, dir_freqs=1)
    x = torch.rand(20, 3, dtype=torch.float64) * 2 - 1
    d = directions(20)
    centre_density(field, x)
    params = tuple(field.parameters())  # gradcheck perturbs them in place: the field sees it

    def outputs(*_):
        sigma, rgb = fused_field.fused_forward(field, x, d, torch.float64, block=(16, 16))
        return sigma, rgb

    assert torch.autograd.gradcheck(outputs, params, eps=1e-6, atol=1e-7)


def test_bfloat16_training_pass_is_within_bfloat16_rounding():
    # softplus: with a ReLU at the head, the points nearest its kink switch sides with rounding
    # (each switch moves the head bias's gradient by that point's whole weight)
    field = random_field(dtype=torch.float32, density_activation="softplus")
    x = torch.rand(130, 3) * 2.6 - 1.3
    d = directions(130, torch.float32)
    centre_density(field, x)
    exact = training_pass(field.double(), x.double(), d.double(), field._forward)
    field.float()
    got = training_pass(field, x, d,
                        lambda x, d: fused_field.fused_forward(field, x, d, torch.bfloat16))

    def autocast_forward(x, d):
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return field._forward(x, d)

    autocast = training_pass(field, x, d, autocast_forward)
    for a, b, e in zip(exact, got, autocast):
        scale = a.abs().max()
        kernel_error = float((b.double() - a).abs().max() / scale)
        autocast_error = float((e.double() - a).abs().max() / scale)
        assert kernel_error < 3 * autocast_error + 2e-3


def test_field_forward_dispatches_the_training_kernels():
    field = random_field(dtype=torch.float32, width=32)
    x, d = torch.rand(50, 3), directions(50, torch.float32)
    centre_density(field, x)
    field.fused_mlp = True

    def under_autocast(x, d):
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return field(x, d)

    dispatched = training_pass(field, x, d, under_autocast)
    direct = training_pass(field, x, d,
                           lambda x, d: fused_field.fused_forward(field, x, d, torch.bfloat16))
    assert all(torch.equal(a, b) for a, b in zip(dispatched, direct))
    in_float32 = training_pass(field, x, d, field)  # without autocast: float32 operands
    field.fused_mlp = False
    plain = training_pass(field, x, d, field)
    torch_layers = training_pass(field, x, d, lambda x, d: field._forward(x, d))
    assert all(torch.equal(a, b) for a, b in zip(plain, torch_layers))
    for a, b in zip(plain, in_float32):
        assert torch.allclose(b, a, rtol=1e-4, atol=1e-5 * a.abs().max())
    assert not torch.equal(plain[1], dispatched[1])  # bf16 kernels: not the float32 layers
    # points that want a gradient (stage 2) keep torch's layers
    field.fused_mlp = True
    xg = x.clone().requires_grad_(True)
    sigma, _ = field(xg, d)
    sigma.sum().backward()
    assert xg.grad is not None and xg.grad.abs().sum() > 0


# the most shared memory a block may have on an H100 or H200 (opt-in, per block)
MAX_SHARED_PER_BLOCK = 227 * 1024


def test_default_kernels_fit_a_blocks_shared_memory_on_a_gpu():
    """A tile kernel needs the sum of its shared tiles for the whole block (Warp sizes the CUDA
    launch from it, also when it builds for the CPU): the default field's kernels must fit."""
    field = RadianceField(FieldConfig())
    x, d = torch.rand(64, 3), directions(64, torch.float32)
    sigma, rgb = fused_field.fused_forward(field, x, d, torch.bfloat16)  # builds every kernel
    (sigma.sum() + rgb.sum()).backward()
    kernels = vars(fused_field.kernels_for(field, torch.bfloat16))
    needs = {}
    for name, kernel in kernels.items():
        for module_exec in kernel.module.execs.values():  # Warp's per-launch metadata
            needs[name] = max(v for k, v in module_exec.meta.items() if k.endswith("_smem_bytes"))
    assert set(needs) == set(kernels)
    assert max(needs.values()) <= MAX_SHARED_PER_BLOCK, needs
    assert needs["position_forward"] > 64 * 1024  # the measure is the tiles' (not 0)
