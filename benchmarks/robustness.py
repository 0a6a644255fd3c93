"""Robustness of the default run on NeRF-synthetic data that picawarp did not make: Blender
(Cycles) renders of several scenes (benchmarks/blender/make_scenes.py), seeds, scene boxes and
backgrounds. Each case trains the default run's stage 1 (``python -m picawarp.train --stage2
off``, every other option its default, in its own process) and the seed's pure-torch pipeline for the same wall-clock budget, and
compares their test PSNR with the empty field's (the background at every pixel).

    python benchmarks/blender/make_scenes.py --res 100 --out DATA      # the scenes, once
    python benchmarks/robustness.py --data-root DATA --budget 60 --seeds 0 1 --out OUT

A case is "blank" when its test PSNR is within 1 dB of the empty field's. Prints a table and
writes OUT/robustness.json and OUT/robustness.csv.
"""

from __future__ import annotations

import argparse
import csv
import json
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's picawarp

from train_speed import SeedTrainer  # noqa: E402  (beside this script)

from picawarp.data import nerf_synthetic
from picawarp.geometry import metrics  # noqa: E402
from picawarp.train import config
from picawarp.train.run import dataset_box, load_views  # noqa: E402
from picawarp.warp_ops import bridge

SCENES = ["suzanne", "cubes", "small", "large", "offcentre", "mixed"]
# (label, extra options) of the cases beyond each scene's defaults, run on the scenes named
VARIANTS = {
    "box 1.2": ["--box", "-1.2", "-1.2", "-1.2", "1.2", "1.2", "1.2"],
    "box 2.0": ["--box", "-2", "-2", "-2", "2", "2", "2"],
    "black": ["--background", "black"],
}
BLANK_MARGIN_DB = 1.0


def parse_case_options(opts: list[str]):
    """--box and --background of a case, as the trainer's configuration takes them."""
    p = argparse.ArgumentParser()
    p.add_argument("--box", type=float, nargs=6, default=None)
    p.add_argument("--background", default="white")
    return p.parse_args(opts)


def blank_psnr(root: Path, background: str) -> float:
    bg = (1.0, 1.0, 1.0) if background == "white" else (0.0, 0.0, 0.0)
    split = nerf_synthetic.load_split(root, "test", background=bg)
    fill = torch.tensor(bg)
    return sum(metrics.psnr(fill.expand_as(im), im) for im in split.images) / len(split)


def run_default(root: Path, seed: int, budget: float, opts: list[str], work: Path) -> dict:
    """The default run, as a user starts it, with a wall-clock budget."""
    out = work / "run"
    cmd = [sys.executable, "-m", "picawarp.train", "--data", str(root), "--out", str(out),
           "--max-seconds", str(budget), "--seed", str(seed), "--device", "cpu",
           "--turntable-frames", "0", "--stage2", "off", *opts]  # stage 1: what is measured
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        return {"error": r.stderr.strip().splitlines()[-1] if r.stderr.strip() else f"exit {r.returncode}"}
    m = json.loads((out / "metrics.json").read_text())
    state = torch.load(out / "checkpoint.pt", map_location="cpu", weights_only=True)
    occupied = state["occupancy"]["occupied"].float().mean().item() if state.get("occupancy") else None
    return {"test_psnr": m["test_psnr"], "steps": m["iterations"], "train_seconds": m["train_seconds"],
            "wall_seconds": time.perf_counter() - t0, "occupied": occupied,
            "restarts": len(m["stages"].get("restarts", []))}


def run_seed_pipeline(root: Path, seed: int, budget: float, opts: list[str]) -> dict:
    """The seed's torch pipeline (stratified bins, torch compositing, plain layers, fp32) with
    the trainer's stratified defaults, for the same budget."""
    o = parse_case_options(opts)
    cfg = config.TrainConfig(sampler="stratified", seed=seed, device="cpu", precision="fp32",
                             background=o.background, box=o.box, max_seconds=budget,
                             iters=10**9, turntable_frames=0)
    device = torch.device("cpu")
    views, split = load_views(root, "train", cfg, device)
    test_views, _ = load_views(root, "test", cfg, device)
    trainer = SeedTrainer(cfg, views, dataset_box(cfg, split), device)
    trainer.field.fused_layers = False
    t0 = time.perf_counter()
    while trainer.train_seconds < budget:
        trainer.train_step()
        trainer.train_seconds = time.perf_counter() - t0
    psnrs = [metrics.psnr(trainer.render(test_views, i).color, test_views.images[i])
             for i in range(len(test_views))]
    return {"test_psnr": sum(psnrs) / len(psnrs), "steps": trainer.step,
            "train_seconds": trainer.train_seconds}


def cases(args):
    for scene in args.scenes:
        for seed in args.seeds:
            yield scene, "defaults", [], seed
    for label in args.variants:
        for scene in args.variant_scenes:
            yield scene, label, VARIANTS[label], args.seeds[0]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--data-root", required=True, type=Path,
                   help="folder of the Blender datasets (ROOT/<scene>_<res>)")
    p.add_argument("--res", type=int, default=100, help="image size of the datasets to use")
    p.add_argument("--scenes", nargs="+", default=SCENES)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    p.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS),
                   help="extra cases (first seed only) on --variant-scenes")
    p.add_argument("--variant-scenes", nargs="+", default=["suzanne", "small"])
    p.add_argument("--budget", type=float, default=60.0, help="training seconds of each pipeline")
    p.add_argument("--pipelines", nargs="+", default=["default", "seed"], choices=["default", "seed"])
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/robustness"))
    args = p.parse_args(argv)
    bridge.init_warp()
    torch.manual_seed(0)
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    header = (f"{'scene':10s} {'case':9s} {'seed':>4s} {'blank dB':>8s} {'default dB':>10s} "
              f"{'steps':>6s} {'occupied':>8s} {'seed pipe dB':>12s} {'steps':>6s}  verdict")
    print(header, flush=True)
    for scene, label, opts, seed in cases(args):
        root = args.data_root / f"{scene}_{args.res}"
        if not (root / "transforms_train.json").is_file():
            sys.exit(f"error: {root} is not a dataset (make it with benchmarks/blender/make_scenes.py)")
        background = parse_case_options(opts).background
        row = {"scene": scene, "case": label, "seed": seed, "options": opts,
               "blank_psnr": blank_psnr(root, background)}
        if "default" in args.pipelines:
            with tempfile.TemporaryDirectory() as work:
                row["default"] = run_default(root, seed, args.budget, opts, Path(work))
        if "seed" in args.pipelines:
            row["seed_pipeline"] = run_seed_pipeline(root, seed, args.budget, opts)
        d, s = row.get("default", {}), row.get("seed_pipeline", {})
        blank = d.get("test_psnr") is None or d["test_psnr"] < row["blank_psnr"] + BLANK_MARGIN_DB
        beats = s.get("test_psnr") is None or (d.get("test_psnr") or 0) > s["test_psnr"]
        row["verdict"] = "BLANK" if blank else ("ok" if beats else "below seed")
        rows.append(row)

        def f(v, fmt):
            return format(v, fmt) if isinstance(v, (int, float)) else "-"

        print(f"{scene:10s} {label:9s} {seed:4d} {row['blank_psnr']:8.2f} "
              f"{f(d.get('test_psnr'), '10.2f'):>10s} {f(d.get('steps'), '6d'):>6s} "
              f"{f(d.get('occupied'), '8.1%'):>8s} {f(s.get('test_psnr'), '12.2f'):>12s} "
              f"{f(s.get('steps'), '6d'):>6s}  {row['verdict']}{'  ' + d['error'] if 'error' in d else ''}",
              flush=True)
        result = {"machine": platform.processor() or platform.machine(), "argv": sys.argv[1:],
                  "budget_seconds": args.budget, "rows": rows}
        (args.out / "robustness.json").write_text(json.dumps(result, indent=2))
    with open(args.out / "robustness.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["scene", "case", "seed", "blank_psnr", "default_psnr", "default_steps",
                    "occupied", "seed_pipeline_psnr", "seed_pipeline_steps", "verdict"])
        for r in rows:
            d, s = r.get("default", {}), r.get("seed_pipeline", {})
            w.writerow([r["scene"], r["case"], r["seed"], round(r["blank_psnr"], 3),
                        d.get("test_psnr"), d.get("steps"), d.get("occupied"), s.get("test_psnr"),
                        s.get("steps"), r["verdict"]])
    bad = [r for r in rows if r["verdict"] != "ok"]
    print(f"{len(rows) - len(bad)} of {len(rows)} cases ok; wrote {args.out}/robustness.json and .csv")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
