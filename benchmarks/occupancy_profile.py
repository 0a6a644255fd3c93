"""Where an occupancy-sampler training step spends its time: grid update, marching, the no-grad
early-termination pass, and the rest (field forward + backward, compositing, Adam).

    python benchmarks/occupancy_profile.py --device cpu --steps 1200 --every 200
    python benchmarks/occupancy_profile.py --device cuda --data DATA --steps 600 --every 100
    python benchmarks/occupancy_profile.py --device cuda --data DATA --steps 300 --trace-steps 20
    python benchmarks/occupancy_profile.py --device cuda --data DATA --field hash --trace-steps 20

Each phase is timed with a device sync around it, and the sample counts are read every step
(so the phases add up to the step, and the step is slower than unprofiled: a training step
itself has no host sync). Prints a table per window of ``--every`` steps and
writes JSON (``--out``).

``--trace-steps N`` then runs N more steps as a training run does (no phase syncs) under
``torch.profiler`` and prints where the device's time goes, kernel by kernel (Warp's kernels
included), against the wall time of a step: whether a step is bound by the device or the host.
On the CPU it prints each op's own CPU time instead (a Warp launch inside the op or autograd
Function that makes it: ``_HashEncode``, ``_Composite``, ...).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's picawarp

import field_paths  # beside this script

from picawarp.data import scenes  # noqa: E402
from picawarp.nerf import planner, render
from picawarp.train import config
from picawarp.train.run import dataset_box, load_views  # noqa: E402
from picawarp.train.trainer import Trainer  # noqa: E402
from picawarp.warp_ops import bridge


class PhaseClock:
    def __init__(self, device):
        self.device, self.seconds, self.counts = device, {}, {}

    def sync(self):
        if self.device.type == "cuda":
            torch.cuda.synchronize()

    def timed(self, name, fn, *args, **kwargs):
        self.sync()
        t0 = time.perf_counter()
        out = fn(*args, **kwargs)
        self.sync()
        self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0
        return out

    def count(self, name, n):
        self.counts[name] = self.counts.get(name, 0) + n

    def reset(self):
        self.seconds, self.counts = {}, {}


def instrument(trainer: Trainer, clock: PhaseClock):
    """Wrap the trainer's grid update, marching and no-grad density pass so that they are timed,
    and count rays and samples from the sampler's statistics of complete rays. Returns a
    function that takes the wrappers off again."""
    grid, sampler = trainer.grid, trainer.sampler
    update, march, sigma_fn = grid.update, grid.march, sampler.sigma_fn
    record = trainer.planner.record

    def undo():
        grid.update, grid.march, sampler.sigma_fn = update, march, sigma_fn
        trainer.planner.record = record

    grid.update = lambda *a, **k: clock.timed("grid update", update, *a, **k)
    grid.march = lambda *a, **k: clock.timed("march", march, *a, **k)

    def early_stop_pass(x):
        clock.count("early-stop steps", 1)
        return clock.timed("early-stop pass", sigma_fn, x)

    sampler.sigma_fn = early_stop_pass

    def counted(counts):
        for name, value in zip(render.COUNTS, counts.tolist()):
            clock.count(name, value)
        record(counts)

    trainer.planner.record = counted
    return undo


def device_time_us(event) -> float:
    return getattr(event, "device_time_total", None) or getattr(event, "cuda_time_total", 0.0)


def trace(trainer: Trainer, steps: int, clock: PhaseClock, top: int = 25, trace_out: str = None) -> dict:
    """``steps`` unsynced training steps under torch.profiler: wall ms a step, and where the
    time goes, most expensive first: on CUDA the device's ms a step in each kernel (summed over
    launches), on the CPU each op's own CPU time (less the ops it calls; a Warp launch counts
    in the torch op or autograd Function that makes it)."""
    from torch.profiler import ProfilerActivity, profile

    cuda = clock.device.type == "cuda"
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
    clock.sync()
    with profile(activities=activities) as prof:
        t0 = time.perf_counter()
        for _ in range(steps):
            trainer.train_step()
        clock.sync()
        wall = (time.perf_counter() - t0) / steps * 1e3
    if cuda:
        events = [e for e in prof.key_averages() if e.device_type == torch.autograd.DeviceType.CUDA]
        time_us, what, unit = device_time_us, "kernel", "kernel launches"
    else:
        events = [e for e in prof.key_averages() if e.device_type == torch.autograd.DeviceType.CPU]
        time_us, what, unit = (lambda e: e.self_cpu_time_total), "op", "op calls"
    events.sort(key=time_us, reverse=True)
    rows = [{what: e.key, "launches_per_step": e.count / steps,
             "ms_per_step": time_us(e) / steps / 1e3} for e in events]
    busy = sum(r["ms_per_step"] for r in rows)
    print(f"\n{steps} steps from step {trainer.step - steps}: {wall:.2f} ms/step wall, "
          f"{busy:.2f} ms/step in {sum(r['launches_per_step'] for r in rows):.0f} {unit}")
    print(f"{'ms/step':>8s} {'share':>6s} {'calls':>8s}  {what}")
    for r in rows[:top]:
        print(f"{r['ms_per_step']:8.3f} {r['ms_per_step'] / max(busy, 1e-9):6.1%} "
              f"{r['launches_per_step']:8.1f}  {r[what][:110]}")
    if trace_out:
        prof.export_chrome_trace(trace_out)
    return {"from_step": trainer.step - steps, "steps": steps, "wall_ms_per_step": wall,
            f"{what}_ms_per_step": busy, f"{what}s": rows}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--data", help="a NeRF-synthetic folder (default: the built-in scene at --res)")
    p.add_argument("--res", type=int, default=64)
    p.add_argument("--steps", type=int, default=1200)
    p.add_argument("--every", type=int, default=200)
    p.add_argument("--early-stop-below", type=float, default=planner.EARLY_STOP_PAYS_BELOW,
                   help="run early termination while it keeps under this fraction of the marched "
                        "samples (above 1: always)")
    config.add_option(p, "early_stop_prefix")
    config.add_option(p, "early_stop_from")
    p.add_argument("--field", default="mlp", choices=["mlp", "hash"], help="the field to train")
    field_paths.add_options(p)  # --fused-layers, --compile
    p.add_argument("--trace-steps", type=int, default=0,
                   help="then profile this many unsynced steps kernel by kernel (torch.profiler)")
    p.add_argument("--trace-out", help="also write the profiler's Chrome trace here")
    p.add_argument("--out", default="benchmarks/results/occupancy_profile.json")
    args = p.parse_args(argv)
    bridge.init_warp()
    device = torch.device(args.device)
    root = Path(args.data) if args.data else Path.home() / ".cache" / "picawarp" / "datasets" / f"builtin{args.res}_100"
    if not args.data and not (root / "transforms_train.json").exists():
        scenes.builtin_dataset(root, res=args.res, n_train=100, overwrite=True)
    cfg = config.TrainConfig(sampler="occupancy", field=args.field, iters=args.steps,
                             device=device.type, seed=0,
                             compile=bool(args.compile), early_stop_prefix=args.early_stop_prefix,
                             early_stop_from=args.early_stop_from)
    train_views, split = load_views(root, "train", cfg, device)
    trainer = Trainer(cfg, train_views, dataset_box(cfg, split), device)
    trainer.planner.early_stop_below = args.early_stop_below
    field_paths.apply(trainer.field, args)
    clock = PhaseClock(device)
    undo = instrument(trainer, clock)
    rows, t_window = [], time.perf_counter()
    names = ("grid update", "march", "early-stop pass")
    print(f"{'steps':>11s} {'ms/step':>8s} " + " ".join(f"{n:>15s}" for n in names)
          + f" {'rest':>7s} {'rays':>6s} {'marched/ray':>11s} {'kept/ray':>8s} {'density/ray':>11s}"
          + f" {'occupied':>8s}"
          + f" {'early-stop steps':>16s}")
    for step in range(1, args.steps + 1):
        trainer.train_step()
        if step % args.every == 0:
            clock.sync()
            total = (time.perf_counter() - t_window) / args.every * 1e3
            phase = {n: clock.seconds.get(n, 0.0) / args.every * 1e3 for n in names}
            rays = clock.counts["rays"]
            row = {"steps": [step - args.every + 1, step], "ms_per_step": total,
                   **{f"{n} ms": v for n, v in phase.items()}, "rest ms": total - sum(phase.values()),
                   "rays_per_step": trainer.n_rays, "complete_rays": rays / args.every, "marched_per_ray": clock.counts["marched"] / rays,
                   "kept_per_ray": clock.counts["kept"] / rays,
                   "density_pass_per_ray": clock.counts["density pass"] / rays, "occupied": trainer.grid.occupied_fraction(),
                   "early_stop_steps": clock.counts.get("early-stop steps", 0)}
            rows.append(row)
            print(f"{step - args.every + 1:5d}-{step:<5d} {total:8.1f} "
                  + " ".join(f"{phase[n]:15.1f}" for n in names)
                  + f" {row['rest ms']:7.1f} {row['rays_per_step']:6.0f} {row['marched_per_ray']:11.1f}"
                  f" {row['kept_per_ray']:8.1f} {row['density_pass_per_ray']:11.1f} {row['occupied']:8.1%}"
                  f" {row['early_stop_steps']:16d}", flush=True)
            clock.reset()
            t_window = time.perf_counter()
    undo()
    traced = trace(trainer, args.trace_steps, clock, trace_out=args.trace_out) if args.trace_steps else None
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"device": name, "data": str(root), "config": cfg.to_dict(),
                               "windows": rows, "trace": traced}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
