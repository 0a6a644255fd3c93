"""What ``--compile`` costs a fresh process: wall seconds after the first training steps, with
the MLP passes compiled by torch.compile or not, and the pace of steps 50-100.

    python benchmarks/compile_cost.py --data DATA --compile 0
    TORCHINDUCTOR_CACHE_DIR=/tmp/fresh python benchmarks/compile_cost.py --data DATA --compile 1

Run each setting in its own process: Inductor's caches live in the process and on disk (a
fresh ``TORCHINDUCTOR_CACHE_DIR`` gives the cold cost, a second run in it the warm one). Measured
on an H100 (2026-12-15, bunny 400x400): the first step took 0.67 s without compiling, 19.2 s
compiled with a cold cache and 7.9 s with a warm one. Needs CUDA. Prints one line, writes JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's picawarp

from picawarp.train import config  # noqa: E402
from picawarp.train.run import dataset_box, load_views  # noqa: E402
from picawarp.train.trainer import Trainer  # noqa: E402
from picawarp.warp_ops import bridge

MARKS = (1, 2, 5, 20, 50, 100)  # steps after which the wall time is read (with a sync)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="a NeRF-synthetic folder")
    p.add_argument("--compile", type=int, default=1, choices=[0, 1])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="benchmarks/results/compile_cost.json")
    args = p.parse_args(argv)
    if not torch.cuda.is_available():
        p.error("needs a CUDA device (the compiled passes are captured as CUDA graphs)")
    t_start = time.perf_counter()
    bridge.init_warp()
    device = torch.device("cuda")
    cfg = config.TrainConfig(device="cuda", seed=args.seed, compile=bool(args.compile))
    views, split = load_views(Path(args.data), "train", cfg, device)
    trainer = Trainer(cfg, views, dataset_box(cfg, split), device)
    setup = time.perf_counter() - t_start
    after, t0 = {}, time.perf_counter()
    for step in range(1, MARKS[-1] + 1):
        trainer.train_step()
        if step in MARKS:
            torch.cuda.synchronize()
            after[step] = time.perf_counter() - t0
    pace = (after[100] - after[50]) / 50 * 1e3
    print(f"compile {args.compile}: setup {setup:.1f} s; seconds after steps "
          + ", ".join(f"{k}: {v:.2f}" for k, v in after.items())
          + f"; steps 50-100 {pace:.2f} ms a step; graphs {trainer.training_field.captured()}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"device": torch.cuda.get_device_name(device), "torch": torch.__version__,
                               "compile": bool(args.compile), "setup_s": setup,
                               "seconds_after_steps": after, "ms_per_step_50_100": pace}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
