"""End to end: the train CLI on a tiny built-in scene, and its handling of bad input."""

import json
import math
import subprocess
import sys

import pytest
import torch
from commands import run_command

from picawarp.cli import train
from picawarp.data import scenes
from picawarp.geometry.metrics import psnr_from_mse
from picawarp.train import run

pytestmark = pytest.mark.slow  # trains fields or runs the commands

TINY = ["--field", "mlp", "--width", "64", "--turntable-frames", "2", "--lr", "3e-3"]
DEFAULT_RUN_SETTINGS = {"rays": 256, "samples": 24, "warmup": 20}
TINY_SETTINGS = {**DEFAULT_RUN_SETTINGS,
                 "occ_res": 16, "batch_samples": 4096}  # a grid and batches the 24-pixel views fill


@pytest.fixture
def tiny(settings):
    """The tiny run's options: TINY and its advanced settings in a --config file."""
    return [*TINY, *settings(**TINY_SETTINGS)]


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny") / "data"
    scenes.builtin_dataset(root, res=24, n_train=24, n_val=2, n_test=3, progress=False)
    return root


def run_cli(capsys, *args):
    """The train command in this process (``commands.run_command``)."""
    return run_command(capsys, "picawarp.train", *args)


def test_short_training_raises_test_psnr_and_writes_every_output(tiny_dataset, tmp_path, tiny):
    out = tmp_path / "run"
    train.main(["--data", str(tiny_dataset), "--out", str(out), "--iters", "250", "--stage2", "off", *tiny])
    m = json.loads((out / "metrics.json").read_text())
    # the same views, rendered by the untrained field, give the baseline
    state = torch.load(out / "checkpoint.pt", weights_only=True)
    assert state["step"] == 250
    from picawarp.train import config
    from picawarp.train.run import load_views
    from picawarp.train.trainer import Trainer
    cfg = config.TrainConfig.from_dict(state["config"])
    test_views, split = load_views(tiny_dataset, "test", cfg, "cpu")
    fresh = Trainer(cfg, test_views, tuple(map(tuple, split.box.tolist())), torch.device("cpu"))
    before = sum(psnr_from_mse(((fresh.render(test_views, i).color - test_views.images[i]) ** 2).mean().item())
                 for i in range(len(test_views))) / len(test_views)
    assert m["test_psnr"] > before + 4.0, (before, m["test_psnr"])
    # one renderer for every PSNR: the checkpoint's own sampler (its occupancy grid) renders
    # the test view the run measured to the same PSNR (stratified bins give another)
    from picawarp.nerf.render import OccupancySampler
    from picawarp.train.checkpoint import load_field
    trained = load_field(out / "checkpoint.pt")
    sampler = trained.sampler()
    assert isinstance(sampler, OccupancySampler)
    again = trained.render(test_views.c2w[0], test_views.intrinsics[0], test_views.height,
                           test_views.width, sampler)
    psnr = psnr_from_mse(((again.color - test_views.images[0]) ** 2).mean().item())
    assert psnr == pytest.approx(m["test_psnr_per_view"][0], abs=1e-3)
    assert len(m["test_psnr_per_view"]) == 3 and all(math.isfinite(p) for p in m["test_psnr_per_view"])
    assert m["iterations"] == 250 and m["train_seconds"] > 0 and m["rays_per_second"] > 0
    assert m["device"] == "cpu" and m["config"]["iters"] == 250
    for name in ("compare_0.png", "turntable.gif", "test/r_0.png", "test/r_2.png", "log.csv"):
        assert (out / name).is_file(), name
    import csv

    rows = list(csv.DictReader(open(out / "log.csv")))
    assert [int(r["step"]) for r in rows] == list(range(25, 251, 25))  # every 25 steps, to the end
    assert float(rows[-1]["psnr"]) > float(rows[0]["psnr"]) and float(rows[-1]["seconds"]) > 0
    assert all(r["stage"] == "1" and 0 < float(r["lr"]) <= 3e-3 for r in rows)


def test_resume_continues_and_refuses_to_overwrite(tiny_dataset, tmp_path, settings, capsys):
    out = tmp_path / "run"
    args = ["--data", str(tiny_dataset), "--out", str(out), "--test-views", "1", "--stage2", "off", *TINY]
    train.main([*args, "--iters", "20", *settings(**TINY_SETTINGS, ckpt_every=10)])
    first = (out / "checkpoint.pt").read_bytes()
    r = run_cli(capsys, *args, "--iters", "20")
    assert r.returncode == 2 and "already holds a run" in r.stderr and "Traceback" not in r.stderr
    assert (out / "checkpoint.pt").read_bytes() == first  # nothing overwritten
    r = run_cli(capsys, "--out", str(out), "--resume", "--lr", "1e-3", "--iters", "40")
    assert r.returncode == 2 and "--lr 0.001 (the run has 0.003)" in r.stderr, r.stderr
    assert (out / "checkpoint.pt").read_bytes() == first
    train.main(["--out", str(out), "--resume", "--iters", "30", "--lr", "3e-3"])  # the same: fine
    assert torch.load(out / "checkpoint.pt", weights_only=True)["step"] == 30


@pytest.mark.parametrize("bad, values, message", [
    (["--iters", "-1"], None, "--iters"),  # 0 is the field's count
    (["--lr", "nan"], None, "--lr"),
    ([], {"rays": -5}, "rays: '-5' must be a positive integer"),
    ([], {"samples": "abc"}, "samples: 'abc' is not a integer"),
    ([], {"raise": 1}, "unknown setting 'raise'"),
    ([], {"box": [1, 2]}, "box: expected a list of 6 values"),
    ([], {"sampler": "cones"}, "sampler: 'cones' is not one of stratified, occupancy"),
    (["--data", "/nonexistent/folder"], None, "no such file or folder"),
    (["--box", "50", "50", "50", "51", "51", "51", "--res", "8"], None, "no training pixel's ray meets the scene box"),
    (["--lambda-region", "1", "0", "0", "0", "1", "1", "0.5"], None, "--lambda-region 1 0 0 0 1 1: a box is"),
    (["--pin", "0", "0", "0", "1", "1"], None, "--pin: expected 6 arguments"),
    ([], {"lambda_regions": [[0, 0, 0, 1, 1, 1]]}, "lambda_regions: expected a list of 7 values"),
    (["--lambda", "-1"], None, "--lambda"),
])
def test_bad_options_give_one_line_errors(bad, values, message, tmp_path, settings, capsys):
    r = run_cli(capsys, "--out", str(tmp_path / "run"), *bad, *(settings(**values) if values else []))
    assert r.returncode == 2
    assert message in r.stderr and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith(("error:", "python -m picawarp.train: error"))


def test_warm_cache_names_an_unknown_device(capsys):
    from picawarp.cli import warm_cache
    with pytest.raises(SystemExit) as exit_info:
        warm_cache.main(["cuda:7"])
    assert exit_info.value.code == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert "no Warp device 'cuda:7' here (have: cpu" in last


def test_missing_transforms_is_a_one_line_error_of_python_m(tmp_path):
    """Through ``python -m picawarp.train`` in a process of its own (the entry point itself)."""
    (tmp_path / "data").mkdir()
    r = subprocess.run([sys.executable, "-m", "picawarp.train", "--data", str(tmp_path / "data"),
                        "--out", str(tmp_path / "run")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "transforms_train.json" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_two_stage_run_lowers_the_cubeness_loss(tiny_dataset, tmp_path, settings):
    out = tmp_path / "run"
    train.main(["--data", str(tiny_dataset), "--out", str(out), "--iters", "120", "--stage2-iters", "40",
                "--stage2", "original", "--density-activation", "softplus", "--field", "mlp",
                "--test-views", "1", "--report", "no", *TINY,
                *settings(**TINY_SETTINGS, grid=12, pica_weight=0.05)])
    m = json.loads((out / "metrics.json").read_text())
    s1, s2 = m["stages"]["stage1"], m["stages"]["stage2"]
    assert s1["iterations"] == 120 and s2["iterations"] == 160
    assert s2["cubeness_loss"] < 0.9 * s2["cubeness_loss_start"], s2
    assert (out / "stage1.pt").is_file()
    assert torch.load(out / "stage1.pt", weights_only=True)["step"] == 120
    # --init starts a new stage-2 run from the stage-1 checkpoint
    again = tmp_path / "again"
    train.main(["--init", str(out / "stage1.pt"), "--out", str(again), "--stage2-iters", "5",
                "--stage2", "original", "--test-views", "1", "--turntable-frames", "0",
                "--report", "no", *settings(grid_cells="all", grid=8)])
    m2 = json.loads((again / "metrics.json").read_text())
    assert m2["iterations"] == 125 and m2["config"]["width"] == 64


@pytest.mark.parametrize("values, argv", [
    ({"grid": 0}, []), ({"grid_width": -1}, []), ({"pica_weight": -0.1}, []),
    ({"grad_threshold": -1}, []), ({"grid_chunk": 0}, []), ({"grad_mode": "spline"}, []),
    ({"grid_cells": "occupied"}, ["--sampler", "stratified"]),
    ({"adam_beta2": 1}, []), ({"adam_beta2": 0}, [])])
def test_bad_stage2_settings_give_one_line_errors(values, argv, tmp_path, settings, capsys):
    r = run_cli(capsys, "--out", str(tmp_path / "run"), "--stage2-iters", "5", *argv, *settings(**values))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and next(iter(values)) in r.stderr


@pytest.mark.parametrize("method", ["deform", "guided"])
def test_deformation_stage2_keeps_the_field_and_adds_a_deformation(tiny_dataset, tmp_path, method,
                                                                   settings):
    """Stage 2 by deformation (learnt, or guided by Liu & Jacobson on the extracted surface)
    freezes the stage-1 field and adds x -> x + D(x)."""
    from picawarp.stylize.deformed import DeformedField, StylizedField
    from picawarp.train.checkpoint import load_field

    out = tmp_path / "run"
    train.main(["--data", str(tiny_dataset), "--out", str(out), "--iters", "400", "--stage2-iters", "20",
                "--stage2", method, "--test-views", "1", "--report", "no", *TINY,
                *settings(**TINY_SETTINGS, stylize_res=32)])
    m = json.loads((out / "metrics.json").read_text())
    assert m["stages"]["stage2_method"] == method and "cubeness_after" in m["stages"][method]
    before = torch.load(out / "stage1.pt", weights_only=True)
    after = load_field(out / "checkpoint.pt")
    assert isinstance(after.field, StylizedField if method == "guided" else DeformedField)
    for k, v in before["field"].items():  # the stage-1 field itself is untouched
        assert torch.equal(after.field.base.state_dict()[k], v)


def test_the_default_run_stylizes_and_writes_the_report(tmp_path, settings):
    """`python -m picawarp.train` with no stage-2 option: stage 1, the guided stylization, and
    report/ with the fields' views at 256 pixels, the turntable (GIF, MP4) and the lambda strip;
    the stylized field is more cubic than stage 1."""
    import imageio.v3 as iio

    out = tmp_path / "run"
    train.main(["--out", str(out), "--res", "24", "--iters", "300", "--test-views", "2",
                "--turntable-frames", "2", *TINY,
                *settings(**DEFAULT_RUN_SETTINGS, stylize_res=48)])
    m = json.loads((out / "metrics.json").read_text())
    guided = m["stages"]["guided"]
    assert m["stages"]["stage2_method"] == "guided" and m["config"]["stage2"] == "guided"
    assert guided["cubeness_after"] < guided["cubeness_before"] - 0.05
    report = out / "report"
    for name in ("views_0.png", "turntable.gif", "turntable.mp4", "mesh_turntable.gif",
                 "lambda_strip.png", "metrics.json", "before.ply", "after.ply"):
        assert (report / name).is_file(), name
    assert iio.imread(report / "views_0.png").shape[0] == 256
    strip = iio.imread(report / "lambda_strip.png")
    assert strip.shape[1] == 5 * 256 + 4 * 2  # five panels and their gaps
    assert (report / "turntable.mp4").stat().st_size > 1000
    # the report's turntable shows both fields: the run's own is not made as well
    assert not (out / "turntable.gif").exists()
    wall = m["wall_seconds"]  # by part, in the order they ran
    assert list(wall) == ["dataset and setup", "stage 1", "stage 2", "test views", "report"]
    assert all(s > 0 for s in wall.values())
    assert wall["stage 2"] >= guided["seconds"] * 0.99  # the stylization is part of stage 2


def test_progress_is_plain_lines_when_stderr_is_not_a_terminal(tiny_dataset, tmp_path, settings,
                                                               capsys):
    """Under `> log` (here: pytest's capture; test_render pipes a process's) the bars are lines
    ending in newlines: the last says 100%."""
    r = run_cli(capsys, "--data", str(tiny_dataset), "--out", str(tmp_path / "run"), "--iters", "30",
                "--stage2", "off", "--test-views", "1", "--turntable-frames", "0", *TINY,
                *settings(**TINY_SETTINGS))
    assert r.returncode == 0, r.stderr
    lines = r.stderr.splitlines()
    assert any(line.strip().startswith("train: 30/30 it (100%)") for line in lines), r.stderr


def test_max_seconds_alone_trains_for_the_budget(tiny_dataset, tmp_path, tiny):
    """--max-seconds without --iters: the budget, not the default step count, ends the run."""
    out = tmp_path / "run"
    train.main(["--data", str(tiny_dataset), "--out", str(out), "--max-seconds", "4",
                "--test-views", "1", "--stage2", "off", *tiny])
    m = json.loads((out / "metrics.json").read_text())
    assert 4.0 <= m["train_seconds"] < 8.0
    assert 10 < m["iterations"] < m["config"]["iters"]


def test_first_step_warm_up_is_not_spent_from_the_budget(tiny_dataset, tmp_path, tiny,
                                                         monkeypatch):
    """The first step of a process compiles Warp kernels on a cold cache (an H100 took 13 s for
    the hash field's): it is timed apart, so that --max-seconds still trains for its budget."""
    import time

    from picawarp.train.trainer import Trainer

    step, calls = Trainer.train_step, []

    def slow_first_step(self):
        calls.append(self.step)
        if len(calls) == 1:
            time.sleep(3.0)  # as a cold kernel cache would
        return step(self)

    monkeypatch.setattr(Trainer, "train_step", slow_first_step)
    out = tmp_path / "run"
    train.main(["--data", str(tiny_dataset), "--out", str(out), "--max-seconds", "2",
                "--test-views", "1", "--stage2", "off", *tiny])
    m = json.loads((out / "metrics.json").read_text())
    assert 2.0 <= m["train_seconds"] < 2.9  # the budget, without the 3 s warm-up
    assert m["warmup_seconds"]["stage1"] >= 3.0
    assert m["iterations"] == len(calls) > 5


@pytest.mark.parametrize("prefix, stop_from", [(None, "field"), (2.0, "field"), (None, "grid")])
def test_occupancy_steps_read_no_tensor_value_back_to_the_host(tiny_dataset, prefix, stop_from):
    """A training step never waits for the device: no tensor's value is read by the host (on
    CUDA each read drains the queue) and no shape depends on data, grid updates included. The
    planner's adaptation (``tolist``, every 16 steps, by design) is not an aten op and not seen.
    With a prefix (CUDA's default), early termination on in every step: its density pass over
    each ray's first samples reads nothing back either; nor does marching with the grid's stop."""
    from torch.utils._python_dispatch import TorchDispatchMode

    from picawarp.train import config
    from picawarp.train.trainer import Trainer

    cpu = torch.device("cpu")
    cfg = config.TrainConfig(device="cpu", seed=0, rays=256, batch_samples=4096,
                             early_stop_prefix=prefix, early_stop_from=stop_from)
    views, split = run.load_views(tiny_dataset, "train", cfg, cpu)
    trainer = Trainer(cfg, views, run.dataset_box(cfg, split), cpu)
    assert trainer.optimizer.defaults["fused"]  # torch's single-tensor Adam reads its steps back
    if prefix:
        trainer.planner.early_stop_below = 2.0  # early termination in every step
    for _ in range(20):
        trainer.train_step()
    if prefix:
        assert trainer.planner.prefix is not None and trainer.planner.early_stop
    if stop_from == "grid":
        assert trainer.sampler.stop_by == "grid" and not trainer.planner.early_stop
        assert not trainer.planner.density_pass
    reads = {torch.ops.aten._local_scalar_dense.default, torch.ops.aten.nonzero.default,
             torch.ops.aten.masked_select.default, torch.ops.aten.unique_consecutive.default,
             torch.ops.aten._unique2.default}
    seen = []

    class Reads(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            if func in reads:
                seen.append(str(func))
            return func(*args, **(kwargs or {}))

    with Reads():
        for _ in range(20):  # steps 20-39: a grid update at step 32
            trainer.train_step()
    assert trainer.step == 40 and seen == []


