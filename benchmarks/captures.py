"""Captures of an object with its surroundings, never masked, each trained on the same budget:
Blender's room (``benchmarks/blender/room_capture.py``) read as a nerfstudio, a COLMAP and an
instant-NGP capture, and ``picawarp.data.room``'s scene for comparison.

    python benchmarks/captures.py [--capture DIR] [--captures nerfstudio colmap instant-ngp room]
        [--bounds object reader] [--seconds 180] [--device cpu|cuda] [--field auto|hash|mlp]
        [--out DIR]

1. The captures: DIR (default ``benchmarks/results/blender_room/capture``) as
   ``room_capture.py`` leaves it (``captures.json`` names each capture's ``--data``, the
   object's box, the table top and the object's mesh in that capture's frame); ``room``:
   ``room.room_dataset`` at ``--room-res`` px (100 training and 20 test views; made in
   OUT/room_data where absent).
2. Each capture's stage 1 trains with the default run's settings (the background model on: the
   photos have no alpha; ``--stage2 off``) for ``--seconds``, through ``background.train``: on
   the CPU, of the process's CPU time with torch on one thread (other work on the machine takes
   no steps from a run); on CUDA, of wall time. The first step (Warp's kernels compiled) is not
   counted. Two bounds of the object:

   * ``object``: ``--capture-box`` the object's bounding box in the capture's frame, and
     ``--box`` that bound in scene units grown by 0.25 (the reader's margin), its floor 0.01
     above the table top (as ``room``'s box: no table in it);
   * ``reader``: neither: the bound the reader picks by itself (without masks and with the
     background model: what the cameras look at, for nerfstudio and COLMAP; instant-NGP's unit
     cube, for instant-NGP).

   ``room`` has its own box, the object's (an ``object`` bound).
3. Of each run: test PSNR over the held-out frames (nerfstudio's interval split: every 8th
   frame; ``room``: its test split), and over the test pixels whose rays meet the object's box;
   the seconds trained and steps; the occupied share of its occupancy grid (over its scene box);
   floaters and the Chamfer distance (over the object's bounding-box diagonal) of the surface
   extracted in the object's box against the object's mesh (``background.geometry``), and of
   the two surfaces' parts more than 0.02 of the object's half-size above the table top's plane
   (the box is axis-aligned in the capture's frame: where that frame tilts the table, as
   colmap2nerf's does by a few degrees, part of the table top is inside the box). The object's
   box of a run: the ``object`` bound's scene box, in that run's scene coordinates.

Writes OUT/captures.json (every run's record, appended to as runs finish), OUT/captures.csv, and
prints the table (Markdown).
"""

from __future__ import annotations

import argparse
import csv
import datetime
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import background  # noqa: E402  (benchmarks/background.py: train, test_psnr, geometry)
from picawarp.data import captures, room, scenes  # noqa: E402
from picawarp.data.captures import MARGIN  # noqa: E402

BLENDER_CAPTURES = ("nerfstudio", "colmap", "instant-ngp")
CAPTURES = (*BLENDER_CAPTURES, "room")
BOUNDS = ("object", "reader")
BOX_GAP = 0.01  # the scene box's floor above the table top, in the object's half-sizes
CROP_GAP = 0.02  # the Chamfer crop's plane above the table top, in the object's half-sizes
WRITER = Path(__file__).resolve().parent / "blender" / "write_captures.py"


def object_scene_box(entry: dict, normalization: dict) -> tuple:
    """The object's scene box in scene coordinates (x_scene = s (x - offset)): its bound in the
    capture's frame grown by MARGIN of its half-size, the floor BOX_GAP of it above the table top
    (the table top's height along +z in the capture's frame: its up is near +z in all three)."""
    lo, hi = (np.asarray(c, np.float64) for c in entry["object_box"])
    half = 0.5 * float(np.max(hi - lo))
    lo, hi = lo - MARGIN * half, hi + MARGIN * half
    lo[2] = entry["table_top"]["point"][2] + BOX_GAP * half
    s, offset = normalization["scale"], np.asarray(normalization["offset"])
    return tuple(map(tuple, np.stack([s * (lo - offset), s * (hi - offset)]).tolist()))


def above_plane(point, up, gap: float):
    """A crop (``background.geometry``): the faces of a mesh whose three vertices lie more than
    ``gap`` above the plane through ``point`` with normal ``up``; None where none does."""
    point, up = np.asarray(point, np.float64), np.asarray(up, np.float64)

    def crop(mesh):
        height = (np.asarray(mesh.vertices) - point) @ up
        keep = np.nonzero((height[np.asarray(mesh.faces)] > gap).all(1))[0]
        return mesh.submesh([keep], append=True) if len(keep) else None
    return crop


def above_table(entry: dict, normalization: dict):
    """The crop above the table top plane (in scene coordinates) by CROP_GAP of the object's
    half-size: what of the table is inside the object's box (all of the table top where the
    capture's frame tilts it against the box) is left out."""
    lo, hi = (np.asarray(c, np.float64) for c in entry["object_box"])
    s, offset = normalization["scale"], np.asarray(normalization["offset"])
    point = s * (np.asarray(entry["table_top"]["point"]) - offset)
    return above_plane(point, entry["table_top"]["up"], CROP_GAP * s * 0.5 * float(np.max(hi - lo)))


def scene_mesh(entry: dict, folder: Path, normalization: dict):
    """The object's mesh in scene coordinates."""
    mesh = scenes.load_mesh(folder / entry["object_mesh"])
    mesh.vertices = normalization["scale"] * (np.asarray(mesh.vertices) - np.asarray(normalization["offset"]))
    return mesh


def blender_run(name: str, bound: str, folder: Path, entry: dict, args, device, clock) -> dict:
    """Train and measure one Blender capture with one bound."""
    data = folder / entry["data"]
    capture_box = sum(entry["object_box"], []) if bound == "object" else None
    # the normalization this bound gives, and the object's box in its scene coordinates
    split = captures.load_split(data, "train", object_box=capture_box, background_model="on")
    object_norm = (split.normalization if bound == "object" else
                   captures.load_split(data, "train", object_box=sum(entry["object_box"], []),
                                       background_model="on").normalization)
    object_box = object_scene_box(entry, split.normalization)
    settings = {"capture_box": capture_box} if capture_box else {}
    if args.field != "auto":
        settings["field"] = args.field
    box = object_box if bound == "object" else None
    trainer, record = background.train(f"{name}/{bound}", data, args.seconds,
                                       args.out / f"run_{name}_{bound}", object_box, settings, box,
                                       device, clock)
    obj = scene_mesh(entry, folder, split.normalization)
    crop = above_table(entry, split.normalization)
    record.update(background.geometry(trainer, obj, object_box, crop), capture=name, bound=bound,
                  data=str(data), normalized_by=split.capture["normalized_by"],
                  normalization=split.normalization, object_scene_box=[list(c) for c in object_box],
                  object_scale_ratio=split.normalization["scale"] / object_norm["scale"],
                  train_views=len(split), width=split.W, height=split.H)
    return record


def room_run(args, device, clock) -> dict:
    data = args.out / "room_data"
    if not (data / "transforms_train.json").exists():
        room.room_dataset(data, res=args.room_res, overwrite=True)
    meta = json.loads((data / "transforms_train.json").read_text())
    box = tuple(map(tuple, meta["picawarp_box"]))
    settings = {} if args.field == "auto" else {"field": args.field}
    trainer, record = background.train("room", data, args.seconds, args.out / "run_room", box,
                                       settings, None, device, clock)
    obj = scenes.load_mesh(data / scenes.SCENE_MESH_FILE)
    lo, hi = obj.bounds
    table_top = (0.0, 0.0, float(lo[2]) - room.TABLE_GAP)
    crop = above_plane(table_top, (0.0, 0.0, 1.0), CROP_GAP * 0.5 * float(np.max(hi - lo)))
    record.update(background.geometry(trainer, obj, box, crop), capture="room", bound="object",
                  data=str(data), train_views=int(trainer.train.images.shape[0]),
                  width=args.room_res, height=args.room_res)
    return record


def table(runs: list, seconds: float, clock_name: str) -> str:
    lines = [f"| capture | bound | steps in {seconds:g} s ({clock_name}) | test PSNR | test PSNR, "
             "rays meeting the object box | occupied (its grid) | floaters (object box) | "
             "Chamfer / diagonal | the same above the table |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    percent = lambda v: "n/a" if v is None else f"{100 * v:.2f}%"  # noqa: E731
    for r in runs:
        occupied = "n/a" if r["occupied"] is None else f"{100 * r['occupied']:.1f}%"
        lines.append(f"| {r['capture']} | {r['bound']} | {r['iterations']} | {r['test_psnr']:.2f} dB | "
                     f"{r['object_rays_psnr']:.2f} dB | {occupied} | {100 * r['floaters']:.2f}% | "
                     f"{percent(r.get('chamfer'))} | {percent(r.get('chamfer_cropped'))} |")
    return "\n".join(lines)


CSV_KEYS = ("capture", "bound", "iterations", "train_seconds", "wall_seconds", "test_psnr",
            "object_rays_psnr", "occupied", "floaters", "chamfer", "chamfer_cropped",
            "normalized_by", "train_views",
            "width", "height")


def device_name(device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
        model = next(line.split(":", 1)[1].strip() for line in out.splitlines()
                     if line.startswith("Model name"))
    except (OSError, StopIteration):
        model = platform.processor() or platform.machine()
    return f"{model}, {os.cpu_count()} cores"


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--capture", type=Path, default=Path("benchmarks/results/blender_room/capture"),
                   help="room_capture.py's folder")
    p.add_argument("--captures", nargs="+", default=list(CAPTURES), choices=CAPTURES)
    p.add_argument("--bounds", nargs="+", default=list(BOUNDS), choices=BOUNDS)
    p.add_argument("--seconds", type=float, default=180, help="each run's training seconds")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--field", default="auto", choices=["auto", "hash", "mlp"])
    p.add_argument("--room-res", type=int, default=64)
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/captures"))
    args = p.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    device = torch.device(args.device)
    if device.type == "cuda":
        from picawarp.warp_ops import bridge
        bridge.init_warp()
        clock, clock_name = time.perf_counter, "wall"
    else:
        torch.set_num_threads(1)
        clock, clock_name = time.process_time, "CPU"
    index = None
    if any(c in BLENDER_CAPTURES for c in args.captures):
        if not (args.capture / "captures.json").exists():
            if not (args.capture / "renders.json").exists():
                raise SystemExit(f"error: {args.capture}: no renders; make them with `blender -b "
                                 "--factory-startup -P benchmarks/blender/room_capture.py -- --out "
                                 f"{args.capture}`")
            subprocess.run([sys.executable, str(WRITER), str(args.capture)], check=True)
        index = json.loads((args.capture / "captures.json").read_text())["captures"]
    results = {"command": " ".join(sys.argv), "date": datetime.date.today().isoformat(),
               "device": device_name(device), "torch": torch.__version__, "clock": clock_name,
               "seconds": args.seconds, "field": args.field, "capture": str(args.capture),
               "runs": []}
    for name in args.captures:
        for bound in (args.bounds if name != "room" else ["object"]):
            if name == "room" and "object" not in args.bounds:
                continue
            load = os.getloadavg()[0]
            if name == "room":
                record = room_run(args, device, clock)
            else:
                record = blender_run(name, bound, args.capture, index[name], args, device, clock)
            record.update(load_before=load, load_after=os.getloadavg()[0])
            results["runs"].append(record)
            print(f"{name}/{bound}: {record['test_psnr']:.2f} dB, {record['iterations']} steps",
                  file=sys.stderr, flush=True)
            (args.out / "captures.json").write_text(json.dumps(results, indent=2) + "\n")
    with open(args.out / "captures.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_KEYS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(results["runs"])
    print(table(results["runs"], args.seconds, clock_name))


if __name__ == "__main__":
    main()
