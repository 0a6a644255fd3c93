"""Seconds of the guided stage 2 on a saved stage-1 run, by part, on each device.

    python -m picawarp.train --out RUN --stage2 off        # a stage-1 run
    python benchmarks/stage2_time.py RUN [--devices cpu cuda] [--solves auto factor cg]
        [--repeat 2] [--strip] [--out benchmarks/results/stage2_time.json]

For each device and each of Liu & Jacobson's global solves (``auto``: the device's default,
``factor``: SuperLU's factor on the host, ``cg``: conjugate gradients on the device), the run's
guided stage 2 as ``train`` runs it (``stylize.guided.run_guided_stage2`` with the run's
settings): once untimed (kernels compiled or loaded), then --repeat times, the fastest kept.
Wall seconds of the whole and of each part: the stage-1 density lattice, the mesh before
(cavities, marching cubes), the rest surface (smoothing, cavities, marching cubes, cleaning,
floaters), the bilateral denoising, Liu & Jacobson's system (weights, matrices), its
iterations (the factor is made on the first), the stylized field's lattices (closest points),
the mesh after and the shape metrics; the iterations, the stylized mesh's cubeness and that
of the stylized field's surface, each against the first row's.

--jacobi: one more row, conjugate gradients preconditioned by the diagonal instead of the
multigrid V-cycle. --strip: the report's lambda strip's other stylizations (lambda 0.5, 1 and 2 on its lattice):
each prepared from scratch (the surface, denoising and factorization made three times), then
all three from one ``guided.prepare_surface``; the largest vertex difference between the two.

Prints a Markdown table and writes the rows as JSON (--out).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from picawarp.geometry import extraction  # noqa: E402
from picawarp.stylize import cubify, guided  # noqa: E402
from picawarp.train import stylization  # noqa: E402
from picawarp.train.checkpoint import load_field  # noqa: E402
from picawarp.train.renders import run_viewpoints  # noqa: E402
from picawarp.train.report import STRIP_LAMBDAS, STRIP_RES  # noqa: E402
from picawarp.warp_ops import bridge  # noqa: E402

PARTS = [("lattice_seconds", "lattice"), ("before_seconds", "mesh before"), ("surface_seconds", "rest surface"),
         ("denoise_seconds", "denoise"), ("system_seconds", "L&J system"), ("cubify_seconds", "L&J iterations"),
         ("field_seconds", "field lattices"), ("after_seconds", "mesh after"), ("metrics_seconds", "metrics")]


def synchronize(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def with_global_solve(solve: str):
    """Make ``solve`` the global step's solver of every stylization (``auto``: the default)."""
    chosen = cubify.default_global_solve if solve == "auto" else (lambda device, dtype="float64": solve)
    cubify.default_global_solve = chosen


DEFAULT_CHOICE = cubify.default_global_solve


def stage2(trained, cfg, viewpoints, device: str) -> tuple[dict, float]:
    synchronize(device)
    start = time.perf_counter()
    _, summary = guided.run_guided_stage2(trained, cfg, viewpoints=viewpoints)
    synchronize(device)
    return summary, time.perf_counter() - start


def time_stage2(trained, cfg, viewpoints, device: str, repeat: int, warmup: int) -> dict:
    """The fastest of ``repeat`` timed runs, after ``warmup`` untimed."""
    for _ in range(warmup):
        stage2(trained, cfg, viewpoints, device)
    best = None
    for _ in range(repeat):
        summary, seconds = stage2(trained, cfg, viewpoints, device)
        if best is None or seconds < best[1]:
            best = (summary, seconds)
    summary, seconds = best
    row = {"seconds": seconds, **{key: summary.get(key) for key, _ in PARTS}}
    row.update({k: summary[k] for k in ("mesh_vertices", "cubify_iterations", "cubeness_before",
                                        "cubeness_stylized_mesh", "cubeness_after", "chamfer")})
    return row


def time_strip(trained, cfg, viewpoints, device: str, warmup: int) -> dict:
    """The strip's stylizations other than the run's own lambda: prepared each time, against
    prepared once."""
    cfg = dataclasses.replace(cfg, res=min(cfg.res, STRIP_RES))
    threshold = cfg.threshold or extraction.default_threshold(trained.box, trained.config.samples)
    lattice = extraction.density_lattice(trained.field.sigma, trained.box, cfg.res, device=device)
    lambdas = [lam for lam in STRIP_LAMBDAS if lam > 0 and lam != cfg.lam]

    def run(shared: bool):
        synchronize(device)
        start = time.perf_counter()
        prepared = guided.prepare_surface(lattice, trained.box, threshold, cfg, viewpoints) if shared else None
        meshes = []
        for lam in lambdas:
            result = guided.guided_stylization(trained.field, trained.box, threshold,
                                               dataclasses.replace(cfg, lam=float(lam)), lattice=lattice,
                                               viewpoints=viewpoints, prepared=prepared)
            meshes.append(np.asarray(result.stylized_mesh.vertices))
        synchronize(device)
        return time.perf_counter() - start, meshes

    for _ in range(warmup):  # kernels compiled or loaded
        run(True)
    fresh, fresh_meshes = run(False)
    shared, shared_meshes = run(True)
    difference = max(float(np.abs(a - b).max()) for a, b in zip(fresh_meshes, shared_meshes))
    return {"lambdas": lambdas, "res": cfg.res, "prepared_each_seconds": fresh, "prepared_once_seconds": shared,
            "max_vertex_difference": difference}


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def commit() -> str | None:
    try:
        return subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip() or None
    except (OSError, subprocess.CalledProcessError):
        return None


def markdown(rows: list[dict]) -> str:
    head = ["device", "global solve", "vertices", "stage 2 s"] + [name for _, name in PARTS] + [
        "iterations", "cubeness mesh", "cubeness field surface"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    first = rows[0]
    for r in rows:
        cells = [r["device"], r["solve"], str(r["mesh_vertices"]), f"{r['seconds']:.2f}"]
        cells += ["-" if r.get(key) is None else f"{r[key]:.2f}" for key, _ in PARTS]
        cells += [str(r["cubify_iterations"])]
        for key in ("cubeness_stylized_mesh", "cubeness_after"):
            delta = "" if r is first else f" ({r[key] - first[key]:+.4f})"
            cells.append(f"{r[key]:.4f}{delta}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", type=Path, help="a run folder with stage1.pt (or a stage-1 checkpoint.pt)")
    p.add_argument("--devices", nargs="+", default=["cpu", "cuda"], help="torch devices (cuda where there is one)")
    p.add_argument("--solves", nargs="+", default=["auto", "factor", "cg"], choices=["auto", "factor", "cg"],
                   help="Liu & Jacobson's global solves to time (auto: the device's default)")
    p.add_argument("--repeat", type=int, default=2, help="timed runs per row (the fastest is kept)")
    p.add_argument("--warmup", type=int, default=1, help="untimed runs first (kernels compiled or loaded)")
    p.add_argument("--strip", action="store_true", help="also time the lambda strip's stylizations")
    p.add_argument("--jacobi", action="store_true",
                   help="also time conjugate gradients preconditioned by the diagonal (Jacobi)")
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "stage2_time.json")
    args = p.parse_args(argv)

    bridge.init_warp()
    checkpoint = args.run / "stage1.pt" if (args.run / "stage1.pt").exists() else args.run / "checkpoint.pt"
    devices = [d for d in args.devices if d == "cpu" or bridge.cuda_available()]
    rows, strips, failed = [], [], []
    info = {"run": str(args.run), "date": datetime.date.today().isoformat(), "commit": commit(), "cpu": cpu_name(),
            "gpu": torch.cuda.get_device_name() if torch.cuda.is_available() else None,
            "torch": torch.__version__, "warp": __import__("warp").config.version, "repeat": args.repeat, "warmup": args.warmup}
    for device in devices:
        trained = load_field(checkpoint, device)
        cfg = stylization.guided_config(trained.config)
        viewpoints = run_viewpoints(args.run, trained)
        solves = []
        for solve in args.solves:  # auto stands for one of the others: time it once
            chosen = DEFAULT_CHOICE(bridge.warp_device(device)) if solve == "auto" else solve
            if chosen not in [s for _, s in solves]:
                solves.append((solve, chosen))
        if args.jacobi:
            solves.append(("jacobi", "cg"))
        for solve, chosen in solves:
            with_global_solve(chosen)
            cubify.PRECONDITIONER = "jacobi" if solve == "jacobi" else "multigrid"
            name = chosen + {"auto": " (default)", "jacobi": " (Jacobi)"}.get(solve, "")
            try:
                row = {"device": device, "solve": name,
                       **time_stage2(trained, cfg, viewpoints, device, args.repeat, args.warmup)}
            except Exception as e:  # noqa: BLE001 (the other rows still run)
                print(f"{device} {name} failed: {type(e).__name__}: {e}", file=sys.stderr, flush=True)
                failed.append({"device": device, "solve": name, "error": f"{type(e).__name__}: {e}"})
                continue
            rows.append(row)
            print(f"{device} {row['solve']}: {row['seconds']:.2f} s, {row['cubify_iterations']} iterations, "
                  f"cubeness {row['cubeness_stylized_mesh']:.4f}", file=sys.stderr, flush=True)
        with_global_solve("auto")
        cubify.PRECONDITIONER = "multigrid"
        if args.strip:
            strips.append({"device": device, **time_strip(trained, cfg, viewpoints, device, args.warmup)})
            print(f"{device} strip: {strips[-1]}", file=sys.stderr, flush=True)
    if rows:
        print(markdown(rows))
    for s in strips:
        print(f"\nlambda strip on {s['device']} (lambdas {s['lambdas']}, {s['res']}^3): prepared each time "
              f"{s['prepared_each_seconds']:.2f} s, prepared once {s['prepared_once_seconds']:.2f} s, "
              f"largest vertex difference {s['max_vertex_difference']:.3g}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"settings": info, "rows": rows, "strip": strips, "failed": failed},
                                   indent=2, default=float) + "\n")
    return rows


if __name__ == "__main__":
    main()
