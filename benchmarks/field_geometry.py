"""Stage-1 geometry of trained runs: the extracted surface against the source mesh.

    python benchmarks/field_geometry.py RUN_A RUN_B ... [--res 192] [--out results.json]

Each run's final field (a stage-1 run: ``--stage2 off``) is extracted as ``python -m
picawarp.extract`` does (its default threshold, cavities filled unless ``--keep-cavities``) on
a ``--res`` lattice, and compared with the mesh its dataset was rendered from (the dataset's
``scene_mesh.ply``, in the run's world coordinates): Chamfer and Hausdorff distance in units of
the source's bounding-box diagonal, area and volume ratios, connected components. Prints a
table and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's picawarp

from picawarp.geometry import extraction, metrics  # noqa: E402
from picawarp.nerf.hash_field import HashField  # noqa: E402
from picawarp.train import report  # noqa: E402
from picawarp.train.checkpoint import CHECKPOINT, load_field, run_dataset, run_normalization  # noqa: E402
from picawarp.train.renders import run_viewpoints  # noqa: E402


def measure(run: Path, res: int, samples: int, keep_cavities: bool = False) -> dict:
    trained = load_field(run / CHECKPOINT)
    cfg = trained.config
    normalization = run_normalization(run, cfg)
    reference, source = report.reference_mesh(None, run_dataset(run, cfg), normalization, cfg)
    if reference is None:
        raise SystemExit(f"{run}: its dataset names no source mesh (scene_mesh.ply)")
    result = extraction.extract_trained(trained, res, cavities=keep_cavities,
                                        viewpoints=run_viewpoints(run, trained),
                                        normalization=normalization)
    metrics_json = json.loads((run / "metrics.json").read_text())
    components, largest = metrics.connected_components(result.mesh)
    field = "hash" if isinstance(trained.field, HashField) else "mlp"
    return {"run": str(run), "field": field, "reference": source,
            "test_psnr": metrics_json.get("test_psnr"), "iterations": metrics_json.get("iterations"),
            "train_seconds": metrics_json.get("train_seconds"), "res": res,
            "threshold": result.threshold, "cavities_kept": keep_cavities,
            "cavity_nodes_filled": result.cavity_nodes_filled, "components": components,
            "largest_component": largest, **report.compare_shapes(result.mesh, reference, samples)}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--res", type=int, default=192, help="extraction lattice per axis")
    p.add_argument("--samples", type=int, default=100_000, help="surface samples per mesh")
    p.add_argument("--keep-cavities", action="store_true",
                   help="extract as picawarp.extract --keep-cavities (the bubbles inside solids kept)")
    p.add_argument("--out", type=Path, help="JSON results")
    args = p.parse_args(argv)
    rows = [measure(run, args.res, args.samples, args.keep_cavities) for run in args.runs]
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"argv": sys.argv[1:], "results": rows}, indent=2))
    print("| run | field | steps | train s | test PSNR | Chamfer | Hausdorff | area ratio | "
          "volume ratio | components |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['run']} | {r['field']} | {r['iterations']} | {r['train_seconds']:.0f} | "
              f"{r['test_psnr']:.2f} | {r['chamfer']:.4f} | {r['hausdorff']:.4f} | "
              f"{r['area_ratio']:.3f} | {r['volume_ratio']:.3f} | {r['components']} |")


if __name__ == "__main__":
    main()
