"""Check a dataset from ``render_nerf_synthetic.py`` against picawarp's camera conventions.

    python benchmarks/blender/check_dataset.py DIR [DIR ...] [--splits train val test]

For every split it loads the folder with ``picawarp.data.load_split`` (the loader training
uses) and checks, per view:

* centre ray: the ray through the image centre (pinhole, OpenGL axes, as ``ops.camera_rays``
  builds it) passes within ``--max-centre-miss`` of the origin (cameras look at it);
* bbox projection: the scene's bounding box from ``scene.json`` (8 corners), projected with
  the view's transform_matrix and intrinsics, encloses every pixel of alpha > 0.5;
* silhouette: ``scene_mesh.ply`` (the geometry Blender rendered) ray-cast with
  ``picawarp.scenes.render_mesh`` from the same camera gives the same silhouette as the PNG's
  alpha: IoU of the alpha > 0.5 masks at least ``--min-iou``.

Prints one line per split and exits 1 if any check fails, 0 otherwise.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import trimesh

from picawarp.data.nerf_synthetic import SPLITS, load_split
from picawarp.data.scenes import render_mesh


def centre_ray_miss(c2w: np.ndarray, intrinsics: np.ndarray, H: int, W: int) -> np.ndarray:
    """(N,) distance from the origin of the ray through pixel (W/2, H/2) of each camera."""
    fx, fy, cx, cy = intrinsics.T
    d_cam = np.stack([(W / 2 - cx) / fx, -(H / 2 - cy) / fy, -np.ones_like(fx)], axis=1)
    d = np.einsum("nij,nj->ni", c2w[:, :3, :3], d_cam)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = c2w[:, :3, 3]
    return np.linalg.norm(o - np.sum(o * d, axis=1, keepdims=True) * d, axis=1)


def project(points: np.ndarray, c2w: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """(P, 2) pixel coordinates (u right, v down) of world points in one camera."""
    w2c = np.linalg.inv(c2w)
    p = points @ w2c[:3, :3].T + w2c[:3, 3]
    fx, fy, cx, cy = intrinsics
    depth = -p[:, 2]  # OpenGL: the camera looks down -Z
    if np.any(depth <= 0):
        raise ValueError("a bbox corner lies behind the camera")
    return np.stack([cx + fx * p[:, 0] / depth, cy - fy * p[:, 1] / depth], axis=1)


def check_split(folder: Path, split: str, mesh, corners, args) -> bool:
    data = load_split(folder, split)
    c2w = data.c2w.double().numpy()
    intr = data.intrinsics.double().numpy()
    alpha = data.alpha.numpy()
    miss = centre_ray_miss(c2w, intr, data.H, data.W)

    outside = []
    v, u = np.mgrid[0:data.H, 0:data.W] + 0.5
    for i in range(len(data)):
        uv = project(corners, c2w[i], intr[i])
        (u0, v0), (u1, v1) = uv.min(0), uv.max(0)
        mask = alpha[i] > 0.5
        inside = (u >= u0 - 0.5) & (u <= u1 + 0.5) & (v >= v0 - 0.5) & (v <= v1 + 0.5)
        outside.append(int(np.sum(mask & ~inside)))

    rgba, _ = render_mesh(mesh, c2w, intr, data.H, data.W, supersample=3, device="cpu")
    cast = rgba[..., 3].numpy() > 0.5
    mask = alpha > 0.5
    iou = (cast & mask).sum((1, 2)) / np.maximum((cast | mask).sum((1, 2)), 1)
    coverage = mask.mean((1, 2))

    ok = miss.max() <= args.max_centre_miss and max(outside) == 0 and iou.min() >= args.min_iou
    print(f"{folder.name} {split}: {len(data)} views {data.W}x{data.H}, "
          f"object covers {coverage.min():.1%}-{coverage.max():.1%}; centre ray misses origin by "
          f"<= {miss.max():.2e}; alpha pixels outside projected bbox: {max(outside)}; "
          f"silhouette IoU vs mesh ray cast: mean {iou.mean():.3f}, min {iou.min():.3f} "
          f"(view {int(iou.argmin())}) -> {'ok' if ok else 'FAIL'}", flush=True)
    return ok


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("folders", nargs="+", type=Path, help="dataset folders")
    parser.add_argument("--splits", nargs="+", choices=SPLITS, default=list(SPLITS))
    parser.add_argument("--max-centre-miss", type=float, default=1e-4,
                        help="largest allowed distance of a centre ray from the origin")
    parser.add_argument("--min-iou", type=float, default=0.9,
                        help="smallest allowed silhouette IoU against the mesh ray cast")
    args = parser.parse_args(argv)
    ok = True
    for folder in args.folders:
        info = json.loads((folder / "scene.json").read_text())
        lo, hi = np.array(info["bbox_min"]), np.array(info["bbox_max"])
        corners = np.array([[(lo, hi)[(k >> a) & 1][a] for a in range(3)] for k in range(8)])
        mesh = trimesh.load(folder / "scene_mesh.ply", process=False)
        for split in args.splits:
            ok &= check_split(folder, split, mesh, corners, args)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
