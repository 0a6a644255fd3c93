"""Speed of mesh cubic stylization against vertex count.

    python benchmarks/cubify_speed.py [--sizes 1000 2500 10000 40000] [--mesh M.ply ...]
        [--device cpu|cuda] [--dtype float64|float32] [--lambda 0.2] [--max-iters 1000] [--out F.json]

Meshes: geodesic spheres (icosahedron faces split f x f, projected: 10 f^2 + 2 vertices, the
nearest to each --sizes entry) and any --mesh files. For each: the precomputation (weights,
matrices, SuperLU factor, device upload), seconds per outer iteration split into the local step
(covariance and ADMM kernels, which also give the energy, with the host <-> device copies), the
global step (three solves), the mean ADMM iterations per vertex, and the iterations and seconds
to convergence (relative displacement < 1e-3). Kernels are compiled before any timing.
"""

from __future__ import annotations

import json
import platform
import sys
import time
from pathlib import Path

import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from picawarp import checks, files
from picawarp.cli import common
from picawarp.geometry import metrics  # noqa: E402
from picawarp.stylize import cubify
from picawarp.warp_ops import bridge


def geodesic_sphere(frequency: int):
    """(vertices, faces) of the icosahedron with each face split into frequency^2 triangles."""
    f = frequency
    grid = [(i, j) for i in range(f + 1) for j in range(f + 1 - i)]
    index = {p: k for k, p in enumerate(grid)}
    tris = []
    for i in range(f):
        for j in range(f - i):
            tris.append((index[i, j], index[i + 1, j], index[i, j + 1]))
            if i + j < f - 1:
                tris.append((index[i + 1, j], index[i + 1, j + 1], index[i, j + 1]))
    uv, tris = np.array(grid, dtype=np.float64) / f, np.array(tris)
    ico = trimesh.creation.icosahedron()
    a, b, c = (ico.vertices[ico.faces[:, k]][:, None, :] for k in range(3))
    points = (a + (b - a) * uv[None, :, :1] + (c - a) * uv[None, :, 1:]).reshape(-1, 3)
    faces = (tris[None] + len(grid) * np.arange(len(ico.faces))[:, None, None]).reshape(-1, 3)
    _, first, inverse = np.unique(np.round(points, 9), axis=0, return_index=True, return_inverse=True)
    vertices = points[first]
    return vertices / np.linalg.norm(vertices, axis=1, keepdims=True), inverse.reshape(-1)[faces]


def frequency_for(n_vertices: int) -> int:
    return max(1, round(((n_vertices - 2) / 10) ** 0.5))


def timed(fn, totals, key):
    def wrapper(*args):
        start = time.perf_counter()
        out = fn(*args)
        totals[key] += time.perf_counter() - start
        return out

    return wrapper


def measure(name, vertices, faces, args) -> dict:
    """Precompute, then iterate to convergence, timing every part."""
    start = time.perf_counter()
    solver = cubify.CubicStylizer(vertices, faces, args.lam, device=args.device, dtype=args.dtype,
                                  global_solve=args.global_solve)
    precompute = time.perf_counter() - start
    totals = {"local": 0.0, "global": 0.0}
    split = solver.global_solve == "factor"  # (conjugate gradients: one graph an iteration, not split)
    solver.local_step = timed(solver.local_step, totals, "local")
    solver.global_step = timed(solver.global_step, totals, "global")
    admm, iterations, converged = [], 0, False
    start = time.perf_counter()
    while iterations < args.max_iters and not converged:
        _, displacement = solver.step()
        iterations += 1
        admm.append(solver.last_admm_iterations)
        converged = displacement < cubify.DEFAULT_TOL
    loop = time.perf_counter() - start
    out = (solver.output_vertices(), faces)
    return {
        "mesh": name,
        "vertices": int(len(vertices)),
        "faces": int(len(faces)),
        "precompute_s": precompute,
        "per_iteration_s": loop / iterations,
        "global_solve": solver.global_solve,
        "local_s": totals["local"] / iterations if split else None,
        "global_s": totals["global"] / iterations if split else None,
        "admm_iterations": float(np.mean(admm)),
        "iterations": iterations,
        "converged": converged,
        "to_convergence_s": precompute + loop,
        "cubeness_before": metrics.mesh_cubeness((vertices, faces)),
        "cubeness_after": metrics.mesh_cubeness(out),
        "volume_ratio": metrics.volume_ratio(out, (vertices, faces)),
    }


def _seconds(value) -> str:
    return f"{'-':>7}" if value is None else f"{value:>7.4f}"


def print_table(rows):
    head = (f"{'mesh':<18} {'verts':>7} {'pre s':>7} {'s/iter':>8} {'local':>7} {'global':>7} "
            f"{'admm':>5} {'iters':>5} {'total s':>8} {'cube':>11} {'vol':>5}")
    print(head)
    print("-" * len(head))
    for r in rows:
        print(f"{r['mesh']:<18} {r['vertices']:>7} {r['precompute_s']:>7.2f} "
              f"{r['per_iteration_s']:>8.4f} {_seconds(r['local_s'])} {_seconds(r['global_s'])} "
              f"{r['admm_iterations']:>5.1f} "
              f"{r['iterations']:>4}{'' if r['converged'] else '+'} {r['to_convergence_s']:>8.2f} "
              f"{r['cubeness_before']:.3f}>{r['cubeness_after']:.3f} {r['volume_ratio']:>5.2f}")


def main(argv=None):
    p = common.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=common.formatter)
    p.add_argument("--sizes", type=checks.positive_int, nargs="*", default=[1000, 2500, 10000, 40000],
                   help="approximate vertex counts of the geodesic spheres")
    p.add_argument("--mesh", type=Path, nargs="*", default=[], help="more meshes to time")
    p.add_argument("--device", default="cpu", help="Warp device of the local step")
    p.add_argument("--dtype", choices=["float64", "float32"], default="float64")
    p.add_argument("--global-solve", choices=cubify.GLOBAL_SOLVES, default="auto",
                   help="Liu & Jacobson's global step: SuperLU's factor on the host, conjugate gradients on "
                        "the device, or the device's default")
    p.add_argument("--lambda", dest="lam", type=checks.nonnegative_float, default=cubify.DEFAULT_LAMBDA)
    p.add_argument("--max-iters", type=checks.positive_int, default=cubify.DEFAULT_MAX_ITERS)
    p.add_argument("--out", type=Path, default=None, help="write the rows as JSON here")
    args = p.parse_args(argv)

    bridge.init_warp()
    start = time.perf_counter()
    v, f = geodesic_sphere(2)
    cubify.cubify(v, f, device=args.device, dtype=args.dtype, max_iters=2)  # compile the kernels
    print(f"warm-up (kernel compile or cache load): {time.perf_counter() - start:.2f} s", file=sys.stderr)

    meshes = []
    for n in args.sizes:
        freq = frequency_for(n)
        meshes.append((f"geosphere f={freq}", *geodesic_sphere(freq)))
    for path in args.mesh:
        mesh = trimesh.load(path, force="mesh")  # merged vertices, as the CLI does
        meshes.append((path.name, np.asarray(mesh.vertices), np.asarray(mesh.faces)))
    rows = []
    for name, vertices, faces in meshes:
        rows.append(measure(name, vertices, faces, args))
        print(f"done {name}: {rows[-1]['vertices']} vertices", file=sys.stderr)
    print(f"device {args.device}, {args.dtype}, lambda {args.lam}; '+' = not converged in --max-iters")
    print_table(rows)
    if args.out:
        info = {"device": args.device, "dtype": args.dtype, "lambda": args.lam, "machine": platform.machine(),
                "processor": platform.processor(), "python": platform.python_version(),
                "warp": __import__("warp").config.version}
        with files.atomic_path(args.out) as tmp:
            tmp.write_text(json.dumps({"settings": info, "rows": rows}, indent=2) + "\n")
    return rows


if __name__ == "__main__":
    main()
