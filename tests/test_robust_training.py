"""Training never settles into the empty field: on Blender-rendered NeRF-synthetic data (no
picawarp_box, the conventional [-1.5, 1.5]^3 box, RGBA on a transparent film), in the
occupancy grid, and when the field does become empty anyway (detected, started again)."""

import json
import math
from pathlib import Path

import pytest
import torch

from picawarp.cli import train
from picawarp.data import nerf_synthetic
from picawarp.geometry.metrics import psnr_from_mse
from picawarp.nerf.occupancy import OccupancyConfig, OccupancyGrid
from picawarp.train import config
from picawarp.train.run import load_views
from picawarp.train.trainer import EMPTY_OPACITY, EmptyField, Trainer

pytestmark = pytest.mark.slow  # trains fields or runs the commands

BLENDER = Path(__file__).parent / "data"


def all_background_psnr(split: nerf_synthetic.Split) -> float:
    """PSNR of the empty field's renders: the background colour at every pixel."""
    bg = torch.tensor(split.background)
    return sum(psnr_from_mse(((im - bg) ** 2).mean().item()) for im in split.images) / len(split)


@pytest.mark.parametrize("scene", ["blender_suzanne_32", "blender_cubes_32"])
def test_default_run_on_blender_data_learns_the_object(scene, tmp_path):
    """Every default but the step count: the run ends far above the empty field's PSNR, with
    an occupancy grid that holds the object and not the whole box. With the former start (a
    density of 0.5 everywhere: rays across the box 90% opaque) the field was empty by step 10."""
    root = BLENDER / scene
    meta = json.loads((root / "transforms_train.json").read_text())
    assert nerf_synthetic.BOX_KEY not in meta  # the user's kind of dataset
    out = tmp_path / "run"
    train.main(["--data", str(root), "--out", str(out), "--iters", "300", "--device", "cpu",
                "--turntable-frames", "0", "--stage2", "off"])
    m = json.loads((out / "metrics.json").read_text())
    blank = all_background_psnr(nerf_synthetic.load_split(root, "test"))
    assert m["test_psnr"] > blank + 6.0, (blank, m["test_psnr"])
    assert "restarts" not in m["stages"]
    state = torch.load(out / "checkpoint.pt", weights_only=True)
    occupied = state["occupancy"]["occupied"].float().mean().item()
    assert 0.0 < occupied < 0.5, occupied


def test_an_empty_grid_marches_everywhere():
    """A grid whose every cell has no density would give rays no samples, and the field no
    gradient to learn from: it marks every cell occupied instead."""
    grid = OccupancyGrid(((-1, -1, -1), (1, 1, 1)), OccupancyConfig(resolution=8), 0.05, "cpu")
    grid.update(lambda x: torch.zeros(x.shape[0]), step=0)
    assert grid.occupied.all()
    grid.update(lambda x: (x.norm(dim=-1) < 0.5).float() * 10.0, step=16)
    assert 0 < grid.occupied.float().mean() < 0.5  # a real shape is kept as it is


@pytest.fixture(scope="module")
def suzanne_views():
    cfg = config.TrainConfig(device="cpu", iters=60)
    views, split = load_views(BLENDER / "blender_suzanne_32", "train", cfg, "cpu")
    return cfg, views, tuple(map(tuple, split.box.tolist()))


def test_foreground_pixels_are_those_with_alpha(suzanne_views):
    cfg, views, box = suzanne_views
    trainer = Trainer(cfg, views, box, torch.device("cpu"))
    fg = trainer.foreground_pixels
    alpha = views.alpha.reshape(-1)
    assert fg is not None and (alpha[fg] > 0).all()
    assert fg.shape[0] == int(((alpha > 0) & torch.isin(torch.arange(alpha.shape[0]), trainer.hit_pixels)).sum())


def make_empty(field) -> None:
    """No density anywhere and no gradient back: the raw density's bias at -1e3 (either kind)."""
    with torch.no_grad():
        if hasattr(field, "sigma_head"):  # the MLP field
            field.sigma_head.bias.fill_(-1e3)
        else:  # the hash field: the density MLP's first output
            field.density_mlp[-1].bias[0] = -1e3


def test_a_field_that_becomes_empty_is_detected(suzanne_views):
    cfg, views, box = suzanne_views
    trainer = Trainer(cfg, views, box, torch.device("cpu"))
    make_empty(trainer.field)
    for _ in range(3):
        trainer.train_step()
    with pytest.raises(EmptyField, match="empty"):
        trainer.check_not_empty()
    fresh = Trainer(cfg, views, box, torch.device("cpu"))
    for _ in range(3):
        fresh.train_step()
    assert fresh.mean_opacity() > 100 * EMPTY_OPACITY  # the normal start is far from it


def test_the_run_starts_again_when_the_field_becomes_empty(tmp_path, monkeypatch):
    """The first initialization is made empty; the run detects it, starts stage 1 again at half
    the learning rate, records why, and trains."""
    made = []
    original = Trainer.__init__

    def init(self, *args, **kwargs):
        original(self, *args, **kwargs)
        if not made:
            make_empty(self.field)
        made.append(self.cfg.lr)

    monkeypatch.setattr(Trainer, "__init__", init)
    out = tmp_path / "run"
    train.main(["--data", str(BLENDER / "blender_suzanne_32"), "--out", str(out), "--iters", "80",
                "--device", "cpu", "--turntable-frames", "0", "--test-views", "2", "--stage2", "off"])
    m = json.loads((out / "metrics.json").read_text())
    assert len(made) == 2 and math.isclose(made[1], made[0] / 2)
    (restart,) = m["stages"]["restarts"]
    assert restart["step"] == 25 and "empty" in restart["reason"]
    assert math.isclose(m["config"]["lr"], made[1]) and m["config"]["seed"] == 1
    assert m["iterations"] == 80
