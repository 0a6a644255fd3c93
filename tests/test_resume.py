"""--resume is exact on the CPU: a run stopped after a checkpoint (an exception right after it is
written, or a real kill -9 of the process) and resumed ends with every parameter, buffer and
optimizer, occupancy-grid, planner and generator state equal, bit for bit, to those of the same
run left uninterrupted. (Exactness is of runs bounded by steps: --max-seconds makes the learning
rate and the end depend on the clock.)"""

import csv
import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from picawarp.cli import train
from picawarp.data import scenes
from picawarp.train.trainer import Trainer

pytestmark = pytest.mark.slow  # trains fields and runs the train command

ITERS, CKPT_EVERY = 60, 20


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A dataset of 16 px views and the options of a short stage-1 run on it."""
    root = tmp_path_factory.mktemp("resume")
    scenes.builtin_dataset(root / "data", res=16, n_train=8, n_val=1, n_test=1, progress=False)
    (root / "settings.json").write_text(json.dumps({"rays": 256, "warmup": 5, "ckpt_every": CKPT_EVERY}))
    args = ["--data", str(root / "data"), "--field", "mlp", "--width", "32", "--depth", "2", "--device", "cpu",
            "--turntable-frames", "0", "--test-views", "1", "--stage2", "off",
            "--config", str(root / "settings.json")]
    return root, args


@pytest.fixture(scope="module")
def uninterrupted(tiny):
    root, args = tiny
    train.main([*args, "--iters", str(ITERS), "--out", str(root / "whole")])
    return torch.load(root / "whole" / "checkpoint.pt", weights_only=True)


def assert_identical(a, b, where="checkpoint"):
    """Equal nested dicts / lists of tensors and plain values; tensors by torch.equal."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b), where
    elif isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), where
        for k in a:
            assert_identical(a[k], b[k], f"{where}[{k!r}]")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_identical(x, y, f"{where}[{i}]")
    else:
        assert a == b, (where, a, b)


TRAINED_STATE = ("step", "field", "optimizer", "generator", "occupancy", "planner", "rng", "stage",
                 "stage_start", "samples_seen", "rays_seen")


def assert_same_run(whole: dict, resumed: dict) -> None:
    assert resumed["step"] == whole["step"] == ITERS
    for key in TRAINED_STATE:
        assert_identical(whole[key], resumed[key], key)
    # every weight and bias of the field was compared above (the hash field: table + 5 layers)
    assert len(whole["field"]) >= 11


class Stopped(Exception):
    pass


@pytest.mark.parametrize("stop_at", [20, 40])
def test_a_run_stopped_after_a_checkpoint_resumes_bit_exactly(tiny, uninterrupted, stop_at, monkeypatch):
    """stop_at 40: the planner holds counts it has not read yet (it adapts every 16 batches),
    and the occupancy grid is between updates."""
    root, args = tiny
    out = root / f"stopped_{stop_at}"
    save = Trainer.save

    def save_then_stop(self, path):
        save(self, path)
        if self.step == stop_at:
            raise Stopped

    monkeypatch.setattr(Trainer, "save", save_then_stop)
    with pytest.raises(Stopped):
        train.main([*args, "--iters", str(ITERS), "--out", str(out)])
    monkeypatch.setattr(Trainer, "save", save)
    assert torch.load(out / "checkpoint.pt", weights_only=True)["step"] == stop_at
    train.main(["--out", str(out), "--resume"])
    assert_same_run(uninterrupted, torch.load(out / "checkpoint.pt", weights_only=True))
    steps = [int(r["step"]) for r in csv.DictReader(open(out / "log.csv"))]
    assert steps == list(range(20, ITERS + 1, 20))  # each window logged once (a window ends at each checkpoint)


def test_a_run_killed_by_sigkill_resumes_bit_exactly(tiny, uninterrupted):
    """A real kill -9 of the train command as soon as its first checkpoint is on disk (the run
    is then between steps 20 and 60: more checkpoints may follow before the signal lands, and
    any of them must resume to the same end)."""
    root, args = tiny
    out = root / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "picawarp.train", *args, "--iters", str(ITERS),
                             "--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    deadline = time.monotonic() + 120
    while not (out / "checkpoint.pt").exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.002)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read()
    killed_at = torch.load(out / "checkpoint.pt", weights_only=True)["step"]
    assert killed_at < ITERS and not (out / "metrics.json").exists()
    with open(out / "log.csv", "a") as f:  # a row past the checkpoint, and one cut short by the kill
        f.write(f"1,{killed_at + 10},0.5,0.1,10,0.001,1,1,0.9,\n1,55,0.9,0.0")
    print(f"killed after the checkpoint of step {killed_at}")
    train.main(["--out", str(out), "--resume"])
    assert_same_run(uninterrupted, torch.load(out / "checkpoint.pt", weights_only=True))
    steps = [int(r["step"]) for r in csv.DictReader(open(out / "log.csv"))]
    assert steps == list(range(20, ITERS + 1, 20))  # each window logged once, whole rows only


def test_a_run_resumed_after_a_fresh_start_counts_it(tiny, monkeypatch):
    """Stage 1 starts again (a fresh seed) when the field becomes empty, at most twice: a run
    resumed from a checkpoint the second initialization wrote still counts the first start, so
    it makes the same second start, and ends as the uninterrupted run does."""
    from picawarp.train.trainer import EmptyField

    root, args = tiny
    empty_at = {(0, 20), (1, 40)}  # (seed, step) at which the field is declared empty

    def check(self):
        self._opacity_sum = self._opacity_steps = 0
        if (self.cfg.seed, self.step) in empty_at:
            raise EmptyField(f"the field became empty by step {self.step}")

    monkeypatch.setattr(Trainer, "check_not_empty", check)
    train.main([*args, "--iters", str(ITERS), "--out", str(root / "restarted")])
    save = Trainer.save

    def save_then_stop(self, path):
        save(self, path)
        if self.cfg.seed == 1 and self.step == 20:
            raise Stopped

    monkeypatch.setattr(Trainer, "save", save_then_stop)
    out = root / "restarted_stopped"
    with pytest.raises(Stopped):
        train.main([*args, "--iters", str(ITERS), "--out", str(out)])
    monkeypatch.setattr(Trainer, "save", save)
    train.main(["--out", str(out), "--resume"])
    whole = json.loads((root / "restarted" / "metrics.json").read_text())
    resumed = json.loads((out / "metrics.json").read_text())
    assert [r["step"] for r in whole["stages"]["restarts"]] == [20, 40]
    assert resumed["stages"]["restarts"] == whole["stages"]["restarts"]
    assert resumed["config"]["seed"] == whole["config"]["seed"] == 2
    assert_same_run(torch.load(root / "restarted" / "checkpoint.pt", weights_only=True),
                    torch.load(out / "checkpoint.pt", weights_only=True))
