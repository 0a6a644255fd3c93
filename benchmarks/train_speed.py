"""Training-step speed: picawarp (Warp rays, sampling, compositing) against the seed's pure-torch
pipeline, with the same MLP, the same rays and the same samples per ray, side by side.

    python benchmarks/train_speed.py --device cpu --out benchmarks/results/train_speed_cpu.json

Prints a table (ms/step, rays/s, samples/s per pipeline and the speed-up) and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import time
from pathlib import Path

import torch

from picawarp import bridge, ops, torch_reference
from picawarp.field import FieldConfig, RadianceField
from picawarp.render import render_rays


def orbit(n, radius=3.0, height=1.5):
    cams = torch.zeros(n, 4, 4)
    for k in range(n):
        phi = 2 * math.pi * k / n
        eye = torch.tensor([radius * math.cos(phi), radius * math.sin(phi), height])
        fwd = -eye / eye.norm()
        right = torch.nn.functional.normalize(torch.linalg.cross(fwd, torch.tensor([0.0, 0, 1])), dim=0)
        up = torch.linalg.cross(right, fwd)
        cams[k] = torch.eye(4)
        cams[k, :3, 0], cams[k, :3, 1], cams[k, :3, 2], cams[k, :3, 3] = right, up, -fwd, eye
    return cams


def make_batches(n_steps, n_rays, res, device, seed=0):
    g = torch.Generator().manual_seed(seed)
    c2w = orbit(50).to(device)
    f = 0.5 * res / math.tan(0.5 * 0.69)
    K = torch.tensor([[f, f, res / 2, res / 2]]).repeat(50, 1).to(device)
    batches = []
    for _ in range(n_steps):
        cam = torch.randint(0, 50, (n_rays,), generator=g).to(device, torch.int32)
        pix = (torch.rand(n_rays, 2, generator=g) * res).to(device)
        target = torch.rand(n_rays, 3, generator=g).to(device)
        batches.append((cam, pix, target))
    return c2w, K, batches


def step_picawarp(field, opt, c2w, K, batch, box, n_samples, bg, step):
    cam, pix, target = batch
    rays = ops.camera_rays(c2w, K, cam, pix, box)
    out = render_rays(field, rays, n_samples, bg, seed=step)
    loss = torch.mean((out.color - target) ** 2)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return loss.detach()


def step_torch(field, opt, c2w, K, batch, box, n_samples, bg, step):
    cam, pix, target = batch
    o, d, near, far, _ = torch_reference.camera_rays(c2w, K, cam.long(), pix, box)
    color, _, _ = torch_reference.render_rays(field, o, d, near, far, n_samples, bg)
    loss = torch.mean((color - target) ** 2)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return loss.detach()


PIPELINES = {"torch (seed)": step_torch, "picawarp stratified": step_picawarp}


def time_pipeline(fn, args, device):
    torch.manual_seed(0)
    field = RadianceField(FieldConfig(width=args.width)).to(device)
    opt = torch.optim.Adam(field.parameters(), lr=5e-4)
    box = torch.tensor([[-1.0] * 3, [1.0] * 3], device=device)
    bg = torch.ones(3, device=device)
    c2w, K, batches = make_batches(args.warmup + args.steps, args.rays, args.res, device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    for i in range(args.warmup):
        fn(field, opt, c2w, K, batches[i], box, args.samples, bg, i)
    sync()
    t0 = time.perf_counter()
    for i in range(args.warmup, args.warmup + args.steps):
        fn(field, opt, c2w, K, batches[i], box, args.samples, bg, i)
    sync()
    dt = (time.perf_counter() - t0) / args.steps
    return {"ms_per_step": dt * 1e3, "rays_per_s": args.rays / dt,
            "samples_per_s": args.rays * args.samples / dt}


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--rays", type=int, default=1024)
    p.add_argument("--samples", type=int, default=64)
    p.add_argument("--width", type=int, default=128)
    p.add_argument("--res", type=int, default=64)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--out", default="benchmarks/results/train_speed.json")
    args = p.parse_args()
    bridge.init_warp()
    device = torch.device(args.device)
    rows = []
    for name, fn in PIPELINES.items():
        r = time_pipeline(fn, args, device)
        r["pipeline"] = name
        rows.append(r)
    base = rows[0]["ms_per_step"]
    device_name = torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or "cpu"
    print(f"device {device} ({device_name}), {args.rays} rays x {args.samples} samples, MLP width {args.width}")
    print(f"{'pipeline':24s} {'ms/step':>9s} {'rays/s':>10s} {'samples/s':>12s} {'speed-up':>9s}")
    for r in rows:
        r["speedup_vs_torch"] = base / r["ms_per_step"]
        print(f"{r['pipeline']:24s} {r['ms_per_step']:9.1f} {r['rays_per_s']:10,.0f} "
              f"{r['samples_per_s']:12,.0f} {r['speedup_vs_torch']:8.2f}x")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"device": str(device), "device_name": device_name,
                               "config": vars(args), "results": rows}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
