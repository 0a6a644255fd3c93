"""The MLP's training step alone (forward, backward, fused Adam) eager against CUDA graphs.

    python benchmarks/mlp_step.py --batches 65536 262144

A GPU training step of this small MLP is bound by kernel launches from the host: this isolates
what ``picawarp.graphs`` gains, per batch size and precision. Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from picawarp.field import FieldConfig, RadianceField, compute_precision
from picawarp.graphs import GraphedField


def time_step(fn, field, optimizer, x, d, device, precision, steps, warmup=5) -> float:
    """ms per forward + backward + Adam step of ``fn`` on (x, d)."""
    def step():
        with compute_precision(device, precision):
            sigma, rgb = fn(x, d)
        (sigma.mean() + rgb.mean()).backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)

    for _ in range(warmup):
        step()
    torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    torch.cuda.synchronize()
    return 1e3 * (time.perf_counter() - t0) / steps


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--batches", type=int, nargs="+", default=[65536, 262144])
    p.add_argument("--precisions", nargs="+", default=["bf16", "fp32"], choices=["bf16", "fp32"])
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--out", default="benchmarks/results/mlp_step.json")
    args = p.parse_args(argv)
    if not torch.cuda.is_available():
        p.error("needs a CUDA device (CUDA graphs)")
    device = torch.device("cuda")
    rows = []
    print(f"{'batch':>8s} {'precision':>9s} {'eager ms':>9s} {'graphed ms':>10s} {'speedup':>8s}")
    for n in args.batches:
        for precision in args.precisions:
            torch.manual_seed(0)
            field = RadianceField(FieldConfig()).to(device)
            optimizer = torch.optim.Adam(field.parameters(), lr=1e-3, fused=True)
            x = torch.rand(n, 3, device=device) * 2 - 1
            d = torch.nn.functional.normalize(torch.randn(n, 3, device=device), dim=-1)
            eager = time_step(field, field, optimizer, x, d, device, precision, args.steps)
            graphed = time_step(GraphedField(field), field, optimizer, x, d, device, precision, args.steps)
            rows.append({"batch": n, "precision": precision, "eager_ms": eager, "graphed_ms": graphed})
            print(f"{n:8d} {precision:>9s} {eager:9.2f} {graphed:10.2f} {eager / graphed:7.2f}x", flush=True)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"device": torch.cuda.get_device_name(device), "results": rows}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
