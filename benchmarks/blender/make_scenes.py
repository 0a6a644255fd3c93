"""Render NeRF-synthetic datasets of primitive scenes with Blender, for several scenes and sizes.

Plain Python (no picawarp import); it runs Blender headless on
``render_nerf_synthetic.py`` (next to this file) once per scene and resolution::

    python benchmarks/blender/make_scenes.py --scenes suzanne cubes --res 100 400 --out ROOT

Each dataset lands in ``ROOT/<prefix><scene>_<res>/`` in the layout of the original Blender
scenes (``transforms_{train,val,test}.json``, ``{train,val,test}/r_<i>.png``), plus
``scene.json`` (objects, bounding boxes, render settings) and ``scene_mesh.ply`` (the rendered
geometry, world coordinates). Blender renders into a hidden folder under ROOT that is renamed
into place only once every view is written and checked, so a dataset folder is always
complete. A dataset that already exists with the same settings is skipped; one with other
settings is an error unless ``--force`` replaces it. A failed render keeps its hidden folder
and Blender's log and the run goes on with the next dataset.

Needs the ``blender`` executable (3.x; ``apt-get install blender`` gives 3.4.1 on Debian 12),
or ``--blender PATH`` / ``$BLENDER``. Exit status: 0 all done, 1 some dataset failed, 2 bad
arguments or no Blender.

Examples::

    # the benchmark datasets: every scene at 100 px, two at 400 px
    python benchmarks/blender/make_scenes.py --res 100 --out /data/blender
    python benchmarks/blender/make_scenes.py --scenes suzanne cubes --res 400 --out /data/blender
    # the small datasets under tests/data
    python benchmarks/blender/make_scenes.py --scenes suzanne cubes --res 32 --train 30 \\
        --val 4 --test 6 --prefix blender_ --out tests/data
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RENDER_SCRIPT = Path(__file__).resolve().with_name("render_nerf_synthetic.py")
SCENES = ("suzanne", "cubes", "small", "large", "offcentre", "mixed")
SPLITS = ("train", "val", "test")
LOG_PREFIX = "[render_nerf_synthetic]"


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description="Render NeRF-synthetic datasets (Blender layout) of primitive scenes with "
                    "Blender's Cycles on the CPU: one dataset per scene and resolution, in "
                    "ROOT/<prefix><scene>_<res>/.",
        epilog="scenes: suzanne (monkey head, 2 units), cubes (three cubes), small (a sphere "
               "0.3 units across), large (a torus 2.6 units across), offcentre (cylinder + cone "
               "at (0.5, -0.4, 0.3)), mixed (sphere, box and torus on a table top). All lie in "
               "[-1.5, 1.5]^3; cameras at radius 4, camera_angle_x 0.6911 like the originals.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--scenes", nargs="+", choices=SCENES, default=list(SCENES), metavar="SCENE",
                        help=f"scenes to render, from: {' '.join(SCENES)}")
    parser.add_argument("--res", nargs="+", type=int, default=[100], metavar="PX",
                        help="image sizes (width = height) in pixels")
    parser.add_argument("--out", required=True, type=Path, metavar="ROOT", default=argparse.SUPPRESS,
                        help="folder the dataset folders go in (created)")
    parser.add_argument("--prefix", default="", help="dataset folder name prefix, e.g. blender_")
    parser.add_argument("--train", type=int, default=100, help="train views (random, seeded)")
    parser.add_argument("--val", type=int, default=10, help="val views (random, seeded)")
    parser.add_argument("--test", type=int, default=20, help="test views (a circle at 30 degrees)")
    parser.add_argument("--samples", type=int, default=32, help="Cycles samples per pixel")
    parser.add_argument("--seed", type=int, default=0, help="seed of the cameras and of Cycles")
    parser.add_argument("--full-sphere", action="store_true",
                        help="train/val cameras on the whole sphere, not the upper hemisphere")
    parser.add_argument("--no-mesh", action="store_true", help="do not write scene_mesh.ply")
    parser.add_argument("--threads", type=int, default=0, help="render threads (0: all cores)")
    parser.add_argument("--force", action="store_true",
                        help="re-render datasets that exist (complete ones with the same settings too)")
    parser.add_argument("--blender", default=os.environ.get("BLENDER", "blender"),
                        help="the Blender executable; $BLENDER, where set, is the default")
    parser.add_argument("--verbose", action="store_true",
                        help="print all of Blender's output, not just progress")
    args = parser.parse_args(argv)
    for key in ("train", "val", "test", "samples"):
        if getattr(args, key) < 1:
            parser.error(f"--{key} must be at least 1")
    if any(r < 1 for r in args.res):
        parser.error("--res values must be at least 1")
    if args.threads < 0:
        parser.error("--threads must be 0 or more")
    return args


def wanted_settings(args, res: int) -> dict:
    """The entries of scene.json's "render" that a dataset made with ``args`` must have."""
    return {"resolution": [res, res], "samples": args.samples, "seed": args.seed,
            "views": {"train": args.train, "val": args.val, "test": args.test},
            "train_cameras": "full sphere" if args.full_sphere else "upper hemisphere"}


def check_dataset(folder: Path, settings: dict) -> str | None:
    """None if ``folder`` is a complete dataset made with ``settings``, else what is wrong."""
    try:
        info = json.loads((folder / "scene.json").read_text())
    except (OSError, ValueError) as e:
        return f"no readable scene.json ({e.__class__.__name__})"
    render = info.get("render", {})
    for key, value in settings.items():
        if render.get(key) != value:
            return f"made with {key} = {render.get(key)!r}, not {value!r}"
    for split in SPLITS:
        try:
            frames = json.loads((folder / f"transforms_{split}.json").read_text())["frames"]
        except (OSError, ValueError, KeyError) as e:
            return f"no readable transforms_{split}.json ({e.__class__.__name__})"
        if len(frames) != settings["views"][split]:
            return f"transforms_{split}.json has {len(frames)} frames"
        for frame in frames:
            if not (folder / f"{frame['file_path']}.png").is_file():
                return f"{frame['file_path']}.png is missing"
    return None


def render_dataset(args, scene: str, res: int, blender: str) -> bool:
    """Render one dataset into place; returns whether it succeeded (or was already there)."""
    name = f"{args.prefix}{scene}_{res}"
    final = args.out / name
    settings = wanted_settings(args, res)
    if final.exists() and not args.force:
        problem = check_dataset(final, settings)
        if problem is None:
            print(f"{name}: complete, skipped", flush=True)
            return True
        print(f"{name}: error: {final} exists but is {problem}; --force replaces it", flush=True)
        return False

    work = Path(tempfile.mkdtemp(prefix=f".{name}.partial-", dir=args.out))
    staging, log_path = work / name, work / "blender.log"
    command = [blender, "-b", "--factory-startup", "--python-exit-code", "1"]
    if args.threads:
        command += ["-t", str(args.threads)]
    command += ["-P", str(RENDER_SCRIPT), "--", "--scene", scene, "--res", str(res),
                "--train", str(args.train), "--val", str(args.val), "--test", str(args.test),
                "--samples", str(args.samples), "--seed", str(args.seed), "--out", str(staging)]
    command += ["--full-sphere"] if args.full_sphere else []
    command += ["--no-mesh"] if args.no_mesh else []
    total = args.train + args.val + args.test
    print(f"{name}: rendering {total} views at {res} px, {args.samples} samples", flush=True)
    start, done = time.time(), 0
    with open(log_path, "w") as log, subprocess.Popen(
            command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1) as proc:
        for line in proc.stdout:
            log.write(line)
            if args.verbose:
                print(line, end="", flush=True)
            elif line.startswith(LOG_PREFIX):
                message = line[len(LOG_PREFIX):].strip()
                if message.startswith(SPLITS):
                    done += 1
                    if done % 10 == 0 or done == total:
                        elapsed = time.time() - start
                        eta = elapsed / done * (total - done)
                        print(f"{name}: {done}/{total} views, {elapsed:.0f} s, ~{eta:.0f} s left",
                              flush=True)
        returncode = proc.wait()
    problem = (f"Blender exited with status {returncode}" if returncode
               else check_dataset(staging, settings))
    if problem is not None:
        print(f"{name}: error: {problem}; Blender's log: {log_path}", flush=True)
        return False

    if final.exists():  # --force: swap the new dataset in, then drop the old one
        old = work / f"{name}.old"
        final.rename(old)
    staging.rename(final)
    shutil.rmtree(work)
    print(f"{name}: done in {time.time() - start:.1f} s -> {final}", flush=True)
    return True


def main(argv=None) -> int:
    args = parse_args(argv)
    blender = shutil.which(args.blender)
    if blender is None:
        print(f"error: Blender executable {args.blender!r} not found; install Blender 3.x "
              "(e.g. apt-get install blender) or pass --blender PATH", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    jobs = [(scene, res) for res in args.res for scene in args.scenes]
    start, failed = time.time(), []
    for scene, res in jobs:
        if not render_dataset(args, scene, res, blender):
            failed.append(f"{args.prefix}{scene}_{res}")
    print(f"{len(jobs) - len(failed)}/{len(jobs)} datasets ready in {args.out} "
          f"({time.time() - start:.0f} s)" + (f"; failed: {' '.join(failed)}" if failed else ""),
          flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
