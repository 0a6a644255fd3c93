import math

import pytest
import torch

from picawarp.nerf.field import (FieldConfig, RadianceField, encoded_size, padded_encoding,
                                 positional_encoding)


def test_positional_encoding_matches_nerf_formula(rng):
    p = torch.randn(7, 3, generator=rng, dtype=torch.float64)
    enc = positional_encoding(p, 4)
    assert enc.shape == (7, encoded_size(4)) == (7, 27)
    torch.testing.assert_close(enc[:, :3], p)
    for k in range(4):
        for axis in range(3):
            # layout: [p, sin(2^k pi p) for all k (3 each), cos(2^k pi p) for all k]
            torch.testing.assert_close(enc[:, 3 + 3 * k + axis], torch.sin(2**k * math.pi * p[:, axis]))
            torch.testing.assert_close(enc[:, 15 + 3 * k + axis], torch.cos(2**k * math.pi * p[:, axis]))


def test_architecture_and_sigma_ignores_direction(rng):
    f = RadianceField(FieldConfig()).double()
    assert len(f.position_layers) == 8 and f.position_layers[0].in_features == 63
    assert f.position_layers[4].in_features == 128 + 63  # the skip of gamma(x)
    assert f.color_layer.in_features == 128 + 27
    x = torch.randn(50, 3, generator=rng, dtype=torch.float64)
    d1 = torch.nn.functional.normalize(torch.randn(50, 3, generator=rng, dtype=torch.float64), dim=-1)
    d2 = torch.nn.functional.normalize(torch.randn(50, 3, generator=rng, dtype=torch.float64), dim=-1)
    s1, c1 = f(x, d1)
    s2, c2 = f(x, d2)
    torch.testing.assert_close(s1, s2)
    torch.testing.assert_close(f.sigma(x), s1)
    assert not torch.allclose(c1, c2)  # colour does depend on the view
    assert torch.all((c1 > 0) & (c1 < 1)) and torch.all(s1 >= 0)


def test_untrained_density_is_positive_so_relu_trains(rng):
    """With torch's default init the raw density is negative everywhere: a dead ReLU."""
    for act in ("relu", "softplus"):
        f = RadianceField(FieldConfig(density_activation=act))
        x = torch.rand(2000, 3, generator=rng) * 2 - 1
        s = f.sigma(x)
        assert (s > 0).float().mean() > 0.9
        s.sum().backward()
        assert f.sigma_head.weight.grad.abs().sum() > 0


def test_bf16_autocast_gives_float32_outputs_close_to_fp32_and_padding_is_invisible():
    """Under compute_precision("bf16") the outputs are float32, of the input's shape (1500 rows:
    padded to 2048 inside and cut back), within bfloat16 rounding of the fp32 field, and
    gradients reach every parameter."""
    from picawarp.nerf.field import compute_precision, resolve_precision

    torch.manual_seed(0)
    f = RadianceField(FieldConfig(width=64, depth=4))
    x = torch.rand(1500, 3) * 2 - 1
    d = torch.nn.functional.normalize(torch.randn(1500, 3), dim=-1)
    s32, c32 = f(x, d)
    with compute_precision(torch.device("cpu"), "bf16"):
        s16, c16 = f(x, d)
        s_only = f.sigma(x)
    assert s16.dtype == c16.dtype == torch.float32
    assert s16.shape == (1500,) and c16.shape == (1500, 3)
    assert torch.equal(s_only, s16)
    assert (c16 - c32).abs().max() < 0.02
    assert (s16 - s32).abs().max() < 0.05 * s32.abs().max() + 0.02
    (s16.sum() + c16.sum()).backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in f.parameters())
    assert resolve_precision("fp32", torch.device("cpu")) == "fp32"


def test_fused_gemm_relu_layer_gradcheck(rng):
    """The hand-written backward of relu(x W^T + b) in one GEMM, against finite differences."""
    from picawarp.nerf.field import _LinearReLU

    x = torch.randn(9, 5, generator=rng, dtype=torch.float64, requires_grad=True)
    w = torch.randn(4, 5, generator=rng, dtype=torch.float64, requires_grad=True)
    b = torch.randn(4, generator=rng, dtype=torch.float64, requires_grad=True)
    y = _LinearReLU.apply(x, w, b)
    assert 0 < (y > 0).sum() < y.numel()  # both sides of the ReLU are tested
    torch.testing.assert_close(y, torch.relu(x @ w.t() + b), rtol=0, atol=1e-14)
    assert torch.autograd.gradcheck(_LinearReLU.apply, (x, w, b))
    # inputs without a gradient (the encoded sample points): no dx, the same dW and db
    assert torch.autograd.gradcheck(_LinearReLU.apply, (x.detach(), w, b))


def test_padded_encoding_is_gamma_rounded_once_to_its_dtype(rng):
    """The encoding written in place equals the concatenated one, cast to the layers' dtype,
    bit for bit, with zero pad columns (the lead columns are left for the caller)."""
    p = torch.rand(257, 3, generator=rng) * 4 - 2
    for n_freqs, lead in ((10, 0), (4, 128), (0, 5)):
        ref = positional_encoding(p, n_freqs)
        for dtype in (torch.float32, torch.bfloat16):
            out = padded_encoding(p, n_freqs, dtype, lead=lead)
            cols = lead + ref.shape[1]
            assert out.dtype == dtype and out.shape[1] % 8 == 0 and out.shape[1] - cols < 8
            assert torch.equal(out[:, lead:cols], ref.to(dtype))
            assert not out[:, cols:].any()


def test_warp_encoding_is_gamma_of_float32_angles_rounded_once(rng):
    """ops.write_positional_encoding (one Warp launch) against float64 sin/cos of the float32
    angles torch forms, (2^k pi) p: within float32 rounding, and within half a bfloat16 step
    in bfloat16; the pad columns are zero and the lead columns untouched."""
    from picawarp.warp_ops.ops import write_positional_encoding

    p = torch.rand(301, 3, generator=rng) * 4 - 2
    for n_freqs, lead in ((10, 0), (4, 128), (0, 5)):
        freqs = (2.0 ** torch.arange(n_freqs, dtype=torch.float32)) * math.pi
        angles = (p[:, None, :] * freqs[:, None]).flatten(1).double()  # float32 products
        ref = torch.cat([p.double(), angles.sin(), angles.cos()], 1)
        cols = lead + ref.shape[1]
        for dtype, rtol in ((torch.float32, 0.0), (torch.bfloat16, 2.0**-8)):  # half a step
            out = torch.full((p.shape[0], cols + 3), 7.0, dtype=dtype)
            write_positional_encoding(out, p, n_freqs, first=lead)
            torch.testing.assert_close(out[:, lead:cols].double(), ref, rtol=rtol, atol=1e-6)
            assert not out[:, cols:].any() and bool((out[:, :lead] == 7).all())
    # and the field's padded rows are the same either way, up to float32 rounding
    for n_freqs, lead in ((10, 0), (4, 128)):
        a = padded_encoding(p, n_freqs, torch.float32, lead=lead)
        b = padded_encoding(p, n_freqs, torch.float32, lead=lead, warp=True)
        torch.testing.assert_close(b[:, lead:], a[:, lead:], rtol=0, atol=1e-6)


@pytest.mark.parametrize("depth", [8, 2, 1])
def test_fused_padded_layers_are_the_same_field(rng, depth):
    """fused_layers (CUDA's bf16 path: padded inputs, GEMM + ReLU epilogue, the layer before the
    skip writing into the skip's input rows) changes no output and no gradient, in float64 on
    fresh random weights; depth 2: the first layer writes into the rows it reads gamma(x) from,
    depth 1: no skip."""
    f = RadianceField(FieldConfig(depth=depth)).double()
    with torch.no_grad():
        for p in f.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=rng, dtype=p.dtype))
    x = torch.rand(300, 3, generator=rng, dtype=torch.float64) * 2 - 1
    d = torch.nn.functional.normalize(torch.randn(300, 3, generator=rng, dtype=torch.float64), dim=-1)
    results = []
    # plain; fused on sampled points (the encodings written in place), with the skip's rows
    # filled in place or concatenated; fused on points that need a gradient (concatenated, then
    # padded)
    for fused, input_grad, in_place in ((False, True, True), (True, False, True),
                                        (True, False, False), (True, True, True)):
        f.fused_layers, f.skip_in_place = fused, in_place
        f.zero_grad()
        xi, di = x.clone().requires_grad_(input_grad), d.clone().requires_grad_(input_grad)
        sigma, rgb = f(xi, di)
        (sigma.square().mean() + (rgb * torch.linspace(0, 1, 3, dtype=rgb.dtype)).sum(-1).mean()).backward()
        input_grads = [xi.grad, di.grad] if input_grad else []
        results.append([sigma.detach(), rgb.detach(), f.sigma(x).detach()]
                       + [p.grad.clone() for p in f.parameters()] + input_grads)
    assert results[0][0].gt(0).float().mean() > 0.2  # a density that is not all clipped
    assert len(results[0]) == len(results[3]) == len(results[1]) + 2
    for fused in results[1:]:  # the input gradients too, where the points need them
        for b, plain in zip(fused, results[0], strict=False):
            torch.testing.assert_close(b, plain, rtol=1e-12, atol=1e-12)
    f.fused_layers = None  # the default: plain on the CPU, even under autocast
    assert not f._fused(x)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert not f._fused(x.float())


@pytest.mark.parametrize("in_place", [True, False])
def test_fused_layers_graph_is_freed_with_its_outputs(rng, in_place):
    """A fused pass's autograd nodes die with its outputs, with no garbage collection: the layer
    that writes h into the skip's rows must not keep the rows' view read by the first layer
    alive (a cycle through that view leaked every step's graph, and under CUDA graphs tied the
    parameters' AccumulateGrad nodes to the stream of an earlier eager pass)."""
    import gc
    import weakref

    f = RadianceField(FieldConfig(width=32, depth=4))
    f.fused_layers, f.skip_in_place = True, in_place
    x = torch.rand(64, 3, generator=rng) * 2 - 1
    d = torch.nn.functional.normalize(torch.randn(64, 3, generator=rng), dim=-1)

    def pass_nodes():
        sigma, rgb = f(x, d)
        nodes, stack = [], [sigma.grad_fn, rgb.grad_fn]
        while stack:
            node = stack.pop()
            if node is not None and not any(n() is node for n in nodes):
                if type(node).__name__.startswith("_LinearReLU"):  # the custom Functions' nodes
                    nodes.append(weakref.ref(node))
                stack += [m for m, _ in node.next_functions]
        (sigma.sum() + rgb.sum()).backward()
        return nodes

    gc.disable()
    try:
        nodes = pass_nodes()
        assert len(nodes) >= 4
        assert [type(n()).__name__ for n in nodes if n() is not None] == []
    finally:
        gc.enable()
