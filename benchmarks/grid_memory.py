"""Peak memory and time of one cubeness pass (forward + backward of L_n) against the grid size G.

    python benchmarks/grid_memory.py --device cpu --grid 16 32 64 128 --max-mem 8000 --out benchmarks/results/grid_memory_cpu

Methods, all on the same field (``--field mlp``: the MLP, FieldConfig with softplus density;
``--field hash``: the hash field, softplus density, where only ``fd`` applies: the hash
encoding's derivatives are first order) and the same cell samples p_c:
- ``seed``: the original listing's way, in pure torch after the samples: the whole grid in one
  batch, grad sigma by autograd with create_graph=True, threshold / normalize / L1 in torch,
  one backward. Memory grows like G^3.
- ``autograd``: ours, :func:`picawarp.pica.cubeness_loss_backward` in ``autograd`` mode, chunked.
- ``fd``: ours, the same in ``fd`` mode (Warp stencil and assembly kernels, first-order only).

Each (G, method) runs in a fresh subprocess. CPU: peak resident memory over the process's
baseline (taken after imports, kernel loading and a tiny warm-up pass; the high-water mark is
reset through /proc/self/clear_refs and also sampled every 5 ms). CUDA: torch's peak allocation
over its baseline plus Warp's mempool high-water mark over its baseline. A watchdog thread in
the child ends it as soon as its memory passes ``--max-mem`` (status "oom", never a real OOM of
the box); a method that went over at some G, or whose prediction from its last G (seed: x cells,
chunked: x 1.5) is over, is recorded "oom" at larger G without running.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

OOM_EXIT = 99  # the child's exit code when its watchdog stopped it
METHODS = ("seed", "autograd", "fd")


# ---- the child: one (G, method) ------------------------------------------------------------

def _status_kib(key: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1])
    raise KeyError(key)


class CpuMeter:
    """Peak RSS over a baseline; a thread samples it and ends the process past ``limit_mib``."""

    def __init__(self, limit_mib: float):
        self.limit_mib = limit_mib
        self.peak_kib = 0
        self._stop = threading.Event()

    def start(self):
        try:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")  # reset VmHWM to the current RSS
        except OSError:
            pass
        self.base_kib = _status_kib("VmRSS")
        threading.Thread(target=self._watch, daemon=True).start()

    def _watch(self):
        while not self._stop.wait(0.005):
            rss = _status_kib("VmRSS")
            self.peak_kib = max(self.peak_kib, rss)
            if (rss - self.base_kib) / 1024 > self.limit_mib:
                print(json.dumps({"status": "oom", "peak_mib": (rss - self.base_kib) / 1024}), flush=True)
                os._exit(OOM_EXIT)

    def stop(self) -> float:
        self._stop.set()
        peak = max(self.peak_kib, _status_kib("VmHWM"), _status_kib("VmRSS"))
        return (peak - self.base_kib) / 1024


class CudaMeter:
    """torch's peak allocation plus Warp's mempool high-water mark, each over its baseline."""

    def __init__(self, limit_mib: float, device):
        import torch
        import warp as wp

        self.torch, self.wp, self.device, self.limit_mib = torch, wp, device, limit_mib
        self.wp_device = f"cuda:{device.index or 0}"

    def _warp_high(self):
        try:
            return self.wp.get_mempool_used_mem_high(self.wp_device)
        except Exception:  # no mempool on this device
            return 0

    def start(self):
        self.torch.cuda.synchronize(self.device)
        self.torch.cuda.reset_peak_memory_stats(self.device)
        # beyond the limit, the caching allocator raises an OOM (caught below) rather than
        # hurting anyone else: cap torch at what --max-mem allows
        total = self.torch.cuda.get_device_properties(self.device).total_memory
        self.base_torch = self.torch.cuda.memory_allocated(self.device)
        frac = min(1.0, (self.base_torch + self.limit_mib * 2**20) / total)
        self.torch.cuda.set_per_process_memory_fraction(frac, self.device)
        self.base_warp = self._warp_high()

    def stop(self) -> float:
        self.torch.cuda.synchronize(self.device)
        peak_torch = self.torch.cuda.max_memory_allocated(self.device) - self.base_torch
        return (peak_torch + max(0, self._warp_high() - self.base_warp)) / 2**20


def seed_pass(field, cfg, step):
    """The original listing's way: one batch, autograd create_graph=True, torch L1, one backward."""
    import torch

    from picawarp.stylize import pica

    param = next(field.parameters())
    p = pica.cell_samples(cfg, 0, cfg.cells, step, device=param.device, dtype=param.dtype)
    p.requires_grad_(True)
    sigma = field.sigma(p)
    (g,) = torch.autograd.grad(sigma.sum(), p, create_graph=True)
    norm = g.norm(dim=1)
    s = norm.mean().detach() if cfg.threshold == "mean" else cfg.threshold  # per cell (the intent)
    mask = norm > s
    n = g / torch.where(mask, norm, torch.ones_like(norm))[:, None]
    loss = (n.abs().sum(1) * mask).sum() * cfg.volume
    loss.backward()
    return loss.detach()


def run_one(args) -> dict:
    import torch

    torch.set_num_threads(args.threads)
    from picawarp.nerf.field import FieldConfig, RadianceField
    from picawarp.nerf.hash_field import HashField, HashFieldConfig
    from picawarp.stylize import pica
    from picawarp.warp_ops import bridge

    bridge.init_warp()
    import warp as wp

    from picawarp.kernels import cubeness, grid

    device = torch.device(args.device)
    if device.type == "cuda" and device.index is None:
        device = torch.device("cuda", torch.cuda.current_device())
    for module in (grid, cubeness):
        wp.load_module(module, device=bridge.warp_device(torch.empty(0, device=device)))
    torch.manual_seed(0)
    if args.field == "hash":  # instant-NGP's defaults at the device's table size
        log2 = args.hash_log2_table or (19 if device.type == "cuda" else 15)
        field = HashField(HashFieldConfig(log2_table=log2, density_activation="softplus",
                                          box=[[-1.5] * 3, [1.5] * 3])).to(device)
        torch.nn.init.normal_(field.table, std=0.1)  # a field with structure, not the start's
        torch.nn.init.normal_(field.density_mlp[-1].weight, std=0.1)  # constant density
    else:
        field = RadianceField(FieldConfig(width=args.width, depth=args.depth,
                                          density_activation="softplus")).to(device)

    def make(g):
        mode = "autograd" if args.method == "seed" else args.method
        return pica.CubenessConfig(grid=g, width=args.grid_width, threshold=args.threshold, mode=mode,
                                   chunk=args.chunk, seed=1)

    def one_pass(cfg):
        field.zero_grad(set_to_none=True)
        if args.method == "seed":
            return seed_pass(field, cfg, step=1)
        return pica.cubeness_loss_backward(field, cfg, step=1, weight=1.0)

    one_pass(make(2))  # warm-up: allocator, kernels, autograd machinery
    field.zero_grad(set_to_none=True)
    meter = CudaMeter(args.max_mem, device) if device.type == "cuda" else CpuMeter(args.max_mem)
    meter.start()
    t0 = time.perf_counter()
    try:
        loss = one_pass(make(args.G))
        if device.type == "cuda":
            torch.cuda.synchronize(device)
    except torch.OutOfMemoryError:
        return {"status": "oom", "peak_mib": args.max_mem}
    seconds = time.perf_counter() - t0
    peak = meter.stop()
    return {"status": "ok" if peak <= args.max_mem else "oom", "peak_mib": peak, "seconds": seconds,
            "L_n": float(loss)}


# ---- the parent: the sweep -----------------------------------------------------------------

def predicted_mib(method: str, prev: dict, G: int) -> float:
    if method == "seed":  # everything is per cell
        return prev["peak_mib"] * (G / prev["G"]) ** 3
    return prev["peak_mib"] * 1.5  # bounded by the chunk


def available_mib() -> float:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("inf")


def spawn(args, method: str, G: int) -> dict:
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", "--method", method, "--G", str(G)]
    for name in ("device", "chunk", "width", "depth", "threads", "grid_width", "max_mem", "threshold",
                 "field", "hash_log2_table"):
        cmd += [f"--{name.replace('_', '-')}", str(getattr(args, name))]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=args.timeout)
    except subprocess.TimeoutExpired:
        return {"status": "timeout", "note": f"over {args.timeout} s"}
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if proc.returncode == OOM_EXIT:
        out = json.loads(lines[-1]) if lines else {}
        return {"status": "oom", "peak_mib": out.get("peak_mib"), "note": f"stopped past {args.max_mem:.0f} MiB"}
    if proc.returncode != 0 or not lines:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
        return {"status": "error", "note": f"exit {proc.returncode}: {tail[0][:200]}"}
    return json.loads(lines[-1])


def sweep(args) -> list[dict]:
    records = []
    for method in args.methods:
        last_ok, failed = None, None  # failed: (status, G) of the first G that was not ok
        for G in sorted(args.grid):
            rec = {"method": method, "G": G, "cells": G**3, "device": args.device,
                   "chunk": None if method == "seed" else args.chunk,
                   "peak_mib": None, "seconds": None, "L_n": None}
            if args.field == "hash" and method != "fd":
                rec.update(status="n/a", note="needs a double backward; the hash encoding is first order")
            elif failed is not None:
                rec.update(status=failed[0], note=f"not run: {failed[0]} at G={failed[1]}")
            elif last_ok is not None and predicted_mib(method, last_ok, G) > args.max_mem:
                rec.update(status="oom", note=f"not run: predicted {predicted_mib(method, last_ok, G):.0f} MiB")
            else:
                rec.update(spawn(args, method, G))
            if rec["status"] == "ok":
                last_ok = rec
            elif rec["status"] != "n/a" and failed is None:
                failed = (rec["status"], G)
            records.append(rec)
            print(_row(rec), flush=True)
    return records


HEADER = f"{'method':<9} {'G':>5} {'cells':>10} {'status':>7} {'peak MiB':>9} {'seconds':>9} {'L_n':>10}  note"


def _fmt(x, spec):
    return format(x, spec) if x is not None else "-"


def _row(r):
    return (f"{r['method']:<9} {r['G']:>5} {r['cells']:>10} {r['status']:>7} {_fmt(r['peak_mib'], '9.1f'):>9} "
            f"{_fmt(r['seconds'], '9.2f'):>9} {_fmt(r['L_n'], '10.5f'):>10}  {r.get('note', '')}")


def write_outputs(records, out: Path, args):
    out.mkdir(parents=True, exist_ok=True)
    meta = {"device": args.device, "chunk": args.chunk, "field": args.field,
            "mlp": f"{args.depth}x{args.width} softplus" if args.field == "mlp" else "hash field, softplus",
            "grid_width": args.grid_width, "threshold": args.threshold, "threads": args.threads,
            "max_mem_mib": args.max_mem}
    (out / "results.json").write_text(json.dumps({"meta": meta, "records": records}, indent=1))
    keys = ["method", "G", "cells", "device", "chunk", "status", "peak_mib", "seconds", "L_n", "note"]
    with open(out / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        w.writerows(records)
    return plot(records, out / "grid_memory.png", meta)


def plot(records, path: Path, meta) -> bool:
    """grid_memory.png, where matplotlib is installed (the `plot` extra); False where it is not."""
    try:
        import matplotlib
    except ImportError:
        return False

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, key, label in ((axes[0], "peak_mib", "peak memory (MiB)"), (axes[1], "seconds", "seconds per pass")):
        for method in dict.fromkeys(r["method"] for r in records):
            ok = [r for r in records if r["method"] == method and r["status"] == "ok"]
            if not ok:
                continue
            line, = ax.plot([r["G"] for r in ok], [max(r[key], 1e-3) for r in ok], "o-", label=method)
            for r in records:
                if r["method"] == method and r["status"] != "ok":
                    ax.axvline(r["G"], color=line.get_color(), ls=":", alpha=0.5)
        ax.set_xscale("log", base=2)
        if ax.lines:
            ax.set_yscale("log")
        ax.set_xlabel("G (cells per axis)")
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    axes[0].axhline(meta["max_mem_mib"], color="gray", ls="--", lw=1)
    fig.suptitle(f"cubeness pass, {meta['device']}, MLP {meta['mlp']}, chunk {meta['chunk']} "
                 f"(dotted: oom / not run)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    ap.add_argument("--grid", type=int, nargs="+", default=[16, 32, 64, 128])
    ap.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    ap.add_argument("--chunk", type=int, default=8192, help="cells per chunk (ours)")
    ap.add_argument("--max-mem", type=float, default=8000, help="MiB; over it a method is 'oom'")
    ap.add_argument("--field", choices=("mlp", "hash"), default="mlp",
                    help="the field: NeRF's MLP (--width, --depth) or the hash field")
    ap.add_argument("--hash-log2-table", type=int, default=0,
                    help="hash field: log2 rows per level (0: 15 on the CPU, 19 on CUDA)")
    ap.add_argument("--width", type=int, default=128, help="MLP width")
    ap.add_argument("--depth", type=int, default=8, help="MLP depth")
    ap.add_argument("--grid-width", type=float, default=3.0, help="W of [-W/2, W/2]^3")
    ap.add_argument("--threshold", default="mean")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch CPU threads (on a shared 2-core box, 2 threads ran 4-7x slower than 1)")
    ap.add_argument("--timeout", type=float, default=3600, help="seconds per (G, method)")
    ap.add_argument("--out", type=Path, help="folder for results.json, results.csv, grid_memory.png")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--method", help=argparse.SUPPRESS)
    ap.add_argument("--G", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.threshold != "mean":
        args.threshold = float(args.threshold)
    if min(args.grid) <= 0 or args.chunk <= 0 or args.max_mem <= 0:
        ap.error("--grid, --chunk and --max-mem must be positive")
    return args


def main(argv=None):
    args = parse_args(argv)
    if args.worker:
        print(json.dumps(run_one(args)), flush=True)
        return
    if args.device == "cpu":
        room = 0.8 * available_mib()
        if args.max_mem > room:
            print(f"--max-mem {args.max_mem:.0f} MiB lowered to {room:.0f} MiB (80% of available memory)")
            args.max_mem = room
    field = f"MLP {args.depth}x{args.width}" if args.field == "mlp" else "hash field"
    print(f"cubeness pass on {args.device}: {field} softplus, W={args.grid_width}, "
          f"threshold {args.threshold}, chunk {args.chunk} cells, max {args.max_mem:.0f} MiB")
    print(HEADER, flush=True)
    records = sweep(args)
    if args.out:
        plotted = write_outputs(records, args.out, args)
        print(f"wrote {args.out}/results.json, results.csv"
              + (", grid_memory.png" if plotted else " (no grid_memory.png: matplotlib is not "
                 "installed; pip install -e '.[plot]')"))


if __name__ == "__main__":
    main()
