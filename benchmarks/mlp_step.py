"""The MLP's training step alone (forward, backward, fused Adam) eager against CUDA graphs, and
the no-grad density pass of early termination, for formulations of the same MLP.

    python benchmarks/mlp_step.py --batches 65536 262144
    python benchmarks/mlp_step.py --batches 262144 --precisions bf16 --variants plain fused

A GPU training step of this small MLP is bound by kernel launches from the host at small
batches, and by memory traffic of its activations at large ones. Variants (same weights, same
function; each is checked against ``plain`` on the device before it is timed):

- ``plain``: each layer a GEMM, then a ReLU (``RadianceField.fused_layers = False``).
- ``fused``: the encodings (63 and 27 columns, and the skip's 191) zero-padded to a multiple of
  8 columns (16-byte aligned bf16 rows), and each hidden layer relu(x W^T + b) as one cuBLASLt
  GEMM with a ReLU epilogue (``torch._addmm_activation``) with a hand-written backward: one
  pass less over each layer's activations. The field's default on CUDA under bf16 autocast.
- ``fused-cat``: ``fused`` with NeRF's skip input [h, gamma(x), 0] concatenated, as before
  2026-12-18 (``RadianceField.skip_in_place = False``), instead of the layer before the skip
  writing h into rows that already hold gamma(x).
- ``fused-warp``: ``fused`` with its padded input rows written by one Warp kernel
  (``RadianceField.warp_encoding``, kernels/encoding.py) instead of torch's sin, cos, copy and
  fill kernels.
- ``compiled``, ``compiled-plain``: ``fused`` or ``plain`` with the field's ``forward`` and
  ``sigma`` under ``torch.compile`` (Inductor fuses the encoding's and the layers' elementwise
  work; its compilation happens in the checks, before any timing).

Measured on an H100 in bf16 (2026-12-14; an ``aligned`` variant, padding alone, was 4% faster
at 2^18 and 4% slower at 2^16, and was dropped): fused 5.51 ms against plain 6.14 ms a graphed
training step at 2^18 samples, 1.72 against 2.44 ms a density pass of 1.5 x 2^18. The MLP as
Warp tile kernels (cuBLASDx, activations in shared memory; variants ``kernel`` and ``mlp`` up to
commit 951131f) lost on the same card: 5.59-5.66 ms and 8.5-12.1 ms a training step, 3.4-3.6 ms
a density pass (docs/benchmarks.md). On 2026-12-15 (H100, 2^18 samples, bf16): compiled 3.36 ms
a training step and 1.22 ms a density pass, compiled-plain 4.08 / 1.80 ms, fused 5.54 / 1.71 ms;
then fused with its bias gradient as a GEMV, 4.43 ms (the trainer's ``--compile`` uses the
compiled variant).

Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's picawarp

from picawarp.nerf.field import FieldConfig, RadianceField, compute_precision  # noqa: E402
from picawarp.nerf.graphs import GraphedField  # noqa: E402
from picawarp.warp_ops import bridge  # noqa: E402


def make_variant(name: str) -> RadianceField:
    field = RadianceField(FieldConfig())
    field.fused_layers = name in ("fused", "fused-cat", "fused-warp", "compiled")
    field.warp_encoding = name == "fused-warp"
    field.skip_in_place = name != "fused-cat"
    if name.startswith("compiled"):
        field.forward = torch.compile(field.forward)
        field.sigma = torch.compile(field.sigma)
    return field


VARIANTS = ("plain", "fused", "fused-cat", "fused-warp", "compiled", "compiled-plain")


def same_weights(name, device):
    """The plain field and the variant ``name``, with the same fresh weights, on ``device``."""
    torch.manual_seed(0)
    plain = make_variant("plain").to(device)
    other = make_variant(name).to(device)
    other.load_state_dict(plain.state_dict())
    return plain, other


def relative_difference(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max() / a.abs().max().clamp(min=1e-12))


def check_training(name, device, precision: str = "fp32", n: int = 4096) -> float:
    """Largest difference of outputs and gradients (relative to the largest entry) from the
    plain field with the same weights, at ``precision`` on ``device``."""
    fields = same_weights(name, device)
    x = torch.rand(n, 3, device=device) * 2 - 1
    d = F.normalize(torch.randn(n, 3, device=device), dim=-1)
    outs = []
    for f in fields:
        with compute_precision(device, precision):
            sigma, rgb = f(x, d)
        (sigma.square().mean() + rgb.square().mean()).backward()
        outs.append([sigma.detach(), rgb.detach()] + [q.grad for q in f.parameters()])
    return max(relative_difference(a, b) for a, b in zip(*outs))


@torch.no_grad()
def check_density(name, device) -> float:
    """Largest difference (relative to the largest entry) of the variant's bf16 density pass
    from the plain field's, same weights."""
    plain, other = same_weights(name, device)
    x = torch.rand(100_000, 3, device=device) * 2 - 1
    with compute_precision(device, "bf16"):
        return relative_difference(plain.sigma(x), other.sigma(x))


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


@torch.no_grad()
def time_density(sigma_fn, x, device, precision, steps, warmup=5) -> float:
    """ms per no-grad density pass (early termination's) of ``sigma_fn`` on x."""
    with compute_precision(device, precision):
        for _ in range(warmup):
            sigma_fn(x)
        torch.cuda.synchronize()
        t0 = time.perf_counter()
        for _ in range(steps):
            sigma_fn(x)
        torch.cuda.synchronize()
    return 1e3 * (time.perf_counter() - t0) / steps


def time_variant(name, n, precision, device, args) -> dict:
    """ms of the variant's training step (eager and graphed) at n samples, and of its density
    pass at density_factor x n."""
    torch.manual_seed(0)
    field = make_variant(name).to(device)
    optimizer = torch.optim.Adam(field.parameters(), lr=1e-3, fused=True)
    x = torch.rand(n, 3, device=device) * 2 - 1
    d = F.normalize(torch.randn(n, 3, device=device), dim=-1)
    eager = time_step(field, field, optimizer, x, d, device, precision, args.steps)
    graphed_field = GraphedField(field)
    graphed = time_step(graphed_field, field, optimizer, x, d, device, precision, args.steps)
    marched = torch.rand(int(n * args.density_factor), 3, device=device) * 2 - 1
    density = time_density(graphed_field.sigma, marched, device, precision, args.steps)
    return {"eager_ms": eager, "graphed_ms": graphed, "density_ms": density,
            "density_batch": marched.shape[0]}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--batches", type=int, nargs="+", default=[65536, 262144])
    p.add_argument("--precisions", nargs="+", default=["bf16", "fp32"], choices=["bf16", "fp32"])
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    p.add_argument("--density-factor", type=float, default=1.5,
                   help="the density pass runs on this many times the batch (marched / kept samples)")
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--out", default="benchmarks/results/mlp_step.json")
    args = p.parse_args(argv)
    if not torch.cuda.is_available():
        p.error("needs a CUDA device (CUDA graphs)")
    device = torch.device("cuda")
    bridge.init_warp()
    errors, density_errors, bf16_errors, failed = {}, {}, {}, {}
    for name in args.variants:
        # checked at the precisions timed (each check of a compiled variant compiles it again)
        try:
            errors[name] = check_training(name, device) if "fp32" in args.precisions else None
            density_errors[name] = check_density(name, device)
            bf16_errors[name] = (check_training(name, device, "bf16", 65536)
                                 if "bf16" in args.precisions else None)
        except Exception as e:  # torch.compile without a working Triton or C compiler
            if not name.startswith("compiled"):
                raise
            failed[name] = f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
            print(f"{name}: could not be built here, not timed ({failed[name]})", flush=True)
            continue
        print(f"{name}: max relative difference from plain {errors[name]} (fp32), "
              f"{bf16_errors[name]} (bf16 training pass), "
              f"density pass {density_errors[name]:.1e} (bf16)", flush=True)
        if (errors[name] or 0) > 1e-4 or max(density_errors[name], bf16_errors[name] or 0) > 0.2:
            p.error(f"variant {name} differs from plain beyond rounding: not timed")
        if density_errors[name] > 3e-2 or (bf16_errors[name] or 0) > 5e-2:
            print(f"warning: {name}'s bf16 passes differ from plain's more than autocast's "
                  f"rounding would explain (3e-2 density, 5e-2 training); timed anyway", flush=True)
    variants = [name for name in args.variants if name not in failed]
    rows = []
    print(f"{'batch':>8s} {'precision':>9s} {'variant':>14s} {'eager ms':>9s} {'graphed ms':>10s} "
          f"{'speedup':>8s} {'density ms':>10s}")
    for n in args.batches:
        for precision in args.precisions:
            for name in variants:
                rows.append({"batch": n, "precision": precision, "variant": name,
                             **time_variant(name, n, precision, device, args),
                             "max_rel_diff_vs_plain": errors[name],
                             "bf16_max_rel_diff_vs_plain": bf16_errors[name],
                             "density_max_rel_diff_vs_plain_bf16": density_errors[name]})
                r = rows[-1]
                print(f"{n:8d} {precision:>9s} {name:>14s} {r['eager_ms']:9.2f} "
                      f"{r['graphed_ms']:10.2f} {r['eager_ms'] / r['graphed_ms']:7.2f}x "
                      f"{r['density_ms']:10.2f}", flush=True)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"device": torch.cuda.get_device_name(device), "torch": torch.__version__,
                               "results": rows, "not_built": failed}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
