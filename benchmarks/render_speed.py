"""How fast a trained run renders its test views: seconds a view, rays and samples a second,
and each view's PSNR, with the run's own sampler (its occupancy grid, or stratified bins).

    python benchmarks/render_speed.py --run RUN --views 5
    python benchmarks/render_speed.py --run RUN --data DATA --device cuda --repeats 3

RUN is a ``python -m picawarp.train`` output folder (its ``checkpoint.pt``); its test views come
from ``--data`` or else from the run's own dataset. The first render of each view warms up (Warp
kernels, allocator) and is not timed; then each view is rendered ``--repeats`` times and the
median is kept. Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's picawarp

from train_speed import sync  # noqa: E402 (beside this script)

from picawarp import checks
from picawarp.cli import common
from picawarp.geometry import metrics  # noqa: E402
from picawarp.train import config
from picawarp.train.checkpoint import load_checkpoint  # noqa: E402
from picawarp.train.checkpoint import CHECKPOINT
from picawarp.train.run import dataset_box, dataset_root, load_views  # noqa: E402
from picawarp.train.trainer import Trainer
from picawarp.warp_ops import bridge


def load_trainer(run: Path, data: str | None, device: torch.device):
    """The run's trainer (field and occupancy grid) and its test views."""
    state = load_checkpoint(run / CHECKPOINT)
    cfg = config.TrainConfig.from_dict(state["config"])
    cfg.device = device.type
    if data:
        cfg.data, cfg.mesh = data, None
    root = dataset_root(cfg, run)
    if not (Path(root) / "transforms_test.json").is_file():
        raise checks.UserError(f"no test views at {root}: give --data, a NeRF-synthetic folder")
    train_views, split = load_views(Path(root), "train", cfg, device)
    trainer = Trainer(cfg, train_views, dataset_box(cfg, split), device)
    trainer.load(state)
    test_views, _ = load_views(Path(root), "test", cfg, device)
    return trainer, test_views


def time_view(trainer: Trainer, views, i: int, repeats: int, device: torch.device) -> dict:
    trainer.render(views, i)  # warm-up
    seconds = []
    for _ in range(repeats):
        sync(device)
        t0 = time.perf_counter()
        out = trainer.render(views, i)
        sync(device)
        seconds.append(time.perf_counter() - t0)
    s = statistics.median(seconds)
    rays, samples = views.height * views.width, int(out.n_samples)
    return {"view": i, "seconds": s, "rays_per_s": rays / s, "samples_per_s": samples / s,
            "samples_per_ray": samples / rays,
            "psnr": metrics.psnr(out.color, views.images[i])}


@common.main_wrapper
def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--run", required=True, help="a picawarp.train output folder")
    p.add_argument("--data", help="test views from this NeRF-synthetic folder (default: the run's)")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--views", type=int, default=5, help="evenly spaced test views")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default="benchmarks/results/render_speed.json")
    args = p.parse_args(argv)
    if args.views < 1 or args.repeats < 1:
        raise checks.UserError("--views and --repeats must be at least 1")
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise checks.UserError("--device cuda: no CUDA device here")
    bridge.init_warp()
    trainer, views = load_trainer(Path(args.run), args.data, device)
    picked = list(range(0, len(views), max(1, len(views) // args.views)))[:args.views]
    print(f"{'view':>5s} {'s':>7s} {'rays/s':>10s} {'samples/s':>12s} {'samples/ray':>11s} {'PSNR':>7s}")
    rows = []
    for i in picked:
        row = time_view(trainer, views, i, args.repeats, device)
        rows.append(row)
        print(f"{i:5d} {row['seconds']:7.3f} {row['rays_per_s']:10,.0f} {row['samples_per_s']:12,.0f} "
              f"{row['samples_per_ray']:11.1f} {row['psnr']:7.2f}", flush=True)
    summary = {"seconds_per_view": statistics.mean(r["seconds"] for r in rows),
               "mean_psnr": statistics.mean(r["psnr"] for r in rows)}
    print(f"mean {summary['seconds_per_view']:.3f} s a view ({views.height}x{views.width}), "
          f"PSNR {summary['mean_psnr']:.2f} dB, sampler {trainer.cfg.sampler}, device {device}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"config": vars(args), "torch": torch.__version__,
                               "threads": torch.get_num_threads(), "views": rows, **summary},
                              indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
