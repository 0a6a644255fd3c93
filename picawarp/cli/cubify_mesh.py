"""Cubic stylization of a mesh file: ``python -m picawarp.cubify_mesh IN OUT [--lambda 0.2]``.

Reads IN (PLY, OBJ, GLB, anything trimesh reads), stylizes it with :mod:`picawarp.cubify`
(Liu & Jacobson 2019) and writes OUT in the input's own coordinates, in the format of OUT's
extension (.ply, .obj, .glb). Prints the metrics (cubeness before and after, Chamfer and
Hausdorff distance to the input in units of its bounding-box diagonal, volume ratio,
iterations, seconds) and writes them as JSON beside OUT (OUT with .json) or to --metrics.

An OBJ's vertices are its v lines, in order (one texture coordinate each: along texture seams,
one of the vertex's). Vertices at exactly the same position are merged first (GLB files split
vertices along texture seams, which would tear the surface apart), and vertices of no face are
dropped; OUT keeps the input's colours and texture coordinates only where neither happened.
One vertex is held, the first corner of the first face, and the result turns freely about it,
as in Liu & Jacobson's code (HTDerekLiu/CubicStylization_Cpp; docs/stylization.md has the
comparison); --keep-centroid moves the result so that its area-weighted centroid is the
input's. Per-vertex lambda: --lambda-file (one number per input vertex: .npy or text) or
--lambda-attribute (a PLY vertex property), in the input's vertex order.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from picawarp import checks, files
from picawarp.checks import UserError
from picawarp.cli import common
from picawarp.data import scenes
from picawarp.progress import bar as progress_bar

FORMATS = {".ply": "ply", ".obj": "obj", ".glb": "glb"}


def axes_rotation(text):
    """argparse type: "rx ry rz" in degrees -> 3x3 rotation (about x, then y, then z)."""
    import argparse

    from picawarp.stylize.cubify import rotation_from_degrees

    parts = text.replace(",", " ").split()
    try:
        angles = [float(p) for p in parts]
    except ValueError:
        angles = []
    if len(angles) != 3 or not all(np.isfinite(angles)):
        raise argparse.ArgumentTypeError(f"{text!r} is not three angles in degrees, like \"0 0 45\"")
    return rotation_from_degrees(*angles)


def device_name(text):
    import argparse

    if text == "cpu" or text == "cuda" or (text.startswith("cuda:") and text[5:].isdigit()):
        return text
    raise argparse.ArgumentTypeError(f"{text!r} is not a device: cpu, cuda or cuda:N")


def parse_args(argv):
    from picawarp.stylize.cubify import DEFAULT_LAMBDA, DEFAULT_MAX_ITERS, DEFAULT_TOL

    p = common.ArgumentParser(prog="python -m picawarp.cubify_mesh", formatter_class=common.formatter,
                           description="Cubic stylization of a mesh (Liu & Jacobson 2019).")
    p.add_argument("input", metavar="IN", type=Path, help="mesh to stylize")
    p.add_argument("output", metavar="OUT", type=Path, help="stylized mesh: .ply, .obj or .glb")
    p.add_argument("--lambda", dest="lam", type=checks.nonnegative_float, default=None,
                   help=f"cubeness weight on the mesh scaled to a unit box (default {DEFAULT_LAMBDA})")
    per_vertex = p.add_mutually_exclusive_group()
    per_vertex.add_argument("--lambda-file", type=Path, default=None,
                            help="per-vertex lambda, one number per input vertex (.npy or text)")
    per_vertex.add_argument("--lambda-attribute", default=None, metavar="NAME",
                            help="per-vertex lambda from this PLY vertex property")
    p.add_argument("--iters", type=checks.positive_int, default=DEFAULT_MAX_ITERS,
                   help="most local-global iterations")
    p.add_argument("--tol", type=checks.positive_float, default=DEFAULT_TOL,
                   help="stop when max|U - U_prev| <= tol * max|U - V|")
    p.add_argument("--axes-rotation", type=axes_rotation, default=None, metavar='"RX RY RZ"',
                   help="turn the cube's axes by these angles in degrees (about x, then y, then z)")
    p.add_argument("--keep-centroid", action="store_true",
                   help="move the result so that its area-weighted centroid stays where the input's was "
                        "(default: the first vertex of the first face stays, as in Liu & Jacobson's code)")
    p.add_argument("--device", type=device_name, default="cpu", help="Warp device of the local step")
    p.add_argument("--metrics", type=Path, default=None, help="metrics JSON (default: OUT with .json)")
    p.add_argument("--overwrite", action="store_true", help="replace OUT and the metrics file")
    args = p.parse_args(argv)
    if args.lam is not None and (args.lambda_file or args.lambda_attribute):
        raise UserError("give --lambda or a per-vertex lambda (--lambda-file, --lambda-attribute), not both")
    if args.lam is None:
        args.lam = DEFAULT_LAMBDA
    return args


def _one_line(e: Exception) -> str:
    return " ".join(str(e).split()) or type(e).__name__


# ---- input ---------------------------------------------------------------------------------

def check_outputs(args) -> Path:
    """Refuse an unknown OUT extension or existing files; return the metrics path."""
    suffix = args.output.suffix.lower()
    if suffix not in FORMATS:
        raise UserError(f"can't write {args.output}: unknown extension {suffix or '(none)'!r}; "
                        f"use one of {', '.join(FORMATS)}")
    metrics_path = args.metrics or args.output.with_suffix(".json")
    if metrics_path.resolve() == args.output.resolve():
        raise UserError(f"the metrics file and OUT are the same file: {metrics_path}")
    for path in (args.output, metrics_path):
        if path.exists() and not args.overwrite:
            raise UserError(f"{path} exists; choose another OUT or pass --overwrite")
        files.check_writable(path)  # before the stylization, not after it
    return metrics_path


def _lambda_from_file(path: Path) -> np.ndarray:
    if not path.is_file():
        raise UserError(f"can't read {path}: no such file")
    try:
        return np.load(path) if path.suffix == ".npy" else np.loadtxt(path)
    except Exception as e:
        raise UserError(f"can't read lambda values from {path}: {_one_line(e)}") from None


def _lambda_from_attribute(mesh, name: str, path: Path) -> np.ndarray:
    """A vertex property: trimesh's vertex_attributes, else the raw PLY vertex element."""
    values = getattr(mesh, "vertex_attributes", {}).get(name)
    raw = mesh.metadata.get("_ply_raw", {}).get("vertex", {}).get("data")
    if values is None and raw is not None and name in (raw.dtype.names or ()):
        values = raw[name]
    if values is None:
        raise UserError(f"{path} has no vertex attribute {name!r}")
    return values


def per_vertex_lambda(args, mesh) -> np.ndarray | float:
    """lambda as a number, or an array over the input's vertices (checked: finite, >= 0)."""
    if args.lambda_file is not None:
        source, values = str(args.lambda_file), _lambda_from_file(args.lambda_file)
    elif args.lambda_attribute is not None:
        source = f"vertex attribute {args.lambda_attribute!r}"
        values = _lambda_from_attribute(mesh, args.lambda_attribute, args.input)
    else:
        if args.lam is not None:
            checks.check_lambda(args.lam)
        return args.lam
    values = np.asarray(values, dtype=np.float64).reshape(-1)
    n = len(mesh.vertices)
    if values.size != n:
        raise UserError(f"{source} has {values.size} values; the mesh has {n} vertices")
    if not np.all(np.isfinite(values)) or values.min() < 0 or values.max() > checks.MAX_LAMBDA:
        raise UserError(f"{source} holds lambda values that are negative, not finite or above "
                        f"{checks.MAX_LAMBDA:g}")
    return values


def clean(vertices, faces, lam):
    """Merge vertices at the same position, drop vertices of no face (lambda follows):
    (vertices, faces, lambda, notes, the index in the input of each vertex kept)."""
    _, first, inverse = np.unique(vertices, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)  # keep the input's order of first occurrences
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    keep = first[order]
    faces = rank[inverse.reshape(-1)][faces]
    used = np.unique(faces)
    remap = np.full(len(keep), -1)
    remap[used] = np.arange(len(used))
    keep = keep[used]
    notes = []
    if len(first) < len(vertices):
        notes.append(f"merged {len(vertices) - len(first)} duplicate vertices")
    if len(used) < len(first):
        notes.append(f"dropped {len(first) - len(used)} vertices of no face")
    lam = lam[keep] if isinstance(lam, np.ndarray) else lam
    return vertices[keep], remap[faces], lam, notes, keep


# ---- main ----------------------------------------------------------------------------------

def cubify_mesh(args, vertices, faces, lam, start_ids=None):
    """Run the stylization with a progress bar; MeshError becomes a one-line UserError."""
    from picawarp.stylize.cubify import MeshError, check_mesh, cubify
    from picawarp.warp_ops import bridge

    try:
        check_mesh(vertices, faces)
    except MeshError as e:
        raise UserError(f"{args.input}: {e}") from None
    if args.device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available() or not bridge.cuda_available():
            raise UserError(f"--device {args.device}: CUDA is not available here")
    bridge.init_warp()  # before the bar: Warp's own start-up notes would break its line
    bar = progress_bar(total=args.iters, desc="cubify", unit="it")

    def progress(it, energy, displacement, admm):
        bar.update(1)
        bar.set_postfix(energy=f"{energy:.6g}", disp=f"{displacement:.2e}", admm=f"{admm:.1f}", refresh=False)

    try:
        return cubify(vertices, faces, lam, max_iters=args.iters, tol=args.tol,
                      axes_rotation=args.axes_rotation, keep_centroid=args.keep_centroid, device=args.device,
                      start_ids=start_ids, callback=progress)
    except MeshError as e:
        raise UserError(f"{args.input}: {e}") from None
    finally:
        bar.close()


def report(args, cleaned, result) -> dict:
    from picawarp.geometry import metrics

    stylized = (result.vertices, result.faces)
    shape = metrics.shape_report(stylized, cleaned)
    if args.axes_rotation is not None:  # cubeness is measured along the cube's axes
        to_frame = lambda mesh: (mesh[0] @ args.axes_rotation, mesh[1])  # noqa: E731
        shape["cubeness"] = metrics.mesh_cubeness(to_frame(stylized))
        shape["reference_cubeness"] = metrics.mesh_cubeness(to_frame(cleaned))
    return {
        "input": str(args.input),
        "output": str(args.output),
        "lambda": args.lam if args.lambda_file is None and args.lambda_attribute is None else "per-vertex",
        "cubeness_before": shape["reference_cubeness"],
        "cubeness_after": shape["cubeness"],
        "cubeness_axes": "rotated (--axes-rotation)" if args.axes_rotation is not None else "x, y, z",
        "chamfer": shape["chamfer"],
        "hausdorff": shape["hausdorff"],
        "volume_ratio": shape["volume_ratio"],
        "area_ratio": shape["area_ratio"],
        "watertight": shape["watertight"],
        "iterations": result.iterations,
        "converged": result.converged,
        "final_displacement": result.displacements[-1],
        "initial_energy": result.initial_energy,
        "final_energy": result.energies[-1],
        "seconds": result.seconds,
        "cpu_seconds": result.cpu_seconds,
        "vertices": len(result.vertices),
        "faces": len(result.faces),
        "device": args.device,
        "keep_centroid": args.keep_centroid,
        "pinned_vertices": int(len(result.pins)),
        "distance_unit": shape["distance_unit"],
    }


def write_mesh(path: Path, vertices, faces, visual=None) -> None:
    import trimesh

    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
    if visual is not None:
        mesh.visual = visual
    with files.atomic_path(path) as tmp:
        mesh.export(tmp, file_type=FORMATS[path.suffix.lower()])


def main(argv=None):
    from picawarp.stylize.cubify import oriented_faces

    args = parse_args(argv)
    metrics_path = check_outputs(args)
    mesh = scenes.load_mesh(args.input, maintain_order=True)
    lam = per_vertex_lambda(args, mesh)
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    vertices, faces, lam, notes, kept = clean(vertices, faces, lam)
    same_vertices = not notes  # the file's vertex (and face) colours still fit
    if (repeats := len(faces) - len(np.unique(np.sort(faces, axis=1), axis=0))):
        notes.append(f"{repeats} faces repeat others (the same three vertices): each copy counts")
    oriented = oriented_faces(vertices, faces)
    if (flipped := int(np.sum(np.any(oriented != faces, axis=1)))):
        notes.append(f"reversed {flipped} faces wound against their neighbours (or inward)")
    for note in notes:
        print(f"note: {note}", file=sys.stderr)
    # the faces as read: the one vertex pinned is the first corner of the first face, as there
    result = cubify_mesh(args, vertices, faces, lam, kept)
    write_mesh(args.output, result.vertices, result.faces, mesh.visual if same_vertices else None)
    table = report(args, (vertices, faces), result)
    with files.atomic_path(metrics_path) as tmp:
        tmp.write_text(json.dumps(table, indent=2) + "\n")
    print(f"cubeness {table['cubeness_before']:.4f} -> {table['cubeness_after']:.4f}, "
          f"Chamfer {table['chamfer']:.4g}, Hausdorff {table['hausdorff']:.4g} (of the diagonal), "
          f"volume ratio " + ("-" if table["volume_ratio"] is None else f"{table['volume_ratio']:.4f}"))
    print(f"{table['iterations']} iterations ({'converged' if result.converged else 'not converged'}), "
          f"{table['seconds']:.2f} s; wrote {args.output} and {metrics_path}")
    return table


run = common.main_wrapper(main)

if __name__ == "__main__":
    run()
