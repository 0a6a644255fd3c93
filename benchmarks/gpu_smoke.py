"""Every user-facing path of picawarp on one GPU, end to end, each output checked.

    python benchmarks/gpu_smoke.py --work /tmp/smoke --out docs/results/gpu_smoke/h100.json
    benchmarks/gpu_smoke.sh /tmp/smoke              (the same; --device cpu runs it on the CPU)

Each step is the command a user types, run in its own process, timed, and checked:

| step     | command                                                                  | checks |
|----------|--------------------------------------------------------------------------|--------|
| default  | ``python -m picawarp.train`` (built-in scene, both stages, the report)   | device, test PSNR floor, cubeness drop, report files |
| extract  | ``python -m picawarp.extract RUN --colors``                              | a closed mesh with vertex colours |
| stylize  | ``python -m picawarp.stylize RUN --lambda 1``                            | cubeness drop, checkpoint, mesh |
| report   | ``python -m picawarp.report RUN --after RUN/stylized/checkpoint.pt``     | metrics, pictures, turntable |
| render   | ``python -m picawarp.render RUN --compare``                              | the video's frames |
| viewer   | ``benchmarks/viewer_speed.py --run RUN`` (the viewer's frame path)       | frames of both fields |
| mesh     | ``python -m picawarp.train --mesh SHAPE.obj``                            | PSNR floor, cubeness drop |
| capture  | ``python -m picawarp.train --data CAPTURE/transforms.json`` (JPEGs, no masks) | PSNR floor, stage 2 ran |
| api      | ``picawarp.train`` / ``render`` / ``extract`` / ``stylize`` / ``video``  | values and files |
| tests    | ``pytest -m cuda tests`` (the CUDA tests)                                | all pass |

Prints a table (step, seconds, result, what was checked) and writes it as JSON (``--out``); exit
code 1 if any check failed. ``--steps`` runs some of them (the later steps use the default run's
folder, so ``default`` comes first where it has not run yet).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STEPS = ("default", "extract", "stylize", "report", "render", "viewer", "mesh", "capture", "api",
         "tests")
PSNR_FLOORS = {"default": 28.0, "mesh": 24.0, "capture": 20.0}  # dB, test views
MIN_CUBENESS_DROP = 0.03  # cubeness before - after of a stylization at the default lambda


class Check:
    """What one step found: failed checks by name; ``values``: numbers worth keeping."""

    def __init__(self):
        self.failed, self.passed, self.values = [], [], {}

    def that(self, ok: bool, what: str) -> bool:
        (self.passed if ok else self.failed).append(what)
        return ok

    def file(self, path: Path, what: str | None = None) -> bool:
        return self.that(path.is_file() and path.stat().st_size > 0, what or f"{path.name} written")


def run(cmd: list[str], log: Path, timeout: float) -> tuple[int, float]:
    """Run ``cmd`` in ROOT with its output into ``log``: (exit code, seconds)."""
    t0 = time.perf_counter()
    with open(log, "w") as f:
        try:
            rc = subprocess.run(cmd, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT, timeout=timeout,
                                env={**os.environ, "PYTHONUNBUFFERED": "1"}).returncode
        except subprocess.TimeoutExpired:
            rc = 124
    return rc, time.perf_counter() - t0


def picawarp(command: str, *args) -> list[str]:
    return [sys.executable, "-m", f"picawarp.{command}", *map(str, args)]


def read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def check_training(c: Check, run_dir: Path, device: str, floor: float, stage2: bool = True):
    m = read_json(run_dir / "metrics.json")
    if not c.that(bool(m), "metrics.json written"):
        return
    c.that(str(m.get("device", "")).startswith(device), f"trained on {device}")
    stages = m.get("stages", {})
    # the field that reproduces the views: stage 1 (the stylized one departs from them on purpose)
    psnr = float(stages.get("stage1", {}).get("test_psnr", m.get("test_psnr", 0.0)))
    c.values["test_psnr"] = round(psnr, 2)
    c.that(psnr >= floor, f"test PSNR >= {floor} dB")
    c.values["train_seconds"] = round(float(m.get("train_seconds", 0.0)), 2)
    if stage2:
        g = stages.get("guided", {})
        before, after = g.get("cubeness_before"), g.get("cubeness_after")
        if c.that(before is not None and after is not None, "stage 2 (guided) ran"):
            c.values["cubeness"] = [round(before, 4), round(after, 4)]
            c.that(before - after >= MIN_CUBENESS_DROP, f"cubeness drops by >= {MIN_CUBENESS_DROP}")
        c.values["stylized_psnr"] = round(float(m.get("test_psnr", 0.0)), 2)
        report = run_dir / "report"
        for name in ("views_0.png", "metrics.json", "before.ply", "after.ply", "lambda_strip.png"):
            c.file(report / name, f"report/{name}")
        c.that((report / "turntable.mp4").is_file() or (report / "turntable.gif").is_file(),
               "report turntable")


def step_default(w: Path, device: str, c: Check):
    rc, s = run(picawarp("train", "--out", w / "default", "--device", device, "--overwrite"),
                w / "default.log", 600)
    if c.that(rc == 0, "exit 0"):
        check_training(c, w / "default", device, PSNR_FLOORS["default"])
    return s


def step_extract(w: Path, device: str, c: Check):
    out = w / "default_mesh.ply"
    rc, s = run(picawarp("extract", w / "default", "--colors", "--out", out, "--device", device,
                         "--overwrite"), w / "extract.log", 300)
    if c.that(rc == 0, "exit 0") and c.file(out):
        import trimesh
        mesh = trimesh.load(out, process=False)
        c.values["faces"] = int(len(mesh.faces))
        c.that(len(mesh.faces) > 1000, "> 1000 faces")
        c.that(bool(mesh.is_watertight), "watertight")
        colors = getattr(mesh.visual, "vertex_colors", None)
        c.that(colors is not None and len(set(map(tuple, colors[:, :3].tolist()))) > 10,
               "vertex colours")
    return s


def step_stylize(w: Path, device: str, c: Check):
    rc, s = run(picawarp("stylize", w / "default", "--lambda", 1, "--device", device, "--overwrite"),
                w / "stylize.log", 300)
    folder = w / "default" / "stylized"
    if c.that(rc == 0, "exit 0") and c.file(folder / "checkpoint.pt") and c.file(folder / "mesh.ply"):
        m = read_json(folder / "metrics.json")
        before, after = m.get("cubeness_before"), m.get("cubeness_after")
        if c.that(before is not None and after is not None, "metrics.json has cubeness"):
            c.values["cubeness"] = [round(before, 4), round(after, 4)]
            c.that(before - after >= 2 * MIN_CUBENESS_DROP, "lambda 1: cubeness drops by >= 0.06")
    return s


def step_report(w: Path, device: str, c: Check):
    out = w / "default" / "report_lambda1"
    rc, s = run(picawarp("report", w / "default", "--after", w / "default" / "stylized" / "checkpoint.pt",
                         "--out", out, "--turntable-frames", 8, "--device", device, "--overwrite"),
                w / "report.log", 300)
    if c.that(rc == 0, "exit 0"):
        for name in ("metrics.json", "views_0.png", "lambda_strip.png", "before.ply", "after.ply"):
            c.file(out / name)
        m = read_json(out / "metrics.json")
        psnr = m.get("after", {}).get("appearance", {}).get("psnr")
        if c.that(psnr is not None, "stylized field's PSNR"):
            c.values["stylized_psnr"] = round(psnr, 2)
    return s


def step_render(w: Path, device: str, c: Check):
    out = w / "orbit.gif"
    rc, s = run(picawarp("render", w / "default", "--compare", "--frames", 12, "--res", 128,
                         "--out", out, "--device", device, "--overwrite"), w / "render.log", 300)
    if c.that(rc == 0, "exit 0") and c.file(out):
        import imageio.v3 as iio
        frames = iio.imread(out, index=None)
        c.values["frames"] = int(frames.shape[0])
        c.that(frames.shape[0] == 12, "12 frames")
        c.that(float(frames.std()) > 5.0, "frames show something")
    return s


def step_viewer(w: Path, device: str, c: Check):
    out = w / "viewer.json"
    rc, s = run([sys.executable, "benchmarks/viewer_speed.py", "--run", w / "default", "--device",
                 device, "--res", "256", "--frames", "3", "--out", str(out)], w / "viewer.log", 300)
    if c.that(rc == 0, "exit 0") and c.file(out):
        rows = read_json(out).get("frames", [])
        c.that(len(rows) >= 2, "frames of stage 1 and the stylized field")
        c.values["seconds_per_frame"] = [round(r.get("seconds", 0.0), 4) for r in rows]
    return s


SHAPE = """import sys, trimesh
body = trimesh.creation.capsule(height=0.9, radius=0.45, count=[48, 48])
mesh = trimesh.util.concatenate([body, trimesh.creation.icosphere(3, 0.3).apply_translation([0, 0, 0.8])])
mesh.export(sys.argv[1])"""


def step_mesh(w: Path, device: str, c: Check):
    shape = w / "shape.obj"
    subprocess.run([sys.executable, "-c", SHAPE, str(shape)], check=True)
    rc, s = run(picawarp("train", "--mesh", shape, "--out", w / "mesh", "--iters", 1200, "--device",
                         device, "--overwrite"), w / "mesh.log", 400)
    if c.that(rc == 0, "exit 0"):
        check_training(c, w / "mesh", device, PSNR_FLOORS["mesh"])
    return s


CAPTURE = """import json, sys
from pathlib import Path
import numpy as np
from PIL import Image
src, dst = Path(sys.argv[1]), Path(sys.argv[2])
(dst / "images").mkdir(parents=True, exist_ok=True)
frames = []
for split in ("train", "test"):
    meta = json.loads((src / f"transforms_{split}.json").read_text())
    for k, f in enumerate(meta["frames"]):
        rgba = np.asarray(Image.open(src / (f["file_path"] + ".png")).convert("RGBA"), np.float32) / 255
        rgb = rgba[..., :3] * rgba[..., 3:] + 0.8 * (1 - rgba[..., 3:])  # a grey studio, no mask
        name = f"images/{split}_{k:03d}.jpg"
        Image.fromarray(np.round(rgb * 255).astype(np.uint8)).save(dst / name, quality=92)
        frames.append({"file_path": name, "transform_matrix": f["transform_matrix"]})
h, w = rgba.shape[:2]
fl = 0.5 * w / np.tan(0.5 * meta["camera_angle_x"])
(dst / "transforms.json").write_text(json.dumps({"camera_model": "OPENCV", "fl_x": fl, "fl_y": fl,
    "cx": w / 2, "cy": h / 2, "w": w, "h": h, "k1": 0, "k2": 0, "p1": 0, "p2": 0, "frames": frames}))"""


def step_capture(w: Path, device: str, c: Check):
    dataset, capture = w / "mesh" / "dataset", w / "capture"
    if not c.that((dataset / "transforms_train.json").is_file(), "the mesh step's dataset"):
        return 0.0
    subprocess.run([sys.executable, "-c", CAPTURE, str(dataset), str(capture)], check=True)
    rc, s = run(picawarp("train", "--data", capture / "transforms.json", "--out", w / "capture_run",
                         "--iters", 1200, "--device", device, "--overwrite"), w / "capture.log", 400)
    if c.that(rc == 0, "exit 0"):
        check_training(c, w / "capture_run", device, PSNR_FLOORS["capture"])
    return s


API = """import json, sys
import numpy as np
import picawarp
out, device = sys.argv[1], sys.argv[2]
run = picawarp.train({"res": 32, "iters": 300, "stage2": "off", "turntable_frames": 0, "device": device},
                     out=out, overwrite=True)
image = run.render(0)
cams = run.cameras("test")
other = run.render(c2w=cams.c2w[1], intrinsics=cams.intrinsics[1], height=cams.height, width=cams.width)
mesh = run.extract(res=64)
cubic = run.stylize(lambda_=1.0, overwrite=True)
video = cubic.video(out + "/cubic.gif", path="orbit", frames=6, compare=True, overwrite=True)
print(json.dumps({"psnr": run.metrics["test_psnr"], "device": run.metrics["device"],
                  "image": list(image.shape), "image_mean": float(np.mean(image)),
                  "other_finite": bool(np.isfinite(other).all()), "faces": int(len(mesh.faces)),
                  "cubeness": [cubic.metrics["cubeness_before"], cubic.metrics["cubeness_after"]],
                  "video": str(video)}))"""


def step_api(w: Path, device: str, c: Check):
    log = w / "api.log"
    rc, s = run([sys.executable, "-c", API, str(w / "api"), device], log, 300)
    if c.that(rc == 0, "exit 0"):
        lines = [ln for ln in log.read_text().splitlines() if ln.startswith("{")]
        r = json.loads(lines[-1]) if lines else {}
        c.values.update({k: r.get(k) for k in ("psnr", "cubeness")})
        c.that(str(r.get("device", "")).startswith(device), f"trained on {device}")
        c.that(r.get("image") == [32, 32, 3] and 0.05 < r.get("image_mean", 0) < 0.99, "render(0)")
        c.that(bool(r.get("other_finite")), "render(c2w=...)")
        c.that(r.get("faces", 0) > 100, "extract()")
        cub = r.get("cubeness") or [0, 0]
        c.that(cub[0] > cub[1], "stylize(): cubeness drops")
        c.that(Path(r.get("video", "")).is_file(), "video()")
    return s


def step_tests(w: Path, device: str, c: Check):
    log = w / "tests.log"
    # the test files that hold CUDA tests (the others need not even import)
    files = sorted(str(f.relative_to(ROOT)) for f in (ROOT / "tests").glob("test_*.py")
                   if "mark.cuda" in f.read_text())
    rc, s = run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-m", "cuda", *files],
                log, 500)
    tail = log.read_text().strip().splitlines()[-1:] if log.is_file() else []
    c.values["pytest"] = tail[0] if tail else ""
    c.that(rc == 0, "all CUDA tests pass")
    return s


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--work", default="/tmp/picawarp_smoke", help="folder for the runs and logs")
    p.add_argument("--device", default="cuda", choices=["cuda", "cpu"])
    p.add_argument("--steps", nargs="+", default=list(STEPS), choices=STEPS)
    p.add_argument("--out", default="benchmarks/results/gpu_smoke.json")
    args = p.parse_args(argv)
    work = Path(args.work).resolve()
    work.mkdir(parents=True, exist_ok=True)
    env = {"python": platform.python_version(), "device": args.device}
    try:
        import torch
        import warp
        env.update(torch=torch.__version__, warp=warp.__version__,
                   gpu=torch.cuda.get_device_name() if torch.cuda.is_available() else None)
    except Exception:
        pass
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    results, t_all = [], time.perf_counter()
    print(f"{'step':<9} {'seconds':>8}  {'result':<6} values / failed checks", flush=True)
    for name in args.steps:
        c = Check()
        try:
            seconds = globals()[f"step_{name}"](work, args.device, c)
        except Exception as e:  # a check that could not be made is a failed one
            seconds = 0.0
            c.that(False, f"{type(e).__name__}: {e}")
        ok = not c.failed
        results.append({"step": name, "seconds": round(seconds, 1), "ok": ok, "values": c.values,
                        "passed": c.passed, "failed": c.failed})
        detail = "; ".join(c.failed) if c.failed else json.dumps(c.values)
        print(f"{name:<9} {seconds:>8.1f}  {'ok' if ok else 'FAILED':<6} {detail}", flush=True)
        total = time.perf_counter() - t_all  # (written after every step: a run cut short keeps its table)
        out.write_text(json.dumps({"env": env, "total_seconds": round(total, 1), "steps": results},
                                  indent=2))
    print(f"{'total':<9} {total:>8.1f}  {'ok' if all(r['ok'] for r in results) else 'FAILED'}")
    return 0 if all(r["ok"] for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
