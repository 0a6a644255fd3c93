"""Steps to a test PSNR in a chosen training regime, on any device: how much a change to the
sampler or the schedule costs or saves in *steps*, apart from what a step costs.

    python benchmarks/steps_to_psnr.py --data DATA                     # the GPU's regime, on the CPU
    python benchmarks/steps_to_psnr.py --data DATA --march-steps 256

The defaults are the trainer's CUDA defaults (2^18 samples a batch, a 128^3 grid, lr 6e-3, bf16)
with the schedule of a 15 s budget at the GPU's ~9.5 ms a step (``--iters 1580``), so a CPU run
counts the steps a GPU run would take: on the bunny at 400x400 it reached 30 dB after about 480
steps where an H100 took 400 and 469 (seeds 0 and 1, 2026-12-15; docs/benchmarks.md). A CPU step in this
regime takes 2-4 s, so a run to 30 dB takes about half an hour.

Every ``--every`` steps it renders a fixed random set of ``--pixels`` test pixels (drawn once from
5 test views) and reports their PSNR, the rays of the batch and the planner's buffers. Stops at
``--psnr`` or ``--max-steps``. Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's picawarp

from picawarp.geometry import metrics
from picawarp.nerf import render  # noqa: E402
from picawarp.nerf.planner import EARLY_STOP_PREFIX  # noqa: E402
from picawarp.train import config
from picawarp.train.run import dataset_box, load_views  # noqa: E402
from picawarp.train.trainer import Trainer  # noqa: E402
from picawarp.warp_ops import bridge, ops


def test_pixels(test, n_pixels: int, seed: int = 123, n_views: int = 5):
    """``n_pixels`` random pixels of ``n_views`` evenly spaced test views: their cameras, pixel
    centres and colours."""
    g = torch.Generator().manual_seed(seed)
    views = torch.arange(0, len(test), max(1, len(test) // n_views))[:n_views]
    h, w = test.height, test.width
    flat = torch.randint(0, len(views) * h * w, (n_pixels,), generator=g).to(test.images.device)
    cam = views.to(flat.device)[flat // (h * w)]
    row, col = (flat % (h * w)) // w, flat % w
    pixels = torch.stack([col.float(), row.float()], -1) + 0.5
    return cam.to(torch.int32), pixels, test.images[cam, row, col]


@torch.no_grad()
def pixel_psnr(trainer: Trainer, test, cam, pixels, target, chunk: int = 4096) -> float:
    """PSNR of the field at those pixels, rendered ``chunk`` rays at a time as render_image does."""
    colors = []
    for s in range(0, pixels.shape[0], chunk):
        rays = ops.camera_rays(test.c2w, test.intrinsics, cam[s:s + chunk], pixels[s:s + chunk],
                               trainer.box)
        colors.append(render.render_rays(trainer.field, rays, trainer.render_sampler,
                                         trainer.background, jitter=False).color)
    return metrics.psnr(torch.cat(colors), target)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--data", required=True, help="a NeRF-synthetic folder (e.g. make_dataset at 400x400)")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--batch-samples", type=int, default=1 << 18)
    p.add_argument("--occ-res", type=int, default=128)
    p.add_argument("--lr", type=float, default=6e-3)
    p.add_argument("--iters", type=int, default=1580, help="schedule length in steps")
    p.add_argument("--march-steps", type=int, default=0, help="0: the trainer's default")
    p.add_argument("--early-stop", type=float, default=1e-2, help="the trainer's CUDA default")
    config.add_option(p, "early_stop_prefix", default=EARLY_STOP_PREFIX,
                      help="the trainer's --early-stop-prefix F, by default its CUDA value (on any "
                           "device, as this benchmark runs the GPU's regime)")
    config.add_option(p, "early_stop_from", default="field",
                      help="the trainer's --early-stop-from, by default its CUDA value (field)")
    p.add_argument("--precision", default="bf16", choices=["auto", "fp32", "bf16"])
    p.add_argument("--psnr", type=float, default=30.0)
    p.add_argument("--max-steps", type=int, default=700)
    p.add_argument("--every", type=int, default=50)
    p.add_argument("--pixels", type=int, default=16384)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="benchmarks/results/steps_to_psnr.json")
    args = p.parse_args(argv)
    bridge.init_warp()
    device = torch.device(args.device)
    cfg = config.TrainConfig(sampler="occupancy", batch_samples=args.batch_samples,
                             occ_res=args.occ_res, lr=args.lr, iters=args.iters,
                             march_steps=args.march_steps, early_stop=args.early_stop,
                             early_stop_prefix=args.early_stop_prefix, precision=args.precision,
                             early_stop_from=args.early_stop_from,
                             device=device.type, seed=args.seed)
    train, split = load_views(Path(args.data), "train", cfg, device)
    test, _ = load_views(Path(args.data), "test", cfg, device)
    trainer = Trainer(cfg, train, dataset_box(cfg, split), device)
    cam, pixels, target = test_pixels(test, args.pixels)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rows, reached, t0 = [], None, time.perf_counter()
    print(f"{'step':>6s} {'PSNR':>7s} {'rays':>7s} {'marched buffer':>14s} {'density buffer':>14s} "
          f"{'prefix':>6s} {'early stop':>10s} {'s':>7s}")
    while trainer.step < args.max_steps and reached is None:
        trainer.train_step()
        if trainer.step % args.every == 0:
            planner = trainer.planner
            row = {"step": trainer.step, "psnr": round(pixel_psnr(trainer, test, cam, pixels, target), 3),
                   "rays": planner.n_rays, "marched_buffer": planner.marched,
                   "density_pass_buffer": planner.density_buffer or planner.marched, "prefix": planner.prefix,
                   "early_stop": planner.early_stop, "seconds": round(time.perf_counter() - t0, 1)}
            rows.append(row)
            print(f"{row['step']:6d} {row['psnr']:7.2f} {row['rays']:7d} {row['marched_buffer']:14d} "
                  f"{row['density_pass_buffer']:14d} {str(row['prefix']):>6s} "
                  f"{str(row['early_stop']):>10s} {row['seconds']:7.1f}", flush=True)
            if row["psnr"] >= args.psnr:
                reached = trainer.step
            out.write_text(json.dumps({"config": vars(args), "steps_to_psnr": reached,
                                       "curve": rows}, indent=1))
    print(f"{args.psnr} dB after {reached} steps" if reached else f"{args.psnr} dB not reached")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
