import json
import os

import pytest
import torch

from picawarp.warp_ops import bridge

bridge.init_warp()
# One torch thread per test process: the suite runs as `pytest -n 2` on 2 cores, and two
# processes of two spinning OpenMP threads each made small torch ops ~100x slower there. The
# commands a test starts in a process of its own inherit it (OMP_NUM_THREADS).
torch.set_num_threads(1)
os.environ.setdefault("OMP_NUM_THREADS", "1")


def pytest_collection_modifyitems(config, items):
    """Tests marked ``cuda`` run where torch and Warp both see a CUDA device (``pytest -m cuda
    tests`` runs those alone), and are skipped elsewhere."""
    if bridge.cuda_available():
        return
    skip = pytest.mark.skip(reason="needs a CUDA device that torch and Warp both see")
    for item in items:
        if item.get_closest_marker("cuda") is not None:
            item.add_marker(skip)


@pytest.fixture
def settings(tmp_path):
    """settings(**values) -> ["--config", FILE]: advanced training settings as the train
    command takes them, in a JSON file of the test's own folder."""
    count = iter(range(1000))

    def write(**values):
        path = tmp_path / f"settings_{next(count)}.json"
        path.write_text(json.dumps(values))
        return ["--config", str(path)]

    return write


@pytest.fixture
def rng():
    """A fresh generator per test: new random inputs on every run, printed on failure;
    PICAWARP_TEST_SEED=N replays a failure with the seed it printed."""
    seed = int(os.environ.get("PICAWARP_TEST_SEED") or int.from_bytes(os.urandom(4), "little"))
    print(f"torch seed {seed}")
    return torch.Generator().manual_seed(seed)
