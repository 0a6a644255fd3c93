"""Cubic stylization of radiance fields against Liu & Jacobson on the source shape: the tables of
docs/stylization.md.

    python benchmarks/stylize_quality.py --scenes builtin bunny00 cow fandisk --lambdas 0.2 1.0 \
        --out docs/results/stylize_quality.json --img-dir docs/img/stylize

Per scene, a stage-1 NeRF is trained once with the default run's settings (``python -m
picawarp.train --mesh MESH --stage2 off [--field F]``; cached in --runs/SCENE) on renders of
the scene's mesh. Then, per lambda, the guided stylization of that field (the default stage 2, with its
defaults) is measured against the reference: ``picawarp.stylize.cubify`` at the same lambda on
the *source mesh* (in the run's scene coordinates, its faces split to at most 1.5 extraction
lattice steps so that Liu & Jacobson have the vertices to bend it with, as on the NeRF's own
surface):

- cubeness of the stylized field's extracted mesh (level set at the default threshold, the
  stylization's lattice) and of the reference, and their difference (bar: <= 0.03);
- Chamfer(stylized extraction, reference) / Chamfer(source, reference) (bar: <= 0.5: the field
  moved most of the way to where Liu & Jacobson go); units: the reference's diagonal;
- silhouette IoU of the field's renders against ray-cast renders of the reference from the same
  test cameras (bar: >= 0.9), and the PSNR and SSIM between those renders (colour included);
  stage 1 is measured the same way against renders of the source mesh, and the stylized
  field's PSNR must be within 1.5 dB of stage 1's (bar);
- sharpness: the mean image-gradient magnitude |I(u+1, v) - I(u, v)| + |I(u, v+1) - I(u, v)| of
  the field's renders over that of the reference's renders (bar: >= 0.9 for the stylized
  field; stage 1's against the source says how sharp the NeRF itself is);
- components of the extraction and its largest one's area share; the field's mean test-view
  opacity against stage 1's (bar: within 10%);
- the stage-2 wall time.

``--variants`` adds ablations, at the first lambda: ``no-denoise`` (the stage-1 surface
stylized as extracted).
Meshes of the CGAL data set (bunny00, cow, fandisk) are fetched in the setup (apt-get download
libcgal-demo) and cached under ~/.cache/picawarp/meshes; nothing is committed.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import tarfile
import time
from pathlib import Path

import numpy as np
import torch
import trimesh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from picawarp.data import images, nerf_synthetic, scenes  # noqa: E402
from picawarp.geometry import extraction, metrics  # noqa: E402
from picawarp.stylize import cubify, guided  # noqa: E402
from picawarp.train.checkpoint import TrainedField, load_field  # noqa: E402
from picawarp.warp_ops import bridge  # noqa: E402

MESH_CACHE = Path.home() / ".cache" / "picawarp" / "meshes"
CGAL_DATA = "usr/share/doc/libcgal-dev/data.tar.gz"
PYTHON = sys.executable
SUBDIVIDE_STEPS = 1.5  # longest edge of the reference's source mesh, in lattice steps


# ---- setup: meshes and stage-1 runs -----------------------------------------------------------

def cgal_mesh(name: str) -> Path:
    """data/meshes/NAME.off of Debian's libcgal-demo, downloaded and unpacked once into the cache."""
    path = MESH_CACHE / "data" / "meshes" / f"{name}.off"
    if path.exists():
        return path
    MESH_CACHE.mkdir(parents=True, exist_ok=True)
    debs = sorted(MESH_CACHE.glob("libcgal-demo_*.deb"))
    if not debs:
        subprocess.run(["apt-get", "download", "libcgal-demo"], cwd=MESH_CACHE, check=True)
        debs = sorted(MESH_CACHE.glob("libcgal-demo_*.deb"))
    unpacked = MESH_CACHE / "deb"
    if not (unpacked / CGAL_DATA).exists():
        subprocess.run(["dpkg-deb", "-x", str(debs[-1]), str(unpacked)], check=True)
    with tarfile.open(unpacked / CGAL_DATA) as tar:
        tar.extract(f"data/meshes/{name}.off", MESH_CACHE)
    return path


def stage1_run(scene: str, runs: Path, field: str = "auto") -> Path:
    """runs/SCENE with a trained stage-1 checkpoint (the default run with ``--field field``,
    stage 2 off), trained here if absent."""
    run = runs / scene
    if (run / "checkpoint.pt").exists():
        return run
    cmd = [PYTHON, "-m", "picawarp.train", "--out", str(run), "--stage2", "off", "--field", field,
           "--turntable-frames", "0", "--overwrite"]
    if scene != "builtin":
        cmd += ["--mesh", str(cgal_mesh(scene))]
    subprocess.run(cmd, check=True, cwd=ROOT)
    return run


# ---- the reference ------------------------------------------------------------------------------

def source_mesh(run: Path, max_edge: float) -> trimesh.Trimesh:
    """The mesh the run's dataset was rendered from, in scene coordinates, cleaned, its faces
    split until no edge is longer than ``max_edge`` (face colours kept)."""
    mesh = trimesh.load(run / "dataset" / scenes.SCENE_MESH_FILE, process=False)
    colors = scenes.corner_colors(mesh)[:, 0, :3] if len(mesh.faces) else None
    v, f, index = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=max_edge,
                                                   max_iter=30, return_index=True)
    out = trimesh.Trimesh(v, f, process=False)
    out.visual.face_colors = np.concatenate([np.asarray(colors)[index] * 255,
                                             np.full((len(f), 1), 255)], 1).astype(np.uint8)
    out.merge_vertices()  # splitting leaves duplicates along the old edges
    return out


def reference_stylization(source: trimesh.Trimesh, lam: float) -> tuple[trimesh.Trimesh, float]:
    t0 = time.perf_counter()
    r = cubify.cubify(source.vertices, source.faces, lam, keep_centroid=True)
    out = trimesh.Trimesh(r.vertices, source.faces, process=False)
    out.visual.face_colors = source.visual.face_colors
    return out, time.perf_counter() - t0


# ---- measurements ----------------------------------------------------------------------------

class Scene:
    """A stage-1 run ready to measure: its field, test views, threshold and stage-1 renders."""

    def __init__(self, run: Path, args):
        self.run, self.args = run, args
        self.trained = load_field(run / "checkpoint.pt")
        self.box = self.trained.box
        self.threshold = extraction.default_threshold(self.box, self.trained.config.samples)
        self.test = nerf_synthetic.load_split(run / "dataset", "test", background=[1.0, 1.0, 1.0])
        self.views = list(range(min(args.test_views, len(self.test))))
        step = float(np.max(np.subtract(self.box[1], self.box[0]))) / (args.res - 1)
        self.source = source_mesh(run, SUBDIVIDE_STEPS * step)
        self.stage1_renders = self.render_field(self.trained)

    def render_field(self, trained: TrainedField) -> list:
        sampler = trained.sampler()
        return [trained.render(self.test.c2w[i], self.test.intrinsics[i], self.test.H, self.test.W,
                               sampler) for i in self.views]

    def render_mesh(self, mesh) -> list:
        renderer = scenes.MeshRenderer(mesh, "cpu")
        out = []
        for i in self.views:
            rgba, _ = renderer.render(self.test.c2w[i].numpy(), self.test.intrinsics[i].numpy(),
                                      self.test.H, self.test.W, supersample=3)
            out.append(rgba[0] if rgba.dim() == 4 else rgba)
        return out


def silhouette_iou(field_renders, mesh_renders) -> float:
    inter = union = 0
    for f, m in zip(field_renders, mesh_renders):
        a, b = f.opacity > 0.5, m[..., 3] > 0.5
        inter += int((a & b).sum())
        union += int((a | b).sum())
    return inter / max(union, 1)


def on_white(mesh_render: torch.Tensor) -> torch.Tensor:
    return mesh_render[..., :3] * mesh_render[..., 3:] + (1 - mesh_render[..., 3:])


def render_psnr(field_renders, mesh_renders) -> float:
    return float(np.mean([metrics.psnr(f.color.clamp(0, 1), on_white(m))
                          for f, m in zip(field_renders, mesh_renders)]))


def render_ssim(field_renders, mesh_renders) -> float:
    return float(np.mean([metrics.ssim(f.color.clamp(0, 1), on_white(m))
                          for f, m in zip(field_renders, mesh_renders)]))


def edge_strength(image: torch.Tensor) -> float:
    """Mean |I(u+1, v) - I(u, v)| + |I(u, v+1) - I(u, v)| over the pixels and channels."""
    image = image.double()
    return float((image[1:] - image[:-1]).abs().mean() + (image[:, 1:] - image[:, :-1]).abs().mean())


def sharpness_ratio(field_renders, mesh_renders) -> float:
    """Edge strength of the field's renders over that of the mesh's (1: as sharp)."""
    field = sum(edge_strength(f.color.clamp(0, 1)) for f in field_renders)
    return field / max(sum(edge_strength(on_white(m)) for m in mesh_renders), 1e-12)


def appearance(field_renders, mesh_renders) -> dict:
    return {"psnr_to_reference": render_psnr(field_renders, mesh_renders),
            "ssim_to_reference": render_ssim(field_renders, mesh_renders),
            "sharpness_ratio": sharpness_ratio(field_renders, mesh_renders)}


def measure(scene: Scene, cfg: guided.GuidedConfig, reference: trimesh.Trimesh, ref_renders) -> tuple[dict, TrainedField]:
    t0 = time.perf_counter()
    field, summary = guided.run_guided_stage2(scene.trained, cfg, threshold=scene.threshold)
    seconds = time.perf_counter() - t0
    styl = dataclasses.replace(scene.trained, field=field, stylize_config=cfg.to_dict())
    mesh = extraction.extract_mesh(field.sigma, scene.box, scene.threshold, cfg.res).scene_mesh
    renders = scene.render_field(styl)
    components, largest = metrics.connected_components(mesh)
    opacity = np.mean([float(r.opacity.mean()) for r in renders])
    stage1_opacity = np.mean([float(r.opacity.mean()) for r in scene.stage1_renders])
    record = {
        "cubeness": metrics.mesh_cubeness(mesh),
        "chamfer_to_reference": metrics.chamfer_distance(mesh, reference),
        "silhouette_iou": silhouette_iou(renders, ref_renders),
        **appearance(renders, ref_renders),
        "components": components, "largest_area": largest,
        "opacity_ratio": float(opacity / stage1_opacity), "seconds": seconds,
        "cubeness_stylized_mesh": summary["cubeness_stylized_mesh"],
        "cubeness_denoised": summary["cubeness_denoised"], "cubeness_rest": summary["cubeness_rest"],
        "cubify_iterations": summary["cubify_iterations"], "cubify_seconds": summary["cubify_seconds"],
    }
    return record, styl


def picture(scene: Scene, fields, reference: trimesh.Trimesh, path: Path) -> None:
    """[ground truth | stage 1 | stylized fields... | reference] of test view 0, 256 px each."""
    size = 256
    k = size / scene.test.W
    K = scene.test.intrinsics[0] * k
    panels = [images.resize_nearest(scene.test.images[0].numpy(), size, size)]
    for f in fields:
        panels.append(f.render(scene.test.c2w[0], K, size, size).color.clamp(0, 1).numpy())
    rgba, _ = scenes.MeshRenderer(reference, "cpu").render(scene.test.c2w[0].numpy(), K.numpy(), size, size)
    rgba = rgba[0] if rgba.dim() == 4 else rgba
    panels.append((rgba[..., :3] * rgba[..., 3:] + (1 - rgba[..., 3:])).numpy())
    images.write_png(path, images.side_by_side(*panels))


# ---- main ------------------------------------------------------------------------------------

def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenes", nargs="+", default=["builtin", "bunny00", "cow", "fandisk"])
    p.add_argument("--lambdas", nargs="+", type=float, default=[0.2, 1.0])
    p.add_argument("--variants", nargs="*", default=[], choices=["no-denoise"])
    p.add_argument("--field", choices=["auto", "mlp", "hash"], default="auto",
                   help="the stage-1 runs' field (their other settings: the field's defaults)")
    p.add_argument("--runs", type=Path, default=Path.home() / ".cache" / "picawarp" / "stylize_runs")
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "stylize_quality.json")
    p.add_argument("--img-dir", type=Path, default=None, help="a picture per scene")
    p.add_argument("--res", type=int, default=guided.GuidedConfig.res, help="stylization lattice")
    p.add_argument("--test-views", type=int, default=5)
    return p.parse_args(argv)


BARS = ("cubeness within 0.03", "Chamfer ratio <= 0.5", "IoU >= 0.9", "one component",
        "opacity within 10%", "PSNR within 1.5 dB of stage 1's", "sharpness >= 0.9")


def bars(r: dict, stage1: dict) -> list[bool]:
    return [abs(r["cubeness"] - r["reference_cubeness"]) <= 0.03, r["chamfer_ratio"] <= 0.5,
            r["silhouette_iou"] >= 0.9, r["largest_area"] >= 0.99, abs(r["opacity_ratio"] - 1) <= 0.1,
            r["psnr_to_reference"] >= stage1["psnr_to_reference"] - 1.5, r["sharpness_ratio"] >= 0.9]


def main(argv=None):
    args = parse_args(argv)
    bridge.init_warp()
    results = json.loads(args.out.read_text()) if args.out.exists() else {}
    for name in args.scenes:
        run = stage1_run(name, args.runs, args.field)
        scene = Scene(run, args)
        entry = results.setdefault(name, {})
        stage1_mesh = extraction.extract_mesh(scene.trained.field.sigma, scene.box, scene.threshold,
                                              args.res).scene_mesh
        entry["stage1"] = {"cubeness": metrics.mesh_cubeness(stage1_mesh),
                           "source_cubeness": metrics.mesh_cubeness(scene.source),
                           "chamfer_to_source": metrics.chamfer_distance(stage1_mesh, scene.source),
                           "test_psnr": json.loads((run / "metrics.json").read_text())["test_psnr"],
                           **appearance(scene.stage1_renders, scene.render_mesh(scene.source))}
        print(f"{name}: stage 1 {entry['stage1']}", flush=True)
        pictures = []
        for lam in args.lambdas:
            reference, ref_seconds = reference_stylization(scene.source, lam)
            ref_renders = scene.render_mesh(reference)
            ref_chamfer = metrics.chamfer_distance(scene.source, reference)
            variants = {"guided": guided.GuidedConfig(lam=lam, res=args.res)}
            if "no-denoise" in args.variants and lam == args.lambdas[0]:
                variants["guided (no denoise)"] = guided.GuidedConfig(lam=lam, res=args.res, denoise_iters=0)
            for variant, cfg in variants.items():
                record, styl = measure(scene, cfg, reference, ref_renders)
                record.update({"reference_cubeness": metrics.mesh_cubeness(reference),
                               "reference_chamfer_to_source": ref_chamfer,
                               "chamfer_ratio": record["chamfer_to_reference"] / ref_chamfer,
                               "reference_seconds": ref_seconds})
                record["bars"] = dict(zip(BARS, bars(record, entry["stage1"])))
                entry[f"{variant} lambda {lam:g}"] = record
                print(f"  {variant} lambda {lam:g}: " + " ".join(
                    f"{k}={v:.4g}" for k, v in record.items() if isinstance(v, float)), flush=True)
                if variant == "guided":
                    pictures.append((styl, reference))
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=1, default=float))
        if args.img_dir:
            args.img_dir.mkdir(parents=True, exist_ok=True)
            for (styl, reference), lam in zip(pictures, args.lambdas):
                picture(scene, [scene.trained, styl], reference, args.img_dir / f"{name}_lambda_{lam:g}.png")
    print_table(results)


def print_table(results: dict) -> None:
    print("\n| scene | stylization | cubeness (reference) | Chamfer ratio | silhouette IoU | PSNR / SSIM to reference "
          "| sharpness | components (largest share) | opacity ratio | seconds | bars met |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name, entry in results.items():
        s = entry["stage1"]
        print(f"| {name} | stage 1 (against the source) | {s['cubeness']:.3f} (source {s['source_cubeness']:.3f}) "
              f"| - | - | {s['psnr_to_reference']:.2f} / {s['ssim_to_reference']:.3f} | {s['sharpness_ratio']:.2f} "
              f"| - | 1 | - | test PSNR {s['test_psnr']:.2f} dB, Chamfer to source {s['chamfer_to_source']:.4f} |")
        for variant, r in entry.items():
            if variant == "stage1":
                continue
            met = sum(r["bars"].values())
            print(f"| {name} | {variant} | {r['cubeness']:.3f} ({r['reference_cubeness']:.3f}) | "
                  f"{r['chamfer_ratio']:.2f} | {r['silhouette_iou']:.3f} | {r['psnr_to_reference']:.2f} / "
                  f"{r['ssim_to_reference']:.3f} | {r['sharpness_ratio']:.2f} | "
                  f"{r['components']} ({r['largest_area']:.3f}) | {r['opacity_ratio']:.3f} | "
                  f"{r['seconds']:.0f} | {met} of {len(BARS)}"
                  + ("" if met == len(BARS) else " (not: " + ", ".join(k for k, v in r["bars"].items() if not v) + ")")
                  + " |")


if __name__ == "__main__":
    main()
