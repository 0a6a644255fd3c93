"""Training speed of picawarp against the seed's pure-torch pipeline, side by side in one run.

Pipelines (same data, same rays and samples per batch):
  torch        the seed's way: torch stratified sampling, torch cumprod compositing, the MLP
  stratified   picawarp: Warp rays, stratified sampling and compositing (closed-form backward)
  occupancy    picawarp: Warp occupancy-grid marching with early termination, the MLP field
  hash         the same with the hash field (Warp hash encoding, small MLPs)

    python benchmarks/train_speed.py --device cpu                      # ms/step table
    python benchmarks/train_speed.py --device cuda --psnr 30 --budget 180 --res 400

``--psnr P`` also trains each pipeline for ``--budget`` seconds, evaluating the test views every
``--eval-every`` seconds, and reports the time at which each first reached P dB. Prints tables
and writes JSON (``--out``).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's picawarp

import field_paths  # beside this script

from picawarp.data import scenes
from picawarp.geometry import metrics
from picawarp.nerf import torch_reference  # noqa: E402
from picawarp.nerf.field import compute_precision
from picawarp.nerf import planner, render
from picawarp.train import config
from picawarp.train.run import dataset_box, load_views  # noqa: E402
from picawarp.train.trainer import Trainer  # noqa: E402
from picawarp.warp_ops import bridge


class SeedTrainer(Trainer):
    """The trainer with the seed's pure-torch rendering in place of the Warp kernels: its step
    draws the same batches, renders them with ``torch_reference`` and takes the same Adam step."""

    def train_step(self):
        lr = self.learning_rate()
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        self.optimizer.zero_grad(set_to_none=True)
        with compute_precision(self.device, self.cfg.precision):
            rays, target, background = self._batch()  # background: one colour, or one a ray
            o, d, near, far = rays.origins, rays.dirs, rays.near, rays.far  # same rays as picawarp
            color, _, _ = torch_reference.render_rays(self.field, o, d, near, far, self.cfg.samples,
                                                      background, generator=self.generator)
            loss = torch.mean((color - target) ** 2)
        loss.backward()
        self.optimizer.step()
        self.samples_seen += o.shape[0] * self.cfg.samples
        self.rays_seen += o.shape[0]
        self.step += 1
        return loss.detach()


PIPELINES = {"torch": (SeedTrainer, {"sampler": "stratified", "field": "mlp"}),
             "stratified": (Trainer, {"sampler": "stratified", "field": "mlp"}),
             "occupancy": (Trainer, {"sampler": "occupancy", "field": "mlp"}),
             "hash": (Trainer, {"sampler": "occupancy", "field": "hash"})}


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def pipeline_spec(text: str):
    """"name" or "name:precision" (e.g. stratified:fp32); the seed's torch pipeline is fp32
    unless told otherwise, picawarp's pipelines take --precision."""
    name, _, precision = text.partition(":")
    if name not in PIPELINES or precision not in ("", "auto", "fp32", "bf16"):
        raise argparse.ArgumentTypeError(f"{text!r}: expected one of {', '.join(PIPELINES)}, "
                                         "optionally with :fp32, :bf16 or :auto")
    return text


def budget_of(args, index):
    """--budget: one number for every pipeline, or one per pipeline."""
    return args.budget[index] if len(args.budget) > 1 else args.budget[0]


def make_trainer(spec, args, device, train_views, box, budget=0.0):
    name, _, precision = spec.partition(":")
    cls, extra = PIPELINES[name]
    precision = precision or ("fp32" if name == "torch" else args.precision)
    cfg = config.TrainConfig(rays=args.rays, samples=args.samples, iters=args.iters, seed=args.seed,
                             device=device.type, max_seconds=budget,
                             march_steps=args.march_steps, occ_res=args.occ_res,
                             occ_update_every=args.occ_update_every, occ_warmup=args.occ_warmup,
                             batch_samples=args.batch_samples, lr=args.lr, warmup=args.lr_warmup,
                             adam_beta2=args.adam_beta2, early_stop=args.early_stop,
                             early_stop_prefix=args.early_stop_prefix, early_stop_from=args.early_stop_from,
                             cuda_graphs=args.cuda_graphs, compile=bool(args.compile), precision=precision,
                             **extra)
    trainer = cls(cfg, train_views, box, device)
    field_paths.apply(trainer.field, args, plain=name == "torch")  # the seed's plain layers
    if hasattr(trainer.training_field, "density_graphs"):  # CUDA graphs: of the density passes too?
        trainer.training_field.density_graphs = bool(args.density_graphs)
    if trainer.planner is not None:
        trainer.planner.early_stop_below = args.early_stop_below
    return trainer


def time_steps(trainer, args, device):
    for _ in range(args.warmup):
        trainer.train_step()
    sync(device)
    rays0, samples0 = trainer.rays_seen, trainer.samples_seen
    t0 = time.perf_counter()
    for _ in range(args.steps):
        trainer.train_step()
    sync(device)
    dt = time.perf_counter() - t0
    return {"ms_per_step": 1e3 * dt / args.steps, "rays_per_s": (trainer.rays_seen - rays0) / dt,
            "samples_per_s": (trainer.samples_seen - samples0) / dt}


def mean_test_psnr(trainer, views, n):
    idx = range(0, len(views), max(1, len(views) // n))
    return sum(metrics.psnr(trainer.render(views, i).color, views.images[i]) for i in idx) / len(idx)


def time_to_psnr(name, trainer, args, device, test_views, budget):
    """Train for the budget; evaluate every eval_every seconds of training (not counting eval),
    the first time after eval_after seconds (to time a slow pipeline finely where it matters).

    The device is synced only before an evaluation (a sync per step would stall the GPU's
    queue, which a training run does not do); the steps in between are timed on the host, and
    the sync's wait is counted with them.
    """
    curve, reached, trained, next_eval = [], None, 0.0, args.eval_after + args.eval_every
    while trained < budget and trainer.step < args.iters:
        t0 = time.perf_counter()
        while trainer.step < args.iters:
            trainer.train_step()
            trainer.train_seconds = trained + time.perf_counter() - t0  # the schedule follows it
            if trainer.train_seconds >= min(next_eval, budget):
                break
        sync(device)
        trained += time.perf_counter() - t0
        trainer.train_seconds = trained
        if trained >= next_eval or trained >= budget:
            next_eval = max(next_eval + args.eval_every, trained)
            p = mean_test_psnr(trainer, test_views, args.eval_views)
            curve.append([round(trained, 2), trainer.step, round(p, 3)])
            print(f"  {name:16s} {trained:7.1f} s  step {trainer.step:6d}  {p:6.2f} dB",
                  flush=True)
            if reached is None and p >= args.psnr:
                reached = trained
                break
    if reached is None and (not curve or curve[-1][1] != trainer.step):  # ended at --iters
        p = mean_test_psnr(trainer, test_views, args.eval_views)
        curve.append([round(trained, 2), trainer.step, round(p, 3)])
        reached = trained if p >= args.psnr else None
    passed_before_first = reached is not None and len(curve) == 1 and args.eval_after > 0
    if passed_before_first:
        print(f"  {name}: {args.psnr} dB was passed before the first evaluation: "
              f"{reached:.2f} s is an upper bound (lower --eval-after)", flush=True)
    return {"curve": curve, "seconds_to_psnr": reached, "final_psnr": curve[-1][2] if curve else None,
            "passed_before_first_evaluation": passed_before_first,
            "steps_to_psnr": trainer.step if reached is not None else None,  # the run ends there
            # the run's own pace (host-timed, synced before each evaluation), not time_steps'
            "ms_per_step_in_run": 1e3 * trained / max(trainer.step, 1)}


def write_results(args, device, device_name, rows) -> None:
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"device": str(device), "device_name": device_name,
                               "argv": sys.argv[1:], "config": vars(args), "results": rows}, indent=2))
    print(f"wrote {out}")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--data", help="a NeRF-synthetic folder (default: the built-in scene rendered at --res)")
    p.add_argument("--res", type=int, default=64)
    p.add_argument("--views", type=int, default=100)
    p.add_argument("--pipelines", nargs="+", default=list(PIPELINES), type=pipeline_spec,
                   help=f"of {', '.join(PIPELINES)}, each optionally :fp32 / :bf16")
    p.add_argument("--precision", default="auto", choices=["auto", "fp32", "bf16"],
                   help="MLP arithmetic of the picawarp pipelines without a :precision")
    p.add_argument("--rays", type=int, default=1024)
    p.add_argument("--samples", type=int, default=64)
    p.add_argument("--march-steps", type=int, default=0, help="occupancy: 0 = the trainer's default")
    p.add_argument("--occ-res", type=int, default=0, help="occupancy grid resolution (0: the trainer's default)")
    p.add_argument("--occ-update-every", type=int, default=0,
                   help="steps between occupancy grid updates (0: the trainer's default)")
    p.add_argument("--occ-warmup", type=int, default=None,
                   help="first steps whose grid updates evaluate every cell (default: the trainer's)")
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--iters", type=int, default=100_000, help="schedule length (and step cap)")
    p.add_argument("--psnr", type=float, default=0.0, help="also measure the time to this test PSNR")
    p.add_argument("--budget", type=float, nargs="+", default=[600.0],
                   help="seconds of training per pipeline for --psnr (one, or one per pipeline); "
                        "each pipeline's learning-rate schedule follows its budget")
    p.add_argument("--batch-samples", type=int, default=0,
                   help="occupancy: samples per batch (0: the trainer's default)")
    p.add_argument("--seed", type=int, default=0, help="weights, batches and samples")
    p.add_argument("--lr", type=float, default=0.0, help="Adam's starting learning rate (0: the trainer's default)")
    p.add_argument("--lr-warmup", type=int, default=config.TrainConfig.warmup,
                   help="steps of linear learning-rate warm-up")
    p.add_argument("--adam-beta2", type=float, default=config.TrainConfig.adam_beta2)
    p.add_argument("--cuda-graphs", type=int, default=1, choices=[0, 1],
                   help="picawarp pipelines on CUDA: replay the MLP passes as CUDA graphs")
    p.add_argument("--density-graphs", type=int, default=1, choices=[0, 1],
                   help="with --cuda-graphs 1: the density passes (early termination, grid "
                        "updates) as graphs too, or eagerly (0)")
    p.add_argument("--early-stop", type=float, default=config.TrainConfig.early_stop,
                   help="occupancy: transmittance below which a ray stops")
    config.add_option(p, "early_stop_prefix")
    config.add_option(p, "early_stop_from")
    p.add_argument("--early-stop-below", type=float, default=planner.EARLY_STOP_PAYS_BELOW,
                   help="occupancy: run early termination while it keeps under this fraction of "
                        "the marched samples (above 1: always, as before 2026-12-14)")
    field_paths.add_options(p)  # --fused-layers, --compile
    p.add_argument("--eval-every", type=float, default=15.0)
    p.add_argument("--eval-after", type=float, default=0.0,
                   help="--psnr: seconds of training before the first evaluation (evaluations "
                        "are not timed, but a slow pipeline's take long)")
    p.add_argument("--eval-views", type=int, default=5)
    p.add_argument("--threads", type=int, default=0, help="torch threads on the CPU (0: torch's default)")
    p.add_argument("--out", default="benchmarks/results/train_speed.json")
    args = p.parse_args(argv)
    bridge.init_warp()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    cache = Path.home() / ".cache" / "picawarp" / "datasets"
    root = Path(args.data) if args.data else cache / f"builtin{args.res}_{args.views}"
    if not args.data and not (root / "transforms_train.json").exists():
        scenes.builtin_dataset(root, res=args.res, n_train=args.views, overwrite=True)
    cfg0 = config.TrainConfig()
    train_views, split = load_views(root, "train", cfg0, device)
    test_views, _ = load_views(root, "test", cfg0, device)
    box = dataset_box(cfg0, split)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else (platform.processor() or "cpu")
    print(f"device {device} ({name}), data {root} ({train_views.width}x{train_views.height}, "
          f"{len(train_views)} views), {args.rays} rays x {args.samples} samples, torch threads "
          f"{torch.get_num_threads()}")

    rows = []
    if len(args.budget) not in (1, len(args.pipelines)):
        p.error(f"--budget: give one value or one per pipeline ({len(args.pipelines)})")
    for i, pipe in enumerate(args.pipelines):
        torch.manual_seed(args.seed)
        row = {"pipeline": pipe, **time_steps(make_trainer(pipe, args, device, train_views, box), args, device)}
        if args.psnr:
            budget = budget_of(args, i)
            trainer = make_trainer(pipe, args, device, train_views, box, budget)
            row.update(budget_s=budget, **time_to_psnr(pipe, trainer, args, device, test_views, budget))
            graphs = trainer.training_field
            if hasattr(graphs, "captured"):  # CUDA graphs captured in the run (each costs a few steps)
                row["cuda_graphs_captured"] = graphs.captured()
                row["cuda_graph_capture_s"] = round(graphs.capture_seconds, 3)
        rows.append(row)
        write_results(args, device, name, rows)  # after each pipeline: a cut-off run keeps its part
    base = next((r for r in rows if r["pipeline"].startswith("torch")), rows[0])
    print(f"\n{'pipeline':16s} {'ms/step':>9s} {'rays/s':>11s} {'samples/s':>12s} "
          f"{'vs ' + base['pipeline']:>11s}"
          + (f" {'s to ' + str(args.psnr) + ' dB':>12s} {'steps':>8s} {'ms/step in run':>8s}"
             if args.psnr else ""))
    for r in rows:
        r["speedup_vs_torch"] = base["ms_per_step"] / r["ms_per_step"]  # vs the first if no torch
        line = (f"{r['pipeline']:16s} {r['ms_per_step']:9.1f} {r['rays_per_s']:11,.0f} "
                f"{r['samples_per_s']:12,.0f} {r['speedup_vs_torch']:10.2f}x")
        if args.psnr:
            s = r["seconds_to_psnr"]
            line += f" {('%.1f' % s) if s is not None else 'not reached':>12s}"
            line += f" {r['steps_to_psnr'] or '':>8} {r['ms_per_step_in_run']:8.2f}"
        print(line)
    write_results(args, device, name, rows)


if __name__ == "__main__":
    main()
