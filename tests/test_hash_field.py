"""The hash field: its calls, its start, its density gradient, checkpoints, and training."""

import json

import pytest
import torch

from picawarp.nerf.fields import build_field, field_kind
from picawarp.nerf.hash_field import HashField, HashFieldConfig, spherical_harmonics, trunc_exp


def _small(**kw):
    return HashFieldConfig(levels=4, features=2, log2_table=10, min_res=4, max_res=32, hidden=16,
                           **kw)


def test_outputs_and_density_independent_of_direction():
    f = HashField(_small())
    torch.nn.init.normal_(f.table, std=0.5)  # a field with structure, not the near-zero start
    x = torch.rand(100, 3) * 3.0 - 1.5
    d1 = torch.nn.functional.normalize(torch.randn(100, 3), dim=-1)
    d2 = torch.nn.functional.normalize(torch.randn(100, 3), dim=-1)
    s1, rgb1 = f(x, d1)
    s2, rgb2 = f(x, d2)
    assert s1.shape == (100,) and rgb1.shape == (100, 3)
    torch.testing.assert_close(s1, s2)
    torch.testing.assert_close(s1, f.sigma(x))
    assert (rgb1 - rgb2).abs().max() > 1e-4  # colour does depend on the view
    assert ((rgb1 > 0) & (rgb1 < 1)).all() and (s1 > 0).all()
    assert f.sigma(x.reshape(10, 10, 3)).shape == (10, 10)


@pytest.mark.parametrize("activation", ["trunc_exp", "softplus", "relu"])
def test_starts_at_the_initial_density_everywhere(activation):
    f = HashField(_small(initial_sigma=0.07, density_activation=activation))
    sigma = f.sigma(torch.rand(1000, 3) * 3.0 - 1.5)
    torch.testing.assert_close(sigma, torch.full_like(sigma, 0.07), rtol=1e-5, atol=0)


def test_trunc_exp_clamps_its_gradient():
    s = torch.tensor([0.0, 2.0, 40.0], dtype=torch.float64, requires_grad=True)
    trunc_exp(s).sum().backward()
    torch.testing.assert_close(s.grad, torch.exp(torch.tensor([0.0, 2.0, 15.0], dtype=torch.float64)))


def test_spherical_harmonics_are_orthonormal():
    # Monte Carlo: the 16 real SH of degree <= 3 are orthonormal on the sphere (4 pi mean)
    gen = torch.Generator().manual_seed(torch.seed() % 2 ** 31)
    d = torch.nn.functional.normalize(torch.randn(400_000, 3, dtype=torch.float64, generator=gen), dim=-1)
    y = spherical_harmonics(d)
    gram = 4 * torch.pi * (y.T @ y) / d.shape[0]
    torch.testing.assert_close(gram, torch.eye(16, dtype=torch.float64), atol=0.03, rtol=0)


def test_density_gradient_matches_finite_differences():
    f = HashField(_small()).double()
    torch.nn.init.normal_(f.table, std=0.3)
    x = (torch.rand(40, 3, dtype=torch.float64) * 2.8 - 1.4).requires_grad_(True)
    (g,) = torch.autograd.grad(f.sigma(x).sum(), x)
    h = 1e-6
    for a in range(3):
        e = torch.zeros(3, dtype=torch.float64)
        e[a] = h
        fd = (f.sigma(x.detach() + e) - f.sigma(x.detach() - e)) / (2 * h)
        # away from cell faces the encoding is smooth; a few samples may straddle a face
        close = (fd - g[:, a]).abs() <= 1e-5 * (1 + fd.abs())
        assert close.float().mean() > 0.9


def test_checkpoint_config_round_trip():
    f = HashField(_small(box=[[-1.0, -2.0, -3.0], [1.0, 2.0, 3.0]]))
    torch.nn.init.normal_(f.table, std=0.3)
    config = json.loads(json.dumps(f.config.to_dict()))  # what a checkpoint keeps
    assert field_kind(config) == "hash"
    g = build_field(config)
    g.load_state_dict(f.state_dict())
    x, d = torch.rand(50, 3), torch.nn.functional.normalize(torch.randn(50, 3), dim=-1)
    for a, b in zip(f(x, d), g(x, d)):
        torch.testing.assert_close(a, b)
    assert field_kind({"width": 64}) == "mlp"  # a checkpoint from before the kinds
    with pytest.raises(KeyError):
        build_field({"kind": "voxels"})


@pytest.mark.slow
def test_short_hash_training_lowers_the_loss_and_round_trips(tmp_path, settings):
    from picawarp.cli import train
    from picawarp.data import scenes
    from picawarp.train.checkpoint import load_field
    data = tmp_path / "data"
    scenes.builtin_dataset(data, res=24, n_train=16, n_val=1, n_test=2, progress=False)
    out = tmp_path / "run"
    train.main(["--data", str(data), "--out", str(out), "--iters", "150", "--stage2", "off",
                "--field", "hash", "--turntable-frames", "0",
                *settings(hash_log2_table=12, hash_levels=8, hash_max_res=128, warmup=10)])
    m = json.loads((out / "metrics.json").read_text())
    assert m["config"]["field"] == "hash" and m["config"]["density_activation"] == "softplus"
    rows = [line.split(",") for line in (out / "log.csv").read_text().splitlines()]
    loss = [float(r[rows[0].index("loss")]) for r in rows[1:]]
    assert loss[-1] < 0.7 * loss[0]
    assert m["test_psnr"] > 12.0  # the blank (white) field: 8.0-8.3 dB on these views
    trained = load_field(out / "checkpoint.pt")
    assert isinstance(trained.field, HashField) and trained.field.levels.resolutions[-1] == 128


@pytest.mark.parametrize("values, message", [
    ({"field": "mlp", "density_activation": "trunc_exp"}, "trunc_exp is the hash field's"),
    ({"field": "hash", "stage2": "original", "grad_mode": "autograd"}, "needs --field mlp"),
])
def test_settings_the_hash_field_cannot_take_are_refused(values, message):
    from picawarp.checks import UserError
    from picawarp.train.config import TrainConfig
    from picawarp.train.run import check_config
    with pytest.raises(UserError, match=message):
        check_config(TrainConfig(**values))
