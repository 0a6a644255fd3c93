import math

import torch

from picawarp.field import FieldConfig, RadianceField, encoded_size, positional_encoding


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
