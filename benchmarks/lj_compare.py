"""picawarp's mesh stylizer against Liu & Jacobson's own program, on the authors' meshes.

    benchmarks/lj_reference.sh CUBIC_REPO LIBIGL_REPO        # their results, in build/lj_reference
    python benchmarks/lj_compare.py [--reference build/lj_reference] [--lambdas 0.2 1.0]
        [--meshes spot bunny ...] [--out docs/results/lj_reference/lj_compare.json]

For every mesh of the authors' meshes/ folder and every lambda, runs ``python -m
picawarp.cubify_mesh MESH OUT --lambda L`` (in this process, defaults otherwise) and compares
its output with theirs (REFERENCE/out/NAME_lambda_L.obj, written in their unit-box,
mean-centred coordinates, mapped back here to the input's):

- cubeness (area-weighted mean ||n_f||_1) of the input, theirs, ours;
- Chamfer and Hausdorff distance, ours to theirs (100,000 area-uniform samples each: two
  samplings of one surface are some 0.004 apart in Hausdorff terms), and the largest distance
  between the same vertex in both ("vertex max"), all as fractions of the input's bounding-box
  diagonal;
- iterations and seconds of each (precomputation and iterations, no file reading), wall and
  CPU time (the CPU time is what to compare on a loaded machine), both on one core: theirs under taskset, ours in this process bound to the same core (--core) with BLAS on
  one thread (Warp's CPU kernels run on one thread anyway), its kernels loaded beforehand.
  --rerun-theirs runs their program again just before each of ours, so that both timings are
  taken under the same load.

Prints a Markdown table and writes the rows as JSON (--out) and the table beside it (.md).
"""

from __future__ import annotations

import os

# one core each: BLAS (SuperLU's solves) on one thread, as the authors' program under taskset
for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import argparse
import json
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import trimesh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from picawarp.cli import cubify_mesh  # noqa: E402
from picawarp.data import scenes  # noqa: E402
from picawarp.geometry import metrics  # noqa: E402
from picawarp.stylize import cubify  # noqa: E402

BARS = {"cubeness": 0.01, "chamfer": 0.003}  # |ours - theirs| cubeness; Chamfer / diagonal


def read_obj(path: Path):
    """(vertices, faces) of an OBJ's v and f lines as igl::readOBJ reads them (position indices,
    file order, polygons as triangle fans)."""
    vertices, faces = [], []
    for line in path.read_text().splitlines():
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "v":
            vertices.append([float(x) for x in parts[1:4]])
        elif parts[0] == "f":
            idx = [int(p.split("/")[0]) for p in parts[1:]]
            idx = [i - 1 if i > 0 else len(vertices) + i for i in idx]
            faces.extend([idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1))
    return np.array(vertices, dtype=np.float64), np.array(faces, dtype=np.int64)


def authors_frame(vertices):
    """(offset, scale) of normalize_unitbox then mean-centring: theirs = (V - offset) / scale."""
    lo = vertices.min(0)
    scale = float((vertices - lo).max())
    return lo + scale * ((vertices - lo) / scale).mean(0), scale


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def run_theirs(binary: Path, mesh_path: Path, lam, out: Path, core: int) -> dict:
    """The authors' program (lj_reference.sh's build) on one core: its JSON line."""
    proc = subprocess.run(["taskset", "-c", str(core), str(binary), str(mesh_path), str(lam), str(out)],
                          capture_output=True, text=True, check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def compare(name, lam, mesh_path: Path, reference: Path, work: Path, rerun: bool, core: int, seed=0) -> dict:
    ref_obj = reference / "out" / f"{name}_lambda_{lam}.obj"
    ref_json = json.loads((reference / "out" / f"{name}_lambda_{lam}.json").read_text())
    if rerun:  # timed again now, beside ours (the same output: the program is deterministic)
        ref_obj = work / f"theirs_{name}_lambda_{lam}.obj"
        ref_json = run_theirs(reference / "cubic_stylization", mesh_path, lam, ref_obj, core)
    V, F = read_obj(mesh_path)
    offset, scale = authors_frame(V)
    theirs_v, theirs_f = read_obj(ref_obj)
    theirs = (theirs_v * scale + offset, theirs_f)
    out = work / f"{name}_lambda_{lam}.obj"
    table = cubify_mesh.main([str(mesh_path), str(out), "--lambda", str(lam), "--overwrite"])
    ours_mesh = trimesh.load(out, process=False)
    ours = (np.asarray(ours_mesh.vertices), np.asarray(ours_mesh.faces))
    diag = metrics.bbox_diagonal((V, F))
    d_pq, d_qp, _ = metrics._nearest_distances(ours, theirs, metrics.DEFAULT_SAMPLES, seed)
    row = {
        "mesh": name, "lambda": lam, "vertices": len(V), "faces": len(F),
        "cubeness_input": metrics.mesh_cubeness((V, F)),
        "cubeness_theirs": metrics.mesh_cubeness(theirs),
        "cubeness_ours": table["cubeness_after"],
        "chamfer": float(0.5 * (d_pq.mean() + d_qp.mean()) / diag),
        "hausdorff": float(max(d_pq.max(), d_qp.max()) / diag),
        "iterations_theirs": ref_json["iterations"], "iterations_ours": table["iterations"],
        "seconds_theirs": ref_json["seconds"], "seconds_ours": table["seconds"],
        "cpu_seconds_theirs": ref_json.get("cpu_seconds"), "cpu_seconds_ours": table["cpu_seconds"],
    }
    # the same vertex in both: ours are the command's cleaned vertices (merged where OBJ
    # texture seams split them), theirs the file's v lines
    loaded = scenes.load_mesh(mesh_path, maintain_order=True)
    cleaned = cubify_mesh.clean(np.asarray(loaded.vertices, np.float64), np.asarray(loaded.faces), lam)[0]
    index = {}
    for i, p in enumerate(map(tuple, V)):
        index.setdefault(p, i)
    same = np.array([index[tuple(p)] for p in cleaned])
    row["vertex_max"] = float(np.linalg.norm(ours[0] - theirs[0][same], axis=1).max() / diag)
    row["cubeness_diff"] = row["cubeness_ours"] - row["cubeness_theirs"]
    row["within_bars"] = bool(abs(row["cubeness_diff"]) <= BARS["cubeness"] and row["chamfer"] <= BARS["chamfer"])
    return row


def markdown(rows) -> str:
    lines = ["| mesh | V | lambda | cubeness input | theirs | ours | Chamfer ours-theirs | vertex max | "
             "iterations theirs / ours | seconds theirs / ours | CPU seconds theirs / ours |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['mesh']} | {r['vertices']} | {r['lambda']} | {r['cubeness_input']:.3f} | "
            f"{r['cubeness_theirs']:.3f} | {r['cubeness_ours']:.3f} | {r['chamfer']:.5f} | {r['vertex_max']:.5f} | "
            f"{r['iterations_theirs']} / {r['iterations_ours']} | {r['seconds_theirs']:.2f} / {r['seconds_ours']:.2f} | "
            f"{r['cpu_seconds_theirs'] or float('nan'):.2f} / {r['cpu_seconds_ours']:.2f} |")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--reference", type=Path, default=ROOT / "build" / "lj_reference",
                   help="lj_reference.sh's WORK folder (its CubicStylization_Cpp/meshes and out/)")
    p.add_argument("--lambdas", nargs="+", default=["0.2", "1.0"], help="as lj_reference.sh named them")
    p.add_argument("--meshes", nargs="+", default=None, help="mesh names (default: all of the authors')")
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "lj_reference" / "lj_compare.json")
    p.add_argument("--rerun-theirs", action="store_true",
                   help="run the authors' program again right before ours (timings taken side by side)")
    p.add_argument("--core", type=int, default=0, help="the CPU core both run on")
    args = p.parse_args(argv)
    os.sched_setaffinity(0, {args.core})
    mesh_dir = args.reference / "CubicStylization_Cpp" / "meshes"
    names = args.meshes or sorted(path.stem for path in mesh_dir.glob("*.obj"))
    sphere = trimesh.creation.icosphere(subdivisions=1)
    cubify.cubify(sphere.vertices, sphere.faces, max_iters=2)  # Warp's kernels loaded before any timing
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            for lam in args.lambdas:
                rows.append(compare(name, lam, mesh_dir / f"{name}.obj", args.reference, Path(tmp),
                                    args.rerun_theirs, args.core))
                r = rows[-1]
                print(f"{name} lambda {lam}: cubeness {r['cubeness_input']:.3f} -> theirs {r['cubeness_theirs']:.4f}, "
                      f"ours {r['cubeness_ours']:.4f}; Chamfer {r['chamfer']:.5f}; "
                      f"{r['seconds_theirs']:.2f} s / {r['seconds_ours']:.2f} s "
                      f"(CPU {r['cpu_seconds_theirs'] or float('nan'):.2f} / {r['cpu_seconds_ours']:.2f})", flush=True)
    src = args.reference / "CubicStylization_Cpp"
    commit = subprocess.run(["git", "-C", str(src), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    settings = {"cpu": cpu_name(), "cores": os.cpu_count(), "authors_commit": commit,
                "theirs": "g++ -O3 -DNDEBUG, header-only libigl at the submodule's commit, on one core",
                "ours": "python -m picawarp.cubify_mesh MESH OUT --lambda L (device cpu, float64), "
                        "in a process on the same one core, BLAS on one thread",
                "timed_side_by_side": args.rerun_theirs,
                "distances": "fractions of the input's bounding-box diagonal", "bars": BARS}
    text = markdown(rows)
    print(text)
    print(f"within the bars (cubeness +-{BARS['cubeness']}, Chamfer <= {BARS['chamfer']}): "
          f"{sum(r['within_bars'] for r in rows)} of {len(rows)}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"settings": settings, "rows": rows}, indent=1) + "\n")
    args.out.with_suffix(".md").write_text(text + "\n")


if __name__ == "__main__":
    main()
