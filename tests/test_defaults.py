"""The defaults that depend on the device or the data: resolved once (train.defaults.resolve),
read by the trainer as plain values, and recorded by the run."""

import json

import pytest
import torch

from picawarp.train.config import TrainConfig
from picawarp.train.defaults import resolve
from picawarp.train.sampling import make_grid, make_planner, make_sampler

CPU, CUDA = torch.device("cpu"), torch.device("cuda")

# (option, given, device, image size, resolved value)
TABLE = [
    ("device", "auto", CPU, 64, "cpu"),
    ("device", "auto", CUDA, 64, "cuda"),
    ("precision", "fp32", CUDA, 64, "fp32"),
    ("lr", 0.0, CPU, 64, 6e-3),  # the mlp field's, occupancy sampler
    ("lr", 3e-3, CPU, 64, 3e-3),
    ("march_steps", 0, CPU, 64, 128),  # the image size within 128..1024
    ("march_steps", 0, CPU, 400, 400),
    ("march_steps", 0, CUDA, 4000, 1024),
    ("march_steps", 77, CPU, 400, 77),
    ("occ_res", 0, CPU, 64, 48),
    ("occ_res", 0, CUDA, 64, 128),
    ("occ_res", 32, CUDA, 64, 32),
    ("occ_update_every", 0, CPU, 64, 16),
    ("occ_update_every", 5, CPU, 64, 5),
    ("occ_warmup", None, CPU, 64, 256),
    ("occ_warmup", 0, CPU, 64, 0),  # 0 is a value, not "the default"
    ("batch_samples", 0, CPU, 64, 8192),
    ("batch_samples", 0, CUDA, 64, 1 << 18),
    ("early_stop", None, CPU, 64, 1e-4),
    ("early_stop", None, CUDA, 64, 1e-2),
    ("early_stop", 0.0, CUDA, 64, 0.0),  # 0: never, not the default
    ("early_stop_prefix", None, CPU, 64, 0.0),
    ("early_stop_prefix", None, CUDA, 64, 2.0),
    ("early_stop_prefix", 0.0, CUDA, 64, 0.0),
    ("early_stop_from", None, CPU, 64, "grid"),
    ("early_stop_from", None, CUDA, 64, "field"),
    ("early_stop_from", "field", CPU, 64, "field"),
    ("field", "auto", CPU, 64, "mlp"),
    ("field", "auto", CUDA, 64, "mlp"),
    ("field", "hash", CUDA, 64, "hash"),
    ("hash_log2_table", 0, CPU, 64, 15),
    ("hash_max_res", 0, CPU, 64, 256),  # 4 cells a pixel, within 128..2048
    ("hash_max_res", 0, CPU, 16, 128),
    ("hash_max_res", 0, CUDA, 800, 2048),
    ("hash_max_res", 300, CPU, 64, 300),
    ("hash_log2_table", 0, CUDA, 64, 19),
    ("hash_log2_table", 12, CUDA, 64, 12),
    ("density_activation", "auto", CPU, 64, "relu"),
    ("density_activation", "softplus", CPU, 64, "softplus"),
    ("train_background", "auto", CPU, 64, "fixed"),
    ("iters", 0, CPU, 64, 2400),  # the mlp field's
    ("iters", 0, CUDA, 64, 2400),
    ("iters", 100, CPU, 64, 100),
    ("train_background", "random", CPU, 64, "random"),
]


@pytest.mark.parametrize("name, given, device, size, expected", TABLE)
def test_resolved_defaults(name, given, device, size, expected):
    cfg = resolve(TrainConfig(**{name: given}), device, size)
    assert getattr(cfg, name) == expected
    assert resolve(cfg, device, size) == cfg  # resolving again changes nothing


def test_each_field_has_its_own_defaults():
    mlp = resolve(TrainConfig(field="mlp"), CPU, 64)
    assert (mlp.lr, mlp.density_activation, mlp.train_background) == (6e-3, "relu", "fixed")
    assert resolve(TrainConfig(field="mlp", sampler="stratified"), CPU, 64).lr == 2e-3
    hash_ = resolve(TrainConfig(field="hash"), CPU, 64)
    assert (hash_.lr, hash_.density_activation, hash_.train_background) == (1e-2, "softplus", "random")
    assert (mlp.iters, hash_.iters) == (2400, 4800)


def test_auto_picks_the_hash_field_for_its_own_options():
    """trunc_exp is the hash field's: auto then means it, with its own step count."""
    for device in (CPU, CUDA):
        cfg = resolve(TrainConfig(density_activation="trunc_exp"), device, 64)
        assert (cfg.field, cfg.iters, cfg.lr) == ("hash", 4800, 1e-2)


def test_the_trainers_parts_read_the_resolved_values():
    box = ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))
    cfg = resolve(TrainConfig(occ_update_every=5, occ_warmup=0, early_stop_prefix=3.0), CPU, 64)
    grid = make_grid(cfg, box, CPU)
    assert grid.config.update_every == 5 and grid.config.warmup_steps == 0
    assert grid.config.resolution == 48 and grid.step_size == pytest.approx(2 * 3 ** 0.5 / 128)
    sampler = make_sampler(cfg, None, grid)
    assert sampler.stop_by == "grid" and sampler.min_transmittance == 1e-4  # the CPU's defaults
    planner = make_planner(cfg, CPU, sampler)
    assert planner.prefix_factor == 3.0 and not planner.density_pass  # the grid's stop
    assert planner.target == 8192 and planner.max_per_ray == 129
    by_field = resolve(TrainConfig(early_stop_from="field"), CPU, 64)
    assert make_planner(by_field, CPU, make_sampler(by_field, None, grid)).density_pass
    never = resolve(TrainConfig(early_stop_from="field", early_stop=0.0), CPU, 64)
    assert not make_planner(never, CPU, make_sampler(never, None, grid)).density_pass


@pytest.mark.slow
def test_a_run_records_the_values_it_used(tmp_path):
    """metrics.json and the checkpoint hold the resolved configuration, not 0 / None / auto."""
    from picawarp.cli import train
    from picawarp.data import scenes

    data = tmp_path / "data"
    scenes.builtin_dataset(data, res=16, n_train=4, n_val=1, n_test=1, progress=False)
    out = tmp_path / "run"
    train.main(["--data", str(data), "--out", str(out), "--iters", "3", "--device", "cpu",
                "--turntable-frames", "0", "--width", "32", "--stage2", "off"])
    recorded = json.loads((out / "metrics.json").read_text())["config"]
    assert recorded["device"] == "cpu" and recorded["lr"] == 6e-3 and recorded["occ_res"] == 48
    assert recorded["field"] == "mlp" and recorded["iters"] == 3
    assert recorded["march_steps"] == 128 and recorded["early_stop"] == 1e-4
    assert recorded["precision"] in ("fp32", "bf16") and recorded["early_stop_from"] == "grid"
    state = torch.load(out / "checkpoint.pt", weights_only=True)
    assert state["config"] == recorded
