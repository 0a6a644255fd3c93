"""``python -m picawarp.extract RUN``: the surface of a trained field as a mesh file.

Evaluates sigma on a res^3 lattice over the scene box, runs Warp's marching cubes at the
threshold (default ln 2 / delta, delta = box diagonal / training samples per ray: the density
at which one training step is half opaque), and writes PLY, OBJ or GLB (by the extension) in
the dataset's world coordinates: for a run made from a mesh (``--mesh``, or the built-in
scene) the mesh's own coordinates, for a capture (transforms.json, COLMAP) the capture's, the
normalization into the scene box undone. Cavities inside solids (below-threshold bubbles no
camera outside sees) are filled first, so the mesh is the outer surface (``--keep-cavities``).
"""

from __future__ import annotations

import sys
from pathlib import Path

from picawarp import checks, files
from picawarp.cli import common
from picawarp.geometry import extraction
from picawarp.progress import bar as progress_bar
from picawarp.train.checkpoint import CHECKPOINT, load_field, resolve_device, run_normalization
from picawarp.train.renders import run_viewpoints
from picawarp.warp_ops import bridge

DEFAULT_OUT = "mesh.ply"


def build_parser() -> common.ArgumentParser:
    p = common.ArgumentParser(prog="python -m picawarp.extract", description=__doc__.split("\n\n")[0],
                           formatter_class=common.formatter)
    p.add_argument("run", help="run folder (holds checkpoint.pt and, for mesh runs, dataset/)")
    p.add_argument("--res", type=checks.positive_int, default=256, help="lattice nodes per axis (>= 2)")
    p.add_argument("--threshold", type=checks.finite_float, default=None,
                   help="density of the level set; default ln 2 / delta (see above)")
    p.add_argument("--out", default=None, help=f"mesh file (.ply, .obj, .glb); default RUN/{DEFAULT_OUT}")
    p.add_argument("--largest", action="store_true", help="keep the largest connected component only")
    p.add_argument("--keep-cavities", action="store_true",
                   help="keep the surfaces of the bubbles inside solids (by default they are filled: "
                        "no camera outside sees them, but each is an extra, inward-facing surface; a "
                        "bubble holding a training camera always stays)")
    p.add_argument("--colors", action="store_true",
                   help="vertex colours: the field's rgb seen along the inward normal")
    p.add_argument("--checkpoint", default=None, help=f"checkpoint to extract; default RUN/{CHECKPOINT}")
    p.add_argument("--chunk", type=checks.positive_int, default=extraction.DEFAULT_CHUNK,
                   help="lattice nodes per field evaluation (bounds memory)")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    return p


# ---- the command -------------------------------------------------------------------------

def output_path(args) -> Path:
    out = Path(args.out) if args.out else Path(args.run) / DEFAULT_OUT
    if out.suffix.lower().lstrip(".") not in extraction.MESH_FORMATS:
        raise checks.UserError(f"--out {out}: unknown mesh format {out.suffix!r}; use .ply, .obj or .glb")
    if out.exists() and not args.overwrite:
        raise checks.UserError(f"{out} exists; choose another --out or pass --overwrite")
    if out.is_dir():
        raise checks.UserError(f"--out {out} is a folder")
    files.check_writable(out)  # before the work, not after it
    return out


def extract_run(args) -> tuple[extraction.Extraction, Path, dict | None]:
    run = Path(args.run)
    if not run.is_dir():
        raise checks.UserError(f"run folder {run} does not exist")
    if args.res < 2:
        raise checks.UserError(f"--res {args.res}: need at least 2 nodes per axis")
    extraction.check_lattice_res(args.res)  # its memory, before any work
    out = output_path(args)
    device = resolve_device(args.device)
    trained = load_field(Path(args.checkpoint) if args.checkpoint else run / CHECKPOINT, device)
    normalization = run_normalization(run, trained.config)
    with progress_bar(total=extraction.lattice_chunks(args.res, args.chunk), desc="density",
                      unit="chunk") as bar:
        result = extraction.extract_trained(trained, args.res, args.threshold, colors=args.colors,
                                            largest=args.largest, cavities=args.keep_cavities,
                                            viewpoints=run_viewpoints(run, trained),
                                            normalization=normalization, chunk=args.chunk,
                                            device=device, progress=bar.update)
    extraction.export_mesh(result.mesh, out)
    return result, out, normalization


@common.main_wrapper
def main(argv=None):
    args = build_parser().parse_args(sys.argv[1:] if argv is None else list(argv))
    bridge.init_warp()
    result, out, normalization = extract_run(args)
    frame = "the source's own coordinates" if normalization else "scene coordinates"
    how = "given" if args.threshold is not None else "default ln2/delta"
    filled = (f"; {result.cavity_nodes_filled} lattice nodes of cavities filled (--keep-cavities "
              f"keeps them)" if result.cavity_nodes_filled else "")
    print(f"{out}: {len(result.mesh.vertices)} vertices, {len(result.mesh.faces)} faces "
          f"({frame}); threshold {result.threshold:.4g} ({how}); cubeness mesh "
          f"{result.mesh_cubeness:.4f}, field {result.field_cubeness:.4f}{filled}")
    return 0


if __name__ == "__main__":
    main()
