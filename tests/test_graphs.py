"""CUDA graphs of the field's training passes replay exactly what eager PyTorch computes."""

import pytest
import torch

from picawarp.nerf.field import FieldConfig, RadianceField, compute_precision

cuda = pytest.mark.cuda


@cuda
@pytest.mark.parametrize("precision, compile, warp_encoding",
                         [("fp32", False, False), ("bf16", False, False), ("bf16", True, False),
                          ("bf16", False, True)])
def test_graphed_training_pass_matches_eager_outputs_and_gradients(precision, compile,
                                                                   warp_encoding):
    from picawarp.nerf.graphs import GraphedField, compile_available

    if compile and not compile_available():
        pytest.skip("torch.compile needs Triton on CUDA")
    torch.manual_seed(0)
    device = torch.device("cuda")
    field = RadianceField(FieldConfig(width=64, depth=4)).to(device)
    field.warp_encoding = warp_encoding  # Warp launches inside the captures (bf16: fused rows)
    graphed = GraphedField(field, compile=compile)
    for step in range(3):  # fresh inputs each time: the graph must read them, not its capture's
        x = torch.rand(4096, 3, device=device) * 2 - 1
        d = torch.nn.functional.normalize(torch.randn(4096, 3, device=device), dim=-1)
        w = torch.rand(4096, 4, device=device)

        def run(fn):  # in a function: no autograd graph of the eager pass outlives it (a live one
            # would tie the parameters' AccumulateGrad nodes to the legacy stream during capture)
            field.zero_grad(set_to_none=True)
            with compute_precision(device, precision):
                sigma, rgb = fn(x, d)
            ((sigma * w[:, 0]).sum() + (rgb * w[:, 1:]).sum()).backward()
            return [p.grad.clone() for p in field.parameters()], sigma.detach(), rgb.detach()

        grads = [run(field), run(graphed)]
        (g_eager, s_eager, c_eager), (g_graph, s_graph, c_graph) = grads
        # cuBLAS may pick other kernels under capture: equal up to rounding, not bit for bit
        tol = dict(rtol=1e-4, atol=1e-5) if precision == "fp32" else dict(rtol=2e-2, atol=2e-3)
        torch.testing.assert_close(s_graph, s_eager, **tol)
        torch.testing.assert_close(c_graph, c_eager, **tol)
        for a, b in zip(g_graph, g_eager):
            scale = b.abs().max().item() + 1e-12
            torch.testing.assert_close(a / scale, b / scale, **tol)
        with torch.no_grad():  # an optimizer step in place: the next replay must see it
            for p in field.parameters():
                p.add_(0.01 * torch.randn_like(p))
        with compute_precision(device, precision):
            torch.testing.assert_close(graphed.sigma(x), field.sigma(x), **tol)
    assert graphed.captured() == {"training": 1, "density": 1}  # one shape: one graph of each
    assert 0 < graphed.capture_seconds < 60  # the captures were timed


@cuda
def test_graphed_density_passes_match_eager_with_and_without_graphs():
    from picawarp.nerf.graphs import GraphedField

    torch.manual_seed(1)
    device = torch.device("cuda")
    field = RadianceField(FieldConfig(width=64, depth=4)).to(device)
    eager, graphed = GraphedField(field, density_graphs=False), GraphedField(field)
    for n in (4096, 8192, 4096):  # a second shape, and the first one again (a replay)
        x = torch.rand(n, 3, device=device) * 2 - 1
        expected = field.sigma(x)
        torch.testing.assert_close(eager.sigma(x), expected, rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(graphed.sigma(x), expected, rtol=1e-4, atol=1e-5)
    assert eager.captured() == {"training": 0, "density": 0} and eager.capture_seconds == 0
    assert graphed.captured() == {"training": 0, "density": 2}
