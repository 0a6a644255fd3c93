"""The hash encoding's kernels alone: forward, table gradient (skipping zero gradients or not)
and point gradient, on samples laid out as a training step's are.

    python benchmarks/hash_encoding_speed.py --device cuda
    python benchmarks/hash_encoding_speed.py --device cpu --points 65536 --log2-table 15

The points are ``--points`` samples in rays of ``--per-ray`` consecutive samples ``--spacing``
apart (the occupancy sampler's order: a ray's samples one after another, near each other), or
the same points shuffled (``order`` "shuffled"). ``--padding`` f makes the last f N of them the
padding of a fixed-size sample buffer, as a captured training step has: all at one point outside
the box (the first ray's origin), with a zero gradient. The table gradient's atomic adds collide
where threads add into one row at once: in ray order at every coarse level, and at the padding's
8 rows of every level unless the kernel skips points whose gradient is 0 (``skip zero``). Prints
a table and writes JSON (``--out``).
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's picawarp

from picawarp.warp_ops import bridge  # noqa: E402
from picawarp.warp_ops.hash_encoding import HashLevels, hash_encode, table_gradient  # noqa: E402


def ray_ordered_points(n: int, per_ray: int, spacing: float, generator) -> torch.Tensor:
    """n points in [0, 1]^3: rays of ``per_ray`` samples ``spacing`` apart, one after another."""
    rays = -(-n // per_ray)
    start = torch.rand(rays, 1, 3, generator=generator, dtype=torch.float64) * 0.6 + 0.2
    direction = torch.nn.functional.normalize(torch.randn(rays, 1, 3, generator=generator,
                                                          dtype=torch.float64), dim=-1)
    steps = torch.arange(per_ray, dtype=torch.float64)[None, :, None] * spacing
    return (start + steps * direction).reshape(-1, 3)[:n].clamp(0.0, 1.0).float()


def timed(fn, device, repeats: int) -> float:
    """Median ms of ``fn()`` over ``repeats`` runs after one warm-up (device synced)."""
    fn()
    times = []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append((time.perf_counter() - t0) * 1e3)
    return sorted(times)[len(times) // 2]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu",
                   choices=["cpu", "cuda"])
    p.add_argument("--points", type=int, default=262144, help="samples a step (N)")
    p.add_argument("--per-ray", type=int, default=29, help="consecutive samples of one ray")
    p.add_argument("--spacing", type=float, default=1 / 512, help="between a ray's samples")
    p.add_argument("--levels", type=int, default=16)
    p.add_argument("--features", type=int, default=2)
    p.add_argument("--log2-table", type=int, default=19)
    p.add_argument("--min-res", type=int, default=16)
    p.add_argument("--max-res", type=int, default=1600)
    p.add_argument("--padding", type=float, nargs="+", default=[0.0, 0.3],
                   help="fractions of the points that are padding (one point, zero gradient)")
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--out", default="benchmarks/results/hash_encoding_speed.json")
    args = p.parse_args(argv)
    bridge.init_warp()
    device = torch.device(args.device)
    gen = torch.Generator().manual_seed(0)
    levels = HashLevels.make(args.levels, args.log2_table, args.min_res, args.max_res)
    table = (torch.rand(levels.rows, args.features, generator=gen) * 2e-4 - 1e-4).to(device)
    in_rays = ray_ordered_points(args.points, args.per_ray, args.spacing, gen)
    orders = {"rays": in_rays, "shuffled": in_rays[torch.randperm(args.points, generator=gen)]}
    grad_out = torch.randn(args.points, args.levels * args.features, generator=gen).to(device)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    print(f"{name}: {args.points} points ({args.per_ray} a ray, {args.spacing:.4g} apart), "
          f"L {args.levels}, F {args.features}, T 2^{args.log2_table}, N {args.min_res}.."
          f"{args.max_res}; median ms of {args.repeats}")
    print(f"{'order':>9s} {'padding':>7s} {'kernel':>25s} {'ms':>8s}")
    rows = []
    for (order, points), padding in itertools.product(orders.items(), args.padding):
        u = points.clone()
        g = grad_out.clone()
        n_pad = int(round(padding * args.points))
        if n_pad:
            u[args.points - n_pad:] = torch.tensor([1.0, 0.0, 0.35])  # clamped onto the box's edge
            g[args.points - n_pad:] = 0.0
        u, g = u.to(device), g.to(device)
        u_grad = u.clone().requires_grad_(True)

        def point_gradient():
            (y,) = torch.autograd.grad(hash_encode(u_grad, table, levels), u_grad, g)
            return y

        measured = [("forward", lambda: hash_encode(u, table, levels)),
                    ("table gradient", lambda: table_gradient(u, g, levels, args.features, False)),
                    ("table gradient, skip zero",
                     lambda: table_gradient(u, g, levels, args.features, True)),
                    ("forward + point gradient", point_gradient)]
        for kernel, fn in measured:
            ms = timed(fn, device, args.repeats)
            rows.append({"order": order, "padding": padding, "kernel": kernel, "ms": ms})
            print(f"{order:>9s} {padding:7.2f} {kernel:>25s} {ms:8.3f}", flush=True)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"device": name, "args": vars(args), "rows": rows}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
