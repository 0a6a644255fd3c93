"""Cubic stylization of radiance fields, every variant on one protocol: the table of docs/stylization.md.

    python benchmarks/stylize_quality.py --scenes builtin bunny cow fandisk \
        --variants original deform cubify --out benchmarks/results/stylize_quality.json

Per scene: a stage-1 NeRF is trained ONCE (cached in --runs/SCENE, reused by every variant) on
renders of the scene's mesh; then each variant stylizes it and is measured on the same metrics:

- cubeness of the extracted mesh (level set at geometry's default threshold, --res lattice),
  and of that mesh after 20 Taubin smoothing steps (``cubeness_smooth``: the shape's cubeness
  without facet-scale staircases and NeRF bumps, which lower or raise the raw one);
- Chamfer / Hausdorff to the stage-1 mesh (reference-diagonal units), volume ratio;
- connected components, largest component's area share, watertight;
- mean test-view opacity relative to stage 1, and test PSNR (against the ground-truth renders).

Variants: ``original`` (L_NeRF + lambda L_n on the whole jittered grid, via the trainer; metrics
along the stage-2 steps), ``original-blur`` (the same with an fd step of 2 cells), ``deform``
(picawarp.stylize, metrics along its steps), ``surface`` (the direct formulation with the
cubeness term as an opacity-weighted mean over the rays' expected termination points), ``cubify`` (Liu & Jacobson at lambda 0.2 on the
stage-1 mesh, and ``cubify-source`` on the source mesh: the bars). Meshes of the CGAL data set
(bunny00, cow, fandisk, ...) are fetched in the setup (apt-get download libcgal-demo) and cached
under ~/.cache/picawarp/meshes; nothing is committed.
"""

from __future__ import annotations

import argparse
import json
import os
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

from picawarp.warp_ops import bridge
from picawarp.stylize import cubify
from picawarp.geometry import extraction
from picawarp.stylize import guided
from picawarp.geometry import metrics
from picawarp.data import scenes
from picawarp.stylize import learned
from picawarp.stylize.deformed import save_deformation
from picawarp.data import images  # noqa: E402
from picawarp.nerf.render import StratifiedSampler, render_image, render_rays  # noqa: E402
from picawarp.train.run import load_views, dataset_box  # noqa: E402
from picawarp.train.trainer import Trainer
from picawarp.nerf.render import background_color
from picawarp.train.checkpoint import load_checkpoint, load_field  # noqa: E402

MESH_CACHE = Path.home() / ".cache" / "picawarp" / "meshes"
CGAL_DATA = "usr/share/doc/libcgal-dev/data.tar.gz"
PYTHON = sys.executable
DEFAULT_PICA_WEIGHT = 1e-3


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


def stage1_run(scene: str, runs: Path, args) -> Path:
    """runs/SCENE with a trained stage-1 checkpoint, trained here if absent."""
    run = runs / scene
    if (run / "checkpoint.pt").exists():
        return run
    cmd = [PYTHON, "-m", "picawarp.train", "--out", str(run), "--res", str(args.image_res),
           "--iters", str(args.stage1_iters),
           "--density-activation", "softplus", "--turntable-frames", "0", "--test-views", "5",
           "--overwrite"]
    if scene != "builtin":
        cmd += ["--mesh", str(cgal_mesh(scene))]
    subprocess.run(cmd, check=True, cwd=ROOT, env=dict(os.environ, OMP_NUM_THREADS="1"))
    return run


# ---- measurements ------------------------------------------------------------------------------

class Scene:
    """A stage-1 run ready to measure against: field, views, threshold, stage-1 mesh and opacity."""

    def __init__(self, run: Path, args):
        self.run, self.args = run, args
        self.trained = load_field(run / "checkpoint.pt")
        self.cfg = self.trained.config
        root = run / "dataset"
        self.test, split = load_views(root, "test", self.cfg, "cpu")
        self.box = self.trained.box
        self.threshold = extraction.default_threshold(self.box, self.cfg.samples)
        self.sampler = StratifiedSampler(self.cfg.samples)
        self.background = background_color(self.cfg.background)
        self.source = trimesh.load(root / "scene_mesh.ply", process=False)
        self.stage1_mesh = self.extract(self.trained.field.sigma)
        self.stage1_opacity = self.appearance(self.trained.field)["opacity"]

    def extract(self, sigma_fn) -> trimesh.Trimesh:
        return extraction.extract_mesh(sigma_fn, self.box, self.threshold, self.args.res).scene_mesh

    @torch.no_grad()
    def appearance(self, field_fn) -> dict:
        psnrs, opacity = [], []
        for i in range(min(self.args.test_views, len(self.test))):
            out = render_image(field_fn, self.test.c2w[i], self.test.intrinsics[i], self.test.height,
                               self.test.width, torch.tensor(self.box), self.sampler, self.background)
            psnrs.append(metrics.psnr(out.color.clamp(0, 1), self.test.images[i]))
            opacity.append(float(out.opacity.mean()))
        return {"psnr": float(np.mean(psnrs)), "opacity": float(np.mean(opacity))}

    def measure_mesh(self, mesh) -> dict:
        n, largest = metrics.connected_components(mesh)
        smooth = trimesh.smoothing.filter_taubin(mesh.copy(), iterations=20)
        return {"cubeness": metrics.mesh_cubeness(mesh), "cubeness_smooth": metrics.mesh_cubeness(smooth),
                "euler_largest": extraction.largest_component(mesh).euler_number,
                "chamfer": metrics.chamfer_distance(mesh, self.stage1_mesh),
                "hausdorff": metrics.hausdorff_distance(mesh, self.stage1_mesh),
                "volume_ratio": metrics.volume_ratio(mesh, self.stage1_mesh),
                "components": n, "largest_area": largest, "watertight": metrics.is_watertight(mesh)}

    def measure(self, field_fn, sigma_fn, step: int) -> dict:
        try:
            record = self.measure_mesh(self.extract(sigma_fn))
        except Exception as e:  # an empty level set: the geometry vaporized
            record = {"cubeness": float("nan"), "error": str(e).splitlines()[0]}
        record.update(self.appearance(field_fn))
        record["opacity_ratio"] = record["opacity"] / self.stage1_opacity
        record["step"] = step
        return record


def picture(scene: Scene, field_fn, sigma_fn, path: Path) -> None:
    """[render of test view 0 | shaded extracted mesh from the same camera] as a PNG."""
    with torch.no_grad():
        out = render_image(field_fn, scene.test.c2w[0], scene.test.intrinsics[0], scene.test.height,
                           scene.test.width, torch.tensor(scene.box), scene.sampler, scene.background)
    panels = [out.color.clamp(0, 1).numpy()]
    try:
        mesh = scene.extract(sigma_fn)
        mesh.visual.face_colors = (200, 200, 200, 255)
        rgba, _ = scenes.render_mesh(mesh, scene.test.c2w[0].numpy(), 2 * scene.test.intrinsics[0].numpy(),
                                     2 * scene.test.height, 2 * scene.test.width, device="cpu")
        rgba = rgba[0].numpy()
        rgb = rgba[..., :3] * rgba[..., 3:] + (1 - rgba[..., 3:])
        panels.append(rgb.reshape(scene.test.height, 2, scene.test.width, 2, 3).mean((1, 3)))
    except Exception:
        panels.append(np.ones_like(panels[0]))
    images.write_png(path, images.side_by_side(*panels))


def strip(img_dir: Path, name: str) -> None:
    """img_dir/NAME.png: the scene's pictures stacked (stage 1 first, then the variants by name),
    each row [render of test view 0 | extracted mesh from that camera]."""
    import imageio.v3 as iio

    files = sorted(img_dir.glob(f"{name}_*.png"), key=lambda f: (not f.stem.endswith("stage1"), f.stem))
    iio.imwrite(img_dir / f"{name}.png", np.concatenate([iio.imread(f) for f in files], 0))


# ---- variants --------------------------------------------------------------------------------

def run_original(scene: Scene, args, fd_cells: float, surface: bool = False) -> list:
    """The trainer's stage 2 (L_NeRF + lambda L_n over the whole jittered grid, fd step
    ``fd_cells`` cells), or with ``surface`` :func:`surface_step`; measured every --eval-every
    steps."""
    cfg = scene.cfg
    cfg.stage2_iters, cfg.pica_weight, cfg.grid = args.stage2_iters, args.pica_weight, args.grid
    cfg.grad_threshold, cfg.grad_mode = "mean", "fd"
    width = 2.0 * max(abs(v) for c in scene.box for v in c)
    cfg.fd_step = fd_cells * width / args.grid
    cfg.rays = 512
    train, split = load_views(scene.run / "dataset", "train", cfg, "cpu")
    trainer = Trainer(cfg, train, dataset_box(cfg, split), torch.device("cpu"))
    trainer.load(load_checkpoint(scene.run / "checkpoint.pt"))
    trainer.begin_stage2()
    history = []
    for k in range(args.stage2_iters + 1):
        if k % args.eval_every == 0 or k == args.stage2_iters:
            trainer.field.eval()
            history.append(scene.measure(trainer.field, trainer.field.sigma, k))
            trainer.field.train()
            print(f"  original step {k}: {short(history[-1])}", flush=True)
        if k < args.stage2_iters and surface:
            surface_step(trainer, args.surface_weight)
        elif k < args.stage2_iters:
            trainer.train_step()
    trainer.field.eval()
    return history, trainer.field, trainer.field.sigma


def surface_step(trainer: Trainer, weight: float) -> None:
    """One step of L_NeRF + weight * sum_r w_r |n(x_r)|_1 / sum_r w_r: n the normalized grad sigma
    (autograd, double backward) at the expected termination points x_r = o_r + depth_r d_r of the
    batch's rays, w_r their opacity (the surface measure); rays with opacity < 0.5 left out."""
    for group in trainer.optimizer.param_groups:
        group["lr"] = trainer.learning_rate()
    trainer.optimizer.zero_grad(set_to_none=True)
    rays, target = trainer._batch()
    out = render_rays(trainer.field, rays, trainer.sampler, trainer.background, seed=trainer.step)
    loss = torch.mean((out.color - target) ** 2)
    keep = out.opacity.detach() > 0.5
    if keep.any():
        w = out.opacity.detach()[keep]
        x = (rays.origins[keep] + out.depth.detach()[keep, None] / w[:, None] * rays.dirs[keep])
        x = x.detach().requires_grad_(True)
        (g,) = torch.autograd.grad(trainer.field.sigma(x).sum(), x, create_graph=True)
        n1 = g.abs().sum(-1) / g.norm(dim=-1).clamp_min(1e-6)
        loss = loss + weight * (w * n1).sum() / w.sum()
    loss.backward()
    trainer.optimizer.step()
    trainer.step += 1


def run_deform(scene: Scene, args) -> list:
    cfg = learned.StylizeConfig(lam=args.deform_lambda, iters=args.deform_iters, res=args.res,
                                freqs=args.deform_freqs, normal_step=args.deform_normal_step,
                                normals=args.deform_normals)
    history = []

    def callback(step, deformed):
        if step % args.eval_every == 0 or step == cfg.iters:
            deformed.eval()
            history.append(scene.measure(deformed, deformed.sigma, step))
            print(f"  deform step {step}: {short(history[-1])}", flush=True)

    result = learned.stylize(scene.trained.field, scene.box, cfg, threshold=scene.threshold,
                             callback=callback)
    save_deformation(scene.run / "deformation.pt", result.field, cfg)
    history[-1]["seconds"] = result.seconds
    return history, result.field, result.field.sigma


def run_guided(scene: Scene, args) -> list:
    """picawarp.guided: Liu & Jacobson on the stage-1 mesh (the same --res lattice as the bar's),
    carried to the field by a lattice deformation."""
    cfg = guided.GuidedConfig(lam=args.guided_lambda, res=args.res, smooth=args.guided_smooth,
                              floaters=args.guided_floaters)
    result = guided.guided_deformation(scene.trained.field.sigma, scene.box, scene.threshold, cfg)
    deformed = guided.guided_field(scene.trained.field, result, scene.box).eval()
    record = scene.measure(deformed, deformed.sigma, result.summary["cubify_iterations"])
    record.update(result.summary)
    print(f"  guided: {short(record)}", flush=True)
    return [record], deformed, deformed.sigma


def run_cubify(scene: Scene, mesh) -> dict:
    """Liu & Jacobson at lambda 0.2 on ``mesh``; its shape metrics against that input mesh."""
    cleaned = guided.clean_mesh(mesh)
    r = cubify.cubify(np.asarray(cleaned.vertices), np.asarray(cleaned.faces), 0.2)
    out = trimesh.Trimesh(r.vertices, r.faces, process=False)
    n, largest = metrics.connected_components(out)
    return {"cubeness_input": metrics.mesh_cubeness(cleaned), "cubeness": metrics.mesh_cubeness(out),
            "chamfer": metrics.chamfer_distance(out, cleaned),
            "hausdorff": metrics.hausdorff_distance(out, cleaned),
            "volume_ratio": metrics.volume_ratio(out, cleaned), "components": n,
            "largest_area": largest, "seconds": r.seconds}


def short(r: dict) -> str:
    keys = ("cubeness", "chamfer", "components", "largest_area", "opacity_ratio", "psnr")
    return " ".join(f"{k}={r[k]:.4g}" for k in keys if k in r and isinstance(r[k], (int, float)))


# ---- main ------------------------------------------------------------------------------------

def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenes", nargs="+", default=["builtin", "bunny00", "cow", "fandisk"])
    p.add_argument("--variants", nargs="+", default=["original", "deform", "cubify"],
                   choices=["original", "original-blur", "surface", "deform", "guided", "cubify"])
    p.add_argument("--runs", type=Path, default=Path.home() / ".cache" / "picawarp" / "stylize_runs")
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "stylize_quality.json")
    p.add_argument("--img-dir", type=Path, default=None, help="pictures per scene and variant")
    p.add_argument("--image-res", type=int, default=64)
    p.add_argument("--stage1-iters", type=int, default=1500)
    p.add_argument("--res", type=int, default=96, help="extraction lattice")
    p.add_argument("--test-views", type=int, default=5)
    p.add_argument("--eval-every", type=int, default=50)
    p.add_argument("--stage2-iters", type=int, default=200, help="original: stage-2 steps")
    p.add_argument("--pica-weight", type=float, default=DEFAULT_PICA_WEIGHT,
                   help="original/surface: lambda (the trainer's default)")
    p.add_argument("--grid", type=int, default=32)
    p.add_argument("--surface-weight", type=float, default=0.05, help="surface: weight of the mean")
    p.add_argument("--deform-iters", type=int, default=300)
    p.add_argument("--deform-lambda", type=float, default=learned.StylizeConfig.lam)
    p.add_argument("--deform-freqs", type=int, default=learned.StylizeConfig.freqs)
    p.add_argument("--deform-normal-step", type=float, default=learned.StylizeConfig.normal_step)
    p.add_argument("--deform-normals", choices=["rotation", "jacobian"],
                   default=learned.StylizeConfig.normals)
    p.add_argument("--guided-lambda", type=float, default=guided.GuidedConfig.lam)
    p.add_argument("--guided-smooth", type=float, default=guided.GuidedConfig.smooth)
    p.add_argument("--guided-floaters", type=float, default=guided.GuidedConfig.floaters,
                   help="guided: pieces under this share of the stage-1 volume are left out (0: none)")
    p.add_argument("--tag", default="", help="appended to the variants' names in the JSON")
    return p.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    torch.set_num_threads(1)
    bridge.init_warp()
    results = json.loads(args.out.read_text()) if args.out.exists() else {}
    for name in args.scenes:
        run = stage1_run(name, args.runs, args)
        scene = Scene(run, args)
        entry = results.setdefault(name, {})
        entry["stage1"] = scene.measure(scene.trained.field, scene.trained.field.sigma, 0)
        print(f"{name} stage 1: {short(entry['stage1'])}", flush=True)
        if args.img_dir:
            picture(scene, scene.trained.field, scene.trained.field.sigma, args.img_dir / f"{name}_stage1.png")
        for variant in args.variants:
            t0 = time.perf_counter()
            if variant == "cubify":
                entry["cubify"] = run_cubify(scene, scene.stage1_mesh)
                entry["cubify-source"] = run_cubify(scene, scene.source)
                print(f"  cubify: {short(entry['cubify'])}; source: {short(entry['cubify-source'])}")
                continue
            if variant == "deform":
                history, f, s = run_deform(scene, args)
            elif variant == "guided":
                history, f, s = run_guided(scene, args)
            else:
                history, f, s = run_original(scene, args, 2.0 if variant == "original-blur" else 0.5,
                                             surface=variant == "surface")
            if variant not in ("deform", "guided") and args.pica_weight != DEFAULT_PICA_WEIGHT:
                variant = f"{variant} (lambda {args.pica_weight:g})"
            variant += args.tag
            entry[variant] = {"history": history, "final": history[-1],
                              "seconds": time.perf_counter() - t0}
            if args.img_dir:
                picture(scene, f, s, args.img_dir / f"{name}_{variant.replace(' ', '_')}.png")
        if args.img_dir:
            strip(args.img_dir, name)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=1, default=float))
    print_table(results)
    print_bars(results)


def print_bars(results: dict) -> None:
    """The bar of issue 5 for every stylized variant, against ``cubify`` on the same stage-1 mesh:
    cubeness <= cubify's + 0.03, Chamfer <= 1.5 x cubify's, largest component >= 99% of the
    area, test-view opacity within 10% of stage 1."""
    print("\n| scene | variant | cubeness (bar) | chamfer (bar) | largest area | opacity ratio | met |")
    print("|---|---|---|---|---|---|---|")
    for name, entry in results.items():
        ref = entry.get("cubify")
        if ref is None:
            continue
        for variant, r in entry.items():
            r = r.get("final", r)
            if variant.startswith("cubify") or variant == "stage1" or "opacity_ratio" not in r:
                continue
            checks = [r["cubeness"] <= ref["cubeness"] + 0.03, r["chamfer"] <= 1.5 * ref["chamfer"],
                      r["largest_area"] >= 0.99, abs(r["opacity_ratio"] - 1) <= 0.1]
            print(f"| {name} | {variant} | {r['cubeness']:.3f} ({ref['cubeness'] + 0.03:.3f}) | "
                  f"{r['chamfer']:.4f} ({1.5 * ref['chamfer']:.4f}) | {r['largest_area']:.3f} | "
                  f"{r['opacity_ratio']:.3f} | {'yes' if all(checks) else 'no'} "
                  f"({''.join('y' if c else 'n' for c in checks)}) |")


def print_table(results: dict) -> None:
    cols = ("cubeness", "cubeness_smooth", "chamfer", "hausdorff", "volume_ratio", "components", "largest_area",
            "opacity_ratio", "psnr")
    print("| scene | variant | " + " | ".join(cols) + " |")
    print("|---" * (len(cols) + 2) + "|")
    for name, entry in results.items():
        for variant, r in entry.items():
            r = r.get("final", r)
            cells = [f"{r[c]:.4g}" if isinstance(r.get(c), (int, float)) else "-" for c in cols]
            print(f"| {name} | {variant} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
