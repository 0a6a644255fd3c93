import pytest
import torch
from reference import composite_reference

from picawarp.warp_ops import ops


def random_rays(gen, n_rays, n_samples, dtype):
    sigma = torch.rand(n_rays * n_samples, generator=gen, dtype=torch.float64) * 8.0
    sigma[torch.rand(sigma.shape, generator=gen) < 0.3] = 0.0  # empty space
    rgb = torch.rand(n_rays * n_samples, 3, generator=gen, dtype=torch.float64)
    delta = torch.rand(n_rays * n_samples, generator=gen, dtype=torch.float64) * 0.2 + 1e-3
    t = torch.cumsum(delta.reshape(n_rays, n_samples), 1).reshape(-1) + 0.5
    bg = torch.rand(n_rays, 3, generator=gen, dtype=torch.float64)
    offsets = torch.arange(0, n_rays * n_samples + 1, n_samples, dtype=torch.int32)
    return [x.to(dtype) for x in (sigma, rgb, t, delta)] + [offsets, bg.to(dtype)]


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("n_samples", [1, 7, 64])
def test_forward_matches_cumprod_reference(rng, dtype, n_samples):
    sigma, rgb, t, delta, offsets, bg = random_rays(rng, 33, n_samples, dtype)
    out = ops.composite(sigma, rgb, t, delta, offsets, bg)
    ref = composite_reference(*(x.double() for x in (sigma, rgb, t, delta)), 33, n_samples, bg.double())
    tol = 1e-12 if dtype == torch.float64 else 2e-5
    torch.testing.assert_close(out.color.double(), ref[0], atol=tol, rtol=tol)
    torch.testing.assert_close(out.opacity.double(), ref[1], atol=tol, rtol=tol)
    torch.testing.assert_close(out.depth.double(), ref[2], atol=tol * 10, rtol=tol)


@pytest.mark.parametrize("n_samples", [5, 48, 128])
def test_backward_matches_autograd_of_reference(rng, n_samples):
    """Sample counts above 16 are where Warp's loop autodiff silently fails: we use a closed form."""
    n_rays = 21
    sigma, rgb, t, delta, offsets, bg = random_rays(rng, n_rays, n_samples, torch.float64)
    gc = torch.randn(n_rays, 3, generator=rng, dtype=torch.float64)
    ga = torch.randn(n_rays, generator=rng, dtype=torch.float64)
    gd = torch.randn(n_rays, generator=rng, dtype=torch.float64)
    grads = []
    for fn in ("warp", "ref"):
        s = sigma.clone().requires_grad_()
        c = rgb.clone().requires_grad_()
        if fn == "warp":
            out = ops.composite(s, c, t, delta, offsets, bg)
            color, opac, depth = out.color, out.opacity, out.depth
        else:
            color, opac, depth = composite_reference(s, c, t, delta, n_rays, n_samples, bg)
        ((color * gc).sum() + (opac * ga).sum() + (depth * gd).sum()).backward()
        grads.append((s.grad, c.grad))
    torch.testing.assert_close(grads[0][0], grads[1][0], atol=1e-10, rtol=1e-9)
    torch.testing.assert_close(grads[0][1], grads[1][1], atol=1e-10, rtol=1e-9)


def test_gradcheck_composite(rng):
    sigma, rgb, t, delta, offsets, bg = random_rays(rng, 4, 20, torch.float64)
    sigma.requires_grad_()
    rgb.requires_grad_()

    def f(s, c):
        out = ops.composite(s, c, t, delta, offsets, bg)
        return out.color, out.opacity, out.depth

    assert torch.autograd.gradcheck(f, (sigma, rgb), eps=1e-6, atol=1e-7)


def test_packed_rays_of_different_lengths(rng):
    """Ragged packing (ray r owns offsets[r]:offsets[r+1]) equals compositing each ray alone."""
    counts = [0, 3, 17, 1, 40]
    offsets = torch.tensor([0] + list(torch.cumsum(torch.tensor(counts), 0)), dtype=torch.int32)
    n = int(offsets[-1])
    sigma = torch.rand(n, generator=rng, dtype=torch.float64) * 5
    rgb = torch.rand(n, 3, generator=rng, dtype=torch.float64)
    delta = torch.rand(n, generator=rng, dtype=torch.float64) * 0.1
    t = torch.cumsum(delta, 0)
    bg = torch.rand(len(counts), 3, generator=rng, dtype=torch.float64)
    out = ops.composite(sigma, rgb, t, delta, offsets, bg)
    for r, c in enumerate(counts):
        a, b = int(offsets[r]), int(offsets[r + 1])
        ref = composite_reference(sigma[a:b], rgb[a:b], t[a:b], delta[a:b], 1, c, bg[r : r + 1])
        torch.testing.assert_close(out.color[r : r + 1], ref[0])
        torch.testing.assert_close(out.opacity[r : r + 1], ref[1])
    torch.testing.assert_close(out.color[0], bg[0])  # a ray with no samples shows the background
