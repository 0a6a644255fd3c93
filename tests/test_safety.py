"""Checkpoints are data only: a crafted checkpoint whose pickle would run code is refused with a
one-line error by every command that reads one, and its code never runs."""

import os
import pickle
import subprocess
import sys

import pytest
import torch

pytestmark = pytest.mark.slow  # trains fields or runs the commands


class _RunsCode:
    """Unpickling this calls os.system (what a malicious checkpoint would do)."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.fixture
def malicious_run(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    marker = tmp_path / "code_ran"
    state = {"config": {}, "step": 1, "field": {}, "payload": _RunsCode(marker)}
    torch.save(state, run / "checkpoint.pt")
    torch.save(state, run / "stage1.pt")  # report reads the stage-1 checkpoint first
    with open(run / "checkpoint.pt", "rb") as f:  # the file really carries the call
        assert b"system" in f.read()
    return run, marker


@pytest.mark.parametrize("command", [
    ["picawarp.train", "--resume", "--out", "{run}"],
    ["picawarp.train", "--init", "{run}/checkpoint.pt", "--stage2-iters", "5", "--out", "{tmp}/s2"],
    ["picawarp.extract", "{run}"],
    ["picawarp.report", "{run}"],
])
def test_a_checkpoint_that_would_run_code_is_refused(malicious_run, command, tmp_path):
    run, marker = malicious_run
    args = [a.format(run=run, tmp=tmp_path) for a in command]
    r = subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, timeout=120)
    assert not marker.exists(), "the checkpoint's code ran"
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    lines = [line for line in r.stderr.strip().splitlines() if line.strip()]
    assert len(lines) == 1 and "refused" in lines[0], r.stderr


def test_the_same_pickle_does_run_code_without_the_safe_loader(malicious_run):
    """The fixture is a real attack: an unsafe load runs its code (so the test above can fail)."""
    run, marker = malicious_run
    with open(run / "checkpoint.pt", "rb"):
        torch.load(run / "checkpoint.pt", weights_only=False)
    assert marker.exists()
    with pytest.raises(pickle.UnpicklingError):
        torch.load(run / "checkpoint.pt", weights_only=True)
