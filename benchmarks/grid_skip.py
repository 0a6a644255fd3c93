"""The cubeness grid pass over all G^3 cells against only the cells near occupied space.

    python benchmarks/grid_skip.py --checkpoint RUN/checkpoint.pt --grid 32 64 128

``RUN`` is a stage-1 run of the occupancy sampler (its checkpoint holds the occupancy grid).
For each G, one forward + backward of L_n (``pica.cubeness_loss_backward``, the trainer's
stage-2 call) with ``occupancy=None`` (all cells, PicaNeRF) and with the run's occupancy grid
(``--grid-cells occupied``): seconds (median of ``--repeats``), cells evaluated, L_n, and how
far the parameter gradients of the two differ (relative to the largest entry). Prints a table
and writes JSON.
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

from picawarp.nerf.occupancy import OccupancyConfig, OccupancyGrid  # noqa: E402
from picawarp.stylize import pica  # noqa: E402
from picawarp.train.checkpoint import field_from_state, load_checkpoint  # noqa: E402
from picawarp.warp_ops import bridge


def occupancy_of(state: dict, box, device) -> OccupancyGrid:
    occupied = state["occupancy"]["occupied"]
    res = round(occupied.numel() ** (1 / 3))
    grid = OccupancyGrid(box, OccupancyConfig(resolution=res), 1.0, device)
    grid.load_state_dict(state["occupancy"])
    return grid


def one_pass(field, cfg, occupancy, device):
    field.zero_grad(set_to_none=True)
    if device.type == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    loss = float(pica.cubeness_loss_backward(field, cfg, step=1, weight=1.0, occupancy=occupancy))
    if device.type == "cuda":
        torch.cuda.synchronize()
    seconds = time.perf_counter() - t0
    grads = torch.cat([q.grad.flatten() for q in field.parameters() if q.grad is not None])
    return seconds, loss, grads


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--checkpoint", required=True, type=Path, help="a stage-1 occupancy-sampler checkpoint")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--grid", type=int, nargs="+", default=[32, 64])
    p.add_argument("--mode", default="fd", choices=list(pica.MODES))
    p.add_argument("--chunk", type=int, default=8192)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default="benchmarks/results/grid_skip.json")
    args = p.parse_args(argv)
    bridge.init_warp()
    device = torch.device(args.device)
    state = load_checkpoint(args.checkpoint)
    if state.get("occupancy") is None:
        p.error(f"{args.checkpoint} has no occupancy grid (train it with --sampler occupancy)")
    trained = field_from_state(state, device, source=args.checkpoint)
    field = trained.field.float()
    for q in field.parameters():
        q.requires_grad_(True)
    occupancy = occupancy_of(state, trained.box, device)
    width = 2.0 * max(abs(v) for corner in trained.box for v in corner)
    print(f"{args.checkpoint}: occupancy grid {occupancy.res[0]}^3, {occupancy.occupied_fraction():.1%} "
          f"occupied; {args.mode}, chunk {args.chunk}, {device}")
    print(f"{'G':>5s} {'all s':>8s} {'occupied s':>10s} {'speedup':>8s} {'cells':>12s} "
          f"{'L_n all':>9s} {'L_n occ':>9s} {'grad diff':>9s}")
    rows = []
    for G in args.grid:
        cfg = pica.CubenessConfig(grid=G, width=width, mode=args.mode, chunk=args.chunk)
        runs = {name: [one_pass(field, cfg, occ, device) for _ in range(args.repeats)]
                for name, occ in (("all", None), ("occupied", occupancy))}
        seconds = {k: statistics.median(r[0] for r in v) for k, v in runs.items()}
        loss = {k: v[-1][1] for k, v in runs.items()}
        g_all, g_occ = runs["all"][-1][2], runs["occupied"][-1][2]
        diff = float((g_all - g_occ).abs().max() / g_all.abs().max().clamp(min=1e-30))
        near = sum(int(pica.cells_near_occupied(cfg, occupancy, s, min(1 << 20, cfg.cells - s)).sum())
                   for s in range(0, cfg.cells, 1 << 20))
        row = {"grid": G, "seconds_all": seconds["all"], "seconds_occupied": seconds["occupied"],
               "speedup": seconds["all"] / seconds["occupied"], "cells": cfg.cells, "cells_evaluated": near,
               "loss_all": loss["all"], "loss_occupied": loss["occupied"], "grad_max_rel_diff": diff}
        rows.append(row)
        print(f"{G:5d} {seconds['all']:8.2f} {seconds['occupied']:10.2f} {row['speedup']:7.2f}x "
              f"{near / cfg.cells:11.1%} {loss['all']:9.4f} {loss['occupied']:9.4f} {diff:9.1e}", flush=True)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    out.write_text(json.dumps({"device": name, "checkpoint": str(args.checkpoint), "mode": args.mode,
                               "chunk": args.chunk, "occupied_fraction": occupancy.occupied_fraction(),
                               "results": rows}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
