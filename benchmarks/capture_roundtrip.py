"""A capture made from one of picawarp's own datasets the way a real one looks, trained against
the original folder on an equal budget.

    python benchmarks/capture_roundtrip.py [--mesh MESH] [--res 100] [--seconds 180] [--out DIR]

1. ``python -m picawarp.make_dataset MESH`` renders the source at twice ``--res`` (100 training
   views, 8 test views, as NeRF-synthetic PNGs with alpha).
2. The capture: every view moved by the similarity x' = 3.7 R x + (10, -4, 7) (R: 50 degrees
   about (1, 2, 3)); photos seen through an OPENCV lens (k1 -0.12, k2 0.03, p1 0.001,
   p2 -0.0015: each photo pixel, 2 x 2 supersampled, takes the source's colour at its
   undistorted position, bilinearly), composited on a noisy non-white backdrop and saved as
   JPEG (quality 90); binary masks (alpha >= 0.5) as PNG; one nerfstudio ``transforms.json``
   with ``train_filenames`` / ``test_filenames`` (the source's splits).
3. ``python -m picawarp.train --stage2 off --max-seconds S`` on the original folder
   (``--downscale 2``: the same --res) and then on the capture, one after the other.
4. ``python -m picawarp.extract`` of both runs; Chamfer distance (``geometry.metrics``, over the
   reference's bounding-box diagonal) of the original run's mesh against the source mesh, and
   of the capture run's mesh (in the capture's coordinates) against the source mesh moved by
   the same similarity.
5. PSNR: each run's own test PSNR (the capture's against its JPEG test photos), and the capture
   run's field rendered at the source's pinhole test cameras (mapped into its scene) against the
   source's PNG test views, the images the original run is measured on.

Writes OUT/capture_roundtrip.json and prints a table.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import torch
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from picawarp.data import distortion, nerf_synthetic, scenes  # noqa: E402
from picawarp.geometry import metrics  # noqa: E402
from picawarp.nerf.render import render_image  # noqa: E402

SIM_SCALE = 3.7
SIM_AXIS, SIM_ANGLE = (1.0, 2.0, 3.0), math.radians(50)
SIM_SHIFT = np.array([10.0, -4.0, 7.0])
COEFFS = np.array([-0.12, 0.03, 0.001, -0.0015, 0.0])
JPEG_QUALITY = 90


def similarity_rotation() -> np.ndarray:
    return trimesh.transformations.rotation_matrix(SIM_ANGLE, SIM_AXIS)[:3, :3]


def move_points(x):
    return SIM_SCALE * np.asarray(x) @ similarity_rotation().T + SIM_SHIFT


def move_camera(c2w: np.ndarray) -> np.ndarray:
    out = np.array(c2w, np.float64)
    out[:3, :3] = similarity_rotation() @ out[:3, :3]
    out[:3, 3] = move_points(out[None, :3, 3])[0]
    return out


def backdrop(H: int, W: int, seed: int) -> np.ndarray:
    """A non-white, non-uniform backdrop: a colour gradient with per-pixel noise."""
    rng = np.random.default_rng(seed)
    v, u = np.meshgrid(np.linspace(0, 1, H), np.linspace(0, 1, W), indexing="ij")
    base = np.stack([0.35 + 0.25 * u, 0.45 + 0.1 * np.sin(6 * v), 0.30 + 0.3 * v], -1)
    return np.clip(base + rng.normal(0, 0.03, base.shape), 0, 1)


def bilinear(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """image (H, W, C) at continuous pixel coordinates (pixel centres at +0.5); zero outside."""
    H, W = image.shape[:2]
    padded = np.pad(image, ((1, 1), (1, 1), (0, 0)))
    x, y = x - 0.5 + 1, y - 0.5 + 1
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    out = np.zeros(x.shape + (image.shape[2],))
    for dy, wy in ((0, 1 - fy), (1, fy)):
        for dx, wx in ((0, 1 - fx), (1, fx)):
            xi, yi = np.clip(x0 + dx, 0, W + 1), np.clip(y0 + dy, 0, H + 1)
            out += wx * wy * padded[yi, xi]
    return out


def distorted_photo(rgba_2x: np.ndarray, K: np.ndarray, R: int) -> np.ndarray:
    """(R, R, 4) premultiplied RGBA of the source view through the OPENCV lens: 2 x 2 sub-pixel
    samples per photo pixel, each the source (twice the size, pinhole) at its undistorted spot."""
    premult = rgba_2x.astype(np.float64) / 255.0
    premult[..., :3] *= premult[..., 3:]
    acc = np.zeros((R, R, 4))
    for sy in (0.25, 0.75):
        for sx in (0.25, 0.75):
            v, u = np.meshgrid(np.arange(R) + sy, np.arange(R) + sx, indexing="ij")
            px = torch.tensor(np.stack([u.ravel(), v.ravel()], -1))
            pin = distortion.undistort_pixels(px, torch.tensor(K), torch.tensor(COEFFS)).numpy()
            acc += bilinear(premult, 2 * pin[:, 0], 2 * pin[:, 1]).reshape(R, R, 4)
    return acc / 4


def make_capture(source: Path, out: Path, R: int) -> dict:
    meta_train = json.loads((source / "transforms_train.json").read_text())
    frames, names = [], {"train": [], "test": []}
    K = None
    for split in ("train", "test"):
        s = nerf_synthetic.load_split(source, split)
        K2 = s.intrinsics[0].double().numpy()
        K = K2 / 2  # the photo's intrinsics at R
        for i, path in enumerate(s.file_names):
            rgba = iio.imread(path)
            photo = distorted_photo(rgba, K, R)
            a = photo[..., 3]
            rgb = photo[..., :3] + (1 - a[..., None]) * backdrop(R, R, seed=len(frames))
            name = f"frame_{len(frames):05d}"
            (out / "images").mkdir(parents=True, exist_ok=True)
            (out / "masks").mkdir(parents=True, exist_ok=True)
            iio.imwrite(out / "images" / f"{name}.jpg", np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8),
                        extension=".jpg", quality=JPEG_QUALITY)
            iio.imwrite(out / "masks" / f"{name}.png", ((a >= 0.5) * 255).astype(np.uint8), extension=".png")
            frames.append({"file_path": f"images/{name}.jpg", "mask_path": f"masks/{name}.png",
                           "transform_matrix": move_camera(s.c2w[i].double().numpy()).tolist()})
            names[split].append(f"images/{name}.jpg")
    meta = {"camera_model": "OPENCV", "fl_x": K[0], "fl_y": K[1], "cx": K[2], "cy": K[3], "w": R, "h": R,
            **dict(zip(("k1", "k2", "p1", "p2"), COEFFS[:4].tolist())), "frames": frames,
            "train_filenames": names["train"], "test_filenames": names["test"]}
    (out / "transforms.json").write_text(json.dumps(meta, indent=1))
    return {"normalization_of_source": meta_train.get("picawarp_normalization"),
            "frames": len(frames), "intrinsics": K.tolist()}


def run(cmd: list, log: Path) -> float:
    t0 = time.time()
    with open(log, "w") as f:
        subprocess.run(cmd, check=True, stdout=f, stderr=subprocess.STDOUT)
    return time.time() - t0


def cross_psnr(run_dir: Path, source: Path, device: str) -> list:
    """The capture run's field at the source's test cameras (pinhole), against the source's
    test PNGs at --res."""
    from picawarp.train.checkpoint import load_field, run_normalization

    trained = load_field(run_dir / "checkpoint.pt", device=device)
    norm = run_normalization(run_dir, trained.config)
    s, offset = norm["scale"], np.array(norm["offset"])
    test = nerf_synthetic.load_split(source, "test", downscale=2)
    sampler = trained.sampler(device)
    bg = torch.ones(3)
    psnrs = []
    for i in range(len(test)):
        c2w = move_camera(test.c2w[i].double().numpy())
        c2w[:3, 3] = s * (c2w[:3, 3] - offset)
        out = render_image(trained.field, torch.tensor(c2w, dtype=torch.float32), test.intrinsics[i],
                           test.H, test.W, trained.box, sampler, bg, device=device)
        psnrs.append(metrics.psnr(out.color.cpu(), test.images[i]))
    return psnrs


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--mesh", default=str(Path.home() / ".cache/picawarp/meshes/data/meshes/bunny00.off"),
                   help="source mesh (or 'builtin')")
    p.add_argument("--res", type=int, default=100)
    p.add_argument("--views", type=int, default=100)
    p.add_argument("--test", type=int, default=8)
    p.add_argument("--seconds", type=float, default=180)
    p.add_argument("--extract-res", type=int, default=256)
    p.add_argument("--device", default="auto")
    p.add_argument("--out", default="benchmarks/results/capture_roundtrip")
    args = p.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    py = sys.executable
    source, capture = out / "source", out / "capture"
    if not (source / "transforms_train.json").exists():
        run([py, "-m", "picawarp.make_dataset", args.mesh, str(source), "--res", str(2 * args.res),
             "--views", str(args.views), "--val", "2", "--test", str(args.test), "--quiet",
             "--device", args.device, "--overwrite"], out / "make_dataset.log")
    if not (capture / "transforms.json").exists():
        info = make_capture(source, capture, args.res)
    else:
        info = {}
    budget = ["--stage2", "off", "--max-seconds", str(args.seconds), "--turntable-frames", "0",
              "--device", args.device, "--overwrite"]
    results = {"command": " ".join(sys.argv), "mesh": args.mesh, "res": args.res, "views": args.views,
               "test_views": args.test, "seconds": args.seconds, "host": platform.processor() or platform.machine(),
               "cpus": os.cpu_count(), "capture": info, "runs": {}}
    ref_source = scenes.denormalize_mesh(scenes.load_mesh(source / scenes.SCENE_MESH_FILE),
                                         json.loads((source / "transforms_train.json").read_text())
                                         ["picawarp_normalization"])
    ref_moved = scenes.load_mesh(source / scenes.SCENE_MESH_FILE)
    ref_moved.vertices = move_points(ref_moved.vertices)
    for name, data, extra, ref in (("original", source, ["--downscale", "2"], ref_source),
                                   ("capture", capture / "transforms.json", [], ref_moved)):
        run_dir = out / f"run_{name}"
        wall = run([py, "-m", "picawarp.train", "--data", str(data), "--out", str(run_dir), *budget, *extra],
                   out / f"train_{name}.log")
        m = json.loads((run_dir / "metrics.json").read_text())
        r = {"test_psnr": m["test_psnr"], "iterations": m["iterations"], "train_seconds": m["train_seconds"],
             "wall_seconds": wall, "device": m["device"], "reference_bounds": np.asarray(ref.bounds).tolist()}
        try:
            run([py, "-m", "picawarp.extract", str(run_dir), "--res", str(args.extract_res), "--overwrite",
                 "--device", args.device], out / f"extract_{name}.log")
            mesh = trimesh.load(run_dir / "mesh.ply", process=False)
            r.update(chamfer_over_diagonal=metrics.chamfer_distance(mesh, ref),
                     mesh_bounds=np.asarray(mesh.bounds).tolist())
        except subprocess.CalledProcessError:
            r["chamfer_over_diagonal"] = None
            r["extract_error"] = (out / f"extract_{name}.log").read_text().strip().splitlines()[-1]
        if name == "capture":
            r["capture_record"] = json.loads((run_dir / "capture.json").read_text())
            device = "cuda" if "cuda" in m["device"] else "cpu"
            per_view = cross_psnr(run_dir, source, device)
            r["psnr_on_source_test_views"] = float(np.mean(per_view))
        else:
            r["psnr_on_source_test_views"] = m["test_psnr"]
        results["runs"][name] = r
    with open(out / "capture_roundtrip.json", "w") as f:
        json.dump(results, f, indent=2)
    print(f"| run | steps in {args.seconds:g} s | own test PSNR | PSNR on the source's test views | "
          "Chamfer / diagonal |")
    print("| --- | --- | --- | --- | --- |")
    for name, r in results["runs"].items():
        chamfer = "n/a" if r["chamfer_over_diagonal"] is None else f"{100 * r['chamfer_over_diagonal']:.3f}%"
        print(f"| {name} | {r['iterations']} | {r['test_psnr']:.2f} dB | {r['psnr_on_source_test_views']:.2f} dB "
              f"| {chamfer} |")


if __name__ == "__main__":
    main()
