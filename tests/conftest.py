import os

import pytest
import torch

from picawarp import bridge

bridge.init_warp()
torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))


@pytest.fixture
def rng():
    """A fresh generator per test: new random inputs on every run, printed on failure."""
    seed = int.from_bytes(os.urandom(4), "little")
    print(f"torch seed {seed}")
    return torch.Generator().manual_seed(seed)
