"""What early termination's density pass costs when it sees only each ray's first K samples.

    python benchmarks/studies/early_stop_prefix.py --checkpoint RUN/checkpoint.pt --data DATA

For the field of a trained run, a fresh occupancy grid at the GPU's settings (``--occ-res``,
128^3; every cell evaluated ``--updates`` times) and rays through random pixels of the
training views that meet the scene box, marched with ``--march-steps`` steps across the box's
diagonal: per ray, the marched samples, the samples exact early termination keeps at
``--early-stop``, and for each K the density pass's samples (the first K of each ray) and the
samples a batch then holds (rays that do not stop within K keep all they marched). Work is
counted as training samples plus ``planner.DENSITY_PASS_COST`` x density-pass samples, relative
to exact early termination. Also the K that the trainer's rule picks (``planner.BatchPlanner``:
F x the kept samples of a ray that marched any, ``--prefix-factor`` F). Prints a table, writes
JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # this checkout's picawarp

from picawarp.data.nerf_synthetic import load_split  # noqa: E402
from picawarp.nerf import planner, render  # noqa: E402
from picawarp.nerf.occupancy import OccupancyConfig, OccupancyGrid  # noqa: E402
from picawarp.train.checkpoint import load_field  # noqa: E402
from picawarp.warp_ops import bridge, ops


def box_rays(split, box, n: int, generator) -> ops.Rays:
    """n rays through random pixels of random training views that meet the box."""
    parts, have = [], 0
    while have < n:
        cam = torch.randint(0, split.c2w.shape[0], (4 * n,), dtype=torch.int32, generator=generator)
        px = torch.rand(4 * n, 2, generator=generator) * torch.tensor([float(split.W), float(split.H)])
        rays = ops.camera_rays(split.c2w, split.intrinsics, cam, px, torch.tensor(box))
        parts.append((cam[rays.hit], px[rays.hit]))
        have += int(rays.hit.sum())
    cam = torch.cat([c for c, _ in parts])[:n]
    px = torch.cat([p for _, p in parts])[:n]
    return ops.camera_rays(split.c2w, split.intrinsics, cam, px, torch.tensor(box))


def kept_within(samples: ops.Samples, sigma: torch.Tensor, thr: float, k: int) -> torch.Tensor:
    """Kept samples a ray, and the density pass's, when that pass sees each ray's first k."""
    first = samples.offsets.diff().clamp(max=k)
    evaluated = ops.pack_prefixes(samples, first)
    starts = samples.offsets[:-1].long().repeat_interleave(first.long())
    within = torch.arange(starts.shape[0]) - evaluated.offsets[:-1].long().repeat_interleave(first.long())
    seen = sigma[starts + within]  # the density at each ray's first k samples
    return ops.early_stop(samples, seen, thr, evaluated=evaluated).offsets.diff(), first


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, help="a trained run's checkpoint.pt")
    p.add_argument("--data", required=True, help="the NeRF-synthetic folder whose training views give the rays")
    p.add_argument("--rays", type=int, default=8192)
    p.add_argument("--occ-res", type=int, default=128)
    p.add_argument("--march-steps", type=int, default=400)
    p.add_argument("--updates", type=int, default=3, help="grid updates over every cell")
    p.add_argument("--early-stop", type=float, default=1e-2)
    p.add_argument("--prefixes", type=int, nargs="+", default=[8, 16, 24, 32, 48, 64])
    p.add_argument("--prefix-factor", type=float, default=planner.EARLY_STOP_PREFIX)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="benchmarks/results/early_stop_prefix.json")
    args = p.parse_args(argv)
    bridge.init_warp()
    gen = torch.Generator().manual_seed(args.seed)
    trained = load_field(args.checkpoint)
    box, field = trained.box, trained.field
    step = math.dist(box[0], box[1]) / args.march_steps
    grid = OccupancyGrid(box, OccupancyConfig(resolution=args.occ_res), step, "cpu")
    with torch.no_grad():
        for _ in range(args.updates):
            grid.update(field.sigma, 0, gen)
        rays = box_rays(load_split(args.data, "train"), box, args.rays, gen)
        marched = grid.march(rays, seed=args.seed)
        sigma = field.sigma(marched.positions)
    n_marched = marched.offsets.diff()
    exact = ops.early_stop(marched, sigma, args.early_stop).offsets.diff()
    hit = int((n_marched > 0).sum())
    work_exact = float(exact.sum()) + planner.DENSITY_PASS_COST * float(n_marched.sum())
    rule = planner.density_prefix(args.prefix_factor * float(exact.sum()) / max(hit, 1))
    n = args.rays
    print(f"{n} rays meeting the box, {hit} marched a sample; a ray: {float(n_marched.sum()) / n:.2f} "
          f"marched, {float(exact.sum()) / n:.2f} kept ({float(exact.sum()) / max(hit, 1):.2f} a ray "
          f"that marched any); occupied {grid.occupied_fraction():.1%}; the rule's K: {rule}")
    print(f"{'K':>5s} {'density/ray':>11s} {'batch/ray':>9s} {'not stopped':>11s} {'work':>6s}")
    rows = []
    for k in sorted(set(args.prefixes + [rule])):
        kept, first = kept_within(marched, sigma, args.early_stop, k)
        work = float(kept.sum()) + planner.DENSITY_PASS_COST * float(first.sum())
        row = {"prefix": k, "density_per_ray": float(first.sum()) / n, "batch_per_ray": float(kept.sum()) / n,
               "rays_not_stopped": float((kept > exact).float().mean()), "work": work / work_exact,
               "rule": k == rule}
        rows.append(row)
        print(f"{k:5d} {row['density_per_ray']:11.2f} {row['batch_per_ray']:9.2f} "
              f"{row['rays_not_stopped']:11.3f} {row['work']:6.3f}" + ("  <- rule" if row["rule"] else ""))
    result = {"checkpoint": str(args.checkpoint), "data": str(args.data), "args": vars(args),
              "marched_per_ray": float(n_marched.sum()) / n, "kept_per_ray": float(exact.sum()) / n,
              "rays_with_samples": hit, "rule_prefix": rule, "rows": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
