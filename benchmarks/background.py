"""A capture without masks (an object on a table in a room, ``picawarp.data.room``) trained with
and without a background model on an equal CPU budget.

    python benchmarks/background.py [--seconds 180] [--res 64] [--variants ...] [--out DIR]

1. ``room.room_dataset``: the built-in scene on a table in a tiled room, RGB images without
   alpha (--res px, 100 training, 20 test views), cameras inside the room around the object;
   the scene box is the object's bounds grown by 0.25, its floor just above the table top.
2. Each variant trains stage 1 (the default run's settings, ``picawarp.train.trainer``) for
   ``--seconds`` of the process's own CPU time, torch on one thread (so that other work on the
   machine takes steps from no variant), the learning rate following that budget as
   ``--max-seconds`` does; the first step (Warp's kernels compiled) is not counted:
   * ``masks``: the reference, the capture with masks: the object alone from the same
     cameras, with alpha (on white, what the default run trains on);
   * ``off``: no background model: everything the cameras see is density in the object's box;
   * ``room-box``: no background model, the scene box the whole room (what a box fitted to a
     capture's sparse points gives: instant-NGP's choice, a box around everything);
   * ``directional``: the background a colour of the view direction (an environment map);
   * ``field``: the background model's field of contracted space, sampled beyond the box
     (``background_samples`` K, 24 by default; ``field-K`` for another K; ``field-view``: its
     colour view-dependent).
3. Of each run: test PSNR (all test views, the run's own renderer; and over the pixels whose
   rays meet the object's box, which a box alone can explain); the occupied share of its
   occupancy grid (over its own box); floaters: the share of the object box's volume (a 64^3
   lattice) dense (sigma above the extraction threshold) and more than 2 lattice steps outside
   the object; Chamfer (over the object's bounding-box diagonal, ``geometry.metrics``) of the
   surface extracted in the object box (128^3, threshold ln 2 / delta of the object box, every
   run alike) against the object's mesh.

Writes OUT/background.json, each run's checkpoint and OUT/views.png (test views 0 and 5: the
photo | each variant), and prints a table (Markdown).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from picawarp.data import images, room, scenes  # noqa: E402
from picawarp.geometry import extraction, metrics  # noqa: E402
from picawarp.train.checkpoint import load_field  # noqa: E402
from picawarp.train.config import TrainConfig  # noqa: E402
from picawarp.train.run import UNCAPPED_ITERS, load_views  # noqa: E402
from picawarp.train.trainer import Trainer  # noqa: E402
from picawarp.warp_ops import ops  # noqa: E402
from picawarp.warp_ops.meshes import closest_point_lattices  # noqa: E402

VARIANTS = ("masks", "off", "room-box", "directional", "field")
ROOM_BOX = [-room.ROOM_HALF, -room.ROOM_HALF, room.FLOOR,
            room.ROOM_HALF, room.ROOM_HALF, room.CEILING]
EXTRACT_RES, FLOATER_RES, FLOATER_STEPS = 128, 64, 2
CPU = torch.device("cpu")


def variant_settings(name: str) -> tuple[dict, tuple | None]:
    """(the run's settings, its scene box: None for the dataset's) of a variant."""
    if name in ("off", "masks"):
        return {"background_model": "off"}, None
    if name == "room-box":
        return {"background_model": "off"}, (tuple(ROOM_BOX[:3]), tuple(ROOM_BOX[3:]))
    if name == "directional":
        return {"background_model": "on", "background_kind": "directional"}, None
    if name == "field":
        return {"background_model": "on", "background_kind": "field"}, None
    if name == "field-view":
        return {"background_model": "on", "background_kind": "field",
                "background_view_dependent": True}, None
    if name.startswith("field-"):
        return {"background_model": "on", "background_kind": "field",
                "background_samples": int(name.split("-", 1)[1])}, None
    raise SystemExit(f"unknown variant {name!r} (known: {', '.join(VARIANTS)}, field-K)")


def test_psnr(trainer, data: Path, object_box) -> tuple[list, float]:
    """(PSNR of each test view, PSNR over the test pixels whose rays meet ``object_box``), the
    views rendered by the trainer's own renderer (on its device)."""
    device = trainer.device
    test, _ = load_views(data, "test", trainer.cfg, device)
    psnrs, errors = [], []
    box = torch.tensor(object_box, dtype=torch.float32, device=device)
    for i in range(len(test)):
        with torch.no_grad():
            error = ((trainer.render(test, i).color - test.images[i]) ** 2).mean(-1)
        psnrs.append(metrics.psnr_from_mse(float(error.mean())))
        v, u = torch.meshgrid(torch.arange(test.height, device=device),
                              torch.arange(test.width, device=device), indexing="ij")
        pixels = torch.stack([u.flatten(), v.flatten()], -1).float() + 0.5
        cam = torch.zeros(pixels.shape[0], dtype=torch.int32, device=device)
        hit = ops.camera_rays(test.c2w[i:i + 1], test.intrinsics[i:i + 1], cam, pixels, box).hit
        errors.append(error.reshape(-1)[hit])
    return psnrs, metrics.psnr_from_mse(float(torch.cat(errors).mean()))


def train(name: str, data: Path, seconds: float, run_dir: Path, object_box, settings=None,
          box=None, device=CPU, clock=time.process_time):
    """The trainer of variant ``name`` (``settings`` and scene ``box``: the variant's, where not
    given; None: the dataset's box) after ``seconds`` of ``clock`` (the process's CPU time; on
    CUDA, time.perf_counter: wall time, the queue waited for every 25 steps), and its record."""
    if settings is None:
        settings, box = variant_settings(name)
    cfg = TrainConfig(data=str(data), stage2="off", device=device.type, iters=UNCAPPED_ITERS,
                      max_seconds=seconds, val_every=0, turntable_frames=0, **settings)
    views, split = load_views(data, "train", cfg, device)
    box = box or tuple(map(tuple, split.box.tolist()))
    trainer = Trainer(cfg, views, box, device)
    trainer.train_step().item()  # the warm-up: Warp's kernels compiled (a cold cache), not counted
    cpu0, wall0 = clock(), time.perf_counter()
    while not trainer.stage_done():
        loss = trainer.train_step()
        if trainer.step % 25 == 0:
            if not torch.isfinite(loss):  # (waits for the step)
                raise RuntimeError(f"{name}: the loss became non-finite by step {trainer.step}")
            trainer.check_not_empty()
        trainer.train_seconds = clock() - cpu0
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    wall = time.perf_counter() - wall0
    run_dir.mkdir(parents=True, exist_ok=True)
    trainer.save(run_dir / "checkpoint.pt")
    psnrs, object_psnr = test_psnr(trainer, data, object_box)
    record = {"test_psnr": float(np.mean(psnrs)), "test_psnr_per_view": psnrs,
              "object_rays_psnr": object_psnr,
              "iterations": trainer.step, "train_seconds": trainer.train_seconds,
              "clock": "process CPU time" if clock is time.process_time else "wall time",
              "wall_seconds": wall, "scene_box": [list(box[0]), list(box[1])],
              "background_model": trainer.cfg.background_model,
              "background_kind": trainer.cfg.background_kind,
              "background_samples": trainer.cfg.background_samples,
              "background_view_dependent": trainer.cfg.background_view_dependent,
              "occupied": trainer.grid.occupied_fraction() if trainer.grid is not None else None}
    return trainer, record


def floaters(sigma_fn, box, threshold: float, obj, device=CPU) -> float:
    """The share of ``box``'s FLOATER_RES^3 lattice that is dense (sigma > threshold) and more
    than FLOATER_STEPS lattice steps outside the object ``obj``."""
    lattice = extraction.density_lattice(sigma_fn, box, FLOATER_RES, device=device).cpu()
    distance, _ = closest_point_lattices(obj.vertices, obj.faces, box, FLOATER_RES, winding=True,
                                         device="cpu")
    step = float(np.max(extraction.lattice_spacing(box, FLOATER_RES)))
    dense = lattice > threshold
    return float((dense & (distance > FLOATER_STEPS * step)).float().mean())


def geometry(trainer, obj, box, crop=None) -> dict:
    """Floaters and Chamfer of the trained field in the object's ``box``; with ``crop`` (a mesh
    -> the part of it kept, or None where nothing is), also ``chamfer_cropped``: the Chamfer
    distance of the two meshes' cropped parts."""
    threshold = extraction.default_threshold(box, trainer.cfg.samples)
    field = trainer.field.eval()
    out = {"threshold": threshold}
    with torch.no_grad():
        out["floaters"] = floaters(field.sigma, box, threshold, obj, trainer.device)
        try:
            ext = extraction.extract_mesh(field.sigma, box, threshold, EXTRACT_RES,
                                          device=trainer.device)
            out["chamfer"] = metrics.chamfer_distance(ext.mesh, obj)
            out["mesh_faces"] = int(len(ext.mesh.faces))
        except Exception as e:  # an empty level set
            out["chamfer"], out["extract_error"] = None, f"{type(e).__name__}: {e}"
            ext = None
    if crop is not None:
        parts = (crop(ext.mesh), crop(obj)) if ext is not None else (None, None)
        out["chamfer_cropped"] = (metrics.chamfer_distance(*parts) if None not in parts
                                  else None)
    return out


def pictures(out: Path, data: Path, names: list, views=(0, 5), scale: int = 3) -> Path:
    """OUT/views.png: test views ``views``, each a row: the photo | each variant's render (from
    its saved checkpoint), enlarged ``scale`` times."""
    test, _ = load_views(data, "test", TrainConfig(background_model="on"), CPU)
    rows = []
    for i in views:
        panels = [test.images[i].numpy()]
        for name in names:
            trained = load_field(out / f"run_{name}" / "checkpoint.pt", CPU)
            with torch.no_grad():
                panels.append(trained.render(test.c2w[i], test.intrinsics[i], test.height,
                                             test.width).color.numpy())
        rows.append(images.side_by_side(*[np.kron(p, np.ones((scale, scale, 1))) for p in panels]))
    gap = np.full((2, rows[0].shape[1], 3), 255, np.uint8)
    picture = np.concatenate([x for row in rows for x in (row, gap)][:-1])
    images.write_png(out / "views.png", picture)
    return out / "views.png"


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=180, help="each run's CPU seconds")
    p.add_argument("--res", type=int, default=64)
    p.add_argument("--variants", nargs="+", default=list(VARIANTS))
    p.add_argument("--data", default=None,
                   help="the room dataset (default OUT/data, made if absent)")
    p.add_argument("--out", default="benchmarks/results/background")
    p.add_argument("--pictures-only", action="store_true",
                   help="only OUT/views.png, from the runs already in OUT")
    args = p.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    data = Path(args.data) if args.data else out / "data"
    if not (data / "transforms_train.json").exists():
        room.room_dataset(data, res=args.res, overwrite=True)
    masked = data.parent / (data.name + "_masks")
    if "masks" in args.variants and not (masked / "transforms_train.json").exists():
        room.room_dataset(masked, res=args.res, object_only=True, overwrite=True)
    meta = json.loads((data / "transforms_train.json").read_text())
    box = [tuple(meta["picawarp_box"][0]), tuple(meta["picawarp_box"][1])]
    obj = scenes.load_mesh(data / scenes.SCENE_MESH_FILE)
    results = {"command": " ".join(sys.argv), "res": args.res, "seconds": args.seconds,
               "host": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
               "object_box": [list(c) for c in box], "runs": {}}
    torch.set_num_threads(1)
    if args.pictures_only:
        print(pictures(out, data, args.variants))
        return
    for name in args.variants:
        load = os.getloadavg()[0]
        source = masked if name == "masks" else data
        trainer, r = train(name, source, args.seconds, out / f"run_{name}", box)
        r.update(geometry(trainer, obj, box), load_before=load, load_after=os.getloadavg()[0])
        results["runs"][name] = r
        print(f"{name}: {r['test_psnr']:.2f} dB, {r['iterations']} steps", file=sys.stderr)
        with open(out / "background.json", "w") as f:
            json.dump(results, f, indent=2)
        del trainer
    pictures(out, data, list(results["runs"]))
    print(f"| variant | steps in {args.seconds:g} CPU s | test PSNR | test PSNR, rays meeting "
          "the object box | occupied (its grid) | floaters (object box) | Chamfer / diagonal |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for name, r in results["runs"].items():
        chamfer = "n/a" if r["chamfer"] is None else f"{100 * r['chamfer']:.2f}%"
        occupied = "n/a" if r["occupied"] is None else f"{100 * r['occupied']:.1f}%"
        print(f"| {name} | {r['iterations']} | {r['test_psnr']:.2f} dB | "
              f"{r['object_rays_psnr']:.2f} dB | {occupied} | {100 * r['floaters']:.2f}% | "
              f"{chamfer} |")


if __name__ == "__main__":
    main()
