"""What the original L_n rewards: its value on analytic densities that differ in one way each.

    python benchmarks/studies/pica_loss_landscape.py [--grid 32] [--out FILE.json]

L_n = sum over cells of |n(p_c)|_1 (W/G)^3 where |grad sigma(p_c)| > s (picawarp.pica, fd, one
jittered sample per cell), evaluated for: a sphere; the same sphere with a 10x smaller density
(vaporizing: a fixed s, and the mean s); a smaller sphere (shrinking); a cube of the sphere's
volume (the stylized answer); the sphere voxelized at the grid's own cells (staircase); a sphere
with a sharper or softer wall. Each is averaged over jitter seeds. Printed as a table, JSON out.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from picawarp.stylize import pica  # noqa: E402

W = 3.0


class Density(torch.nn.Module):
    """sigma(x) = peak * sigmoid(-sdf(x) / width) for a signed distance function sdf."""

    def __init__(self, sdf, peak=50.0, width=0.02):
        super().__init__()
        self.sdf, self.peak, self.width = sdf, peak, width

    def sigma(self, x):
        return self.peak * torch.sigmoid(-self.sdf(x) / self.width)


def sphere(r):
    return lambda x: x.norm(dim=-1) - r


def cube(half):
    def sdf(x):
        q = x.abs() - half
        return q.clamp_min(0).norm(dim=-1) + q.max(-1).values.clamp_max(0)
    return sdf


def voxelized(sdf, cell):
    """The sdf's sign on the grid's cells, as a blocky solid (distance to the cell-snapped shape)."""
    def snapped(x):
        centre = (torch.floor(x / cell) + 0.5) * cell
        inside = sdf(centre) < 0
        q = (x - centre).abs() - cell / 2
        d_box = q.clamp_min(0).norm(dim=-1) + q.max(-1).values.clamp_max(0)  # < 0 inside the cell
        return torch.where(inside, d_box.clamp_max(0) - 1e-3, d_box.clamp_min(1e-3))
    return snapped


def loss(field, grid, threshold, seeds=4):
    vals = []
    for seed in range(seeds):
        cfg = pica.CubenessConfig(grid=grid, width=W, threshold=threshold, mode="fd", seed=seed,
                                  chunk=1 << 15)
        with torch.no_grad():
            vals.append(float(pica.cubeness_loss(field, cfg, step=0)))
    return sum(vals) / len(vals)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--grid", type=int, default=32)
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    r = 0.6
    half = r * (4 * math.pi / 3) ** (1 / 3) / 2  # cube of the sphere's volume
    cell = W / args.grid
    cases = {
        "sphere r=0.6": Density(sphere(r)),
        "sphere, density / 10": Density(sphere(r), peak=5.0),
        "sphere r=0.4": Density(sphere(0.4)),
        "cube, same volume": Density(cube(half)),
        "sphere voxelized at the grid's cells": Density(voxelized(sphere(r), cell), width=0.005),
        "sphere, wall 4x sharper": Density(sphere(r), width=0.005),
        "sphere, wall 4x softer": Density(sphere(r), width=0.08),
    }
    fixed = 50.0 / (4 * 0.02) / 10  # a tenth of the reference sphere's peak |grad sigma|
    rows = []
    for name, field in cases.items():
        rows.append({"case": name, "L_n (s = mean)": loss(field, args.grid, "mean"),
                     f"L_n (s = {fixed:g})": loss(field, args.grid, fixed)})
    ref = rows[0]
    print("| case | " + " | ".join(k for k in ref if k != "case") + " |")
    print("|---|---|---|")
    for row in rows:
        print(f"| {row['case']} | " + " | ".join(f"{v:.4g}" for k, v in row.items() if k != "case") + " |")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"grid": args.grid, "width": W, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
