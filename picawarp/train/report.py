"""``python -m picawarp.report RUN``: what stylization did, checkpoint before vs checkpoint after.

Writes RUN/report/ (or --out):

* ``before.ply``, ``after.ply``: each field's surface (``picawarp.geometry``: the default
  threshold ln 2 / delta, vertex colours), in the dataset's world coordinates;
* ``metrics.json`` and ``metrics.md``: cubeness of each mesh and of each field (density
  gradients on its level set), its shape metrics against the reference mesh and the after
  mesh's against the before mesh (Chamfer/Hausdorff in units of the second one's bounding-box
  diagonal, volume/area ratios, components, watertight: ``picawarp.metrics``), and appearance
  on the test views (PSNR, SSIM, mean opacity);
* ``views_{k}.png``: ground truth | before | after of the k-th picture's test view, the fields
  rendered at ``--render-size`` (256) pixels whatever the dataset's size (the ground truth
  enlarged). The pictures (``--pictures``, 3; their test views listed as ``pictures`` in
  metrics.json) are the test views that show the scene as a person photographs an object
  standing on the ground (+Z up): those nearest 27.5 degrees above the horizon
  (``cameras.photo_views``), the nearest first;
* ``normals_{k}.png``: before | after normal maps of the rendered surface: x = o + (depth /
  opacity) d, each pixel's expected termination point, n = normalize(dx/du x dx/dv) (central
  differences over the image, turned to the camera);
* ``grad_normals_{k}.png``: the same with n = -grad sigma / |grad sigma| at x, the normals the
  cubeness loss and the field cubeness see (noisy on a vanilla NeRF);
  both shown as (n + 1) / 2 in world axes, faded to white by the opacity;
* ``turntable.gif`` and ``turntable.mp4``: both radiance fields rendered side by side (before |
  after, ``--render-size`` each, at most 160 px), orbiting the scene about +Z at the test cameras' mean
  distance and elevation, clamped to 20-35 degrees above the horizon (the MP4 where
  imageio-ffmpeg is installed);
* ``mesh_turntable.gif``: both meshes ray-cast (``scenes.MeshRenderer``, clay) side by side;
* ``lambda_strip.png`` (a guided stylization): the first picture's view of the field
  stylized again from the before field at lambda 0 (the before field), 0.2, 0.5, 1 and 2,
  left to right, with the after run's other settings.

The two checkpoints default to RUN/stage1.pt and RUN/checkpoint.pt, the stage-1 and the final
field of a two-stage run; any two checkpoints of a run's scene can be compared. The reference
defaults to the mesh the run's dataset was rendered from (its ``scene_mesh.ply``, the
normalization undone, or the run's ``--mesh`` file).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
import trimesh

from picawarp import checks, files
from picawarp.data import cameras, captures, images, nerf_synthetic, scenes
from picawarp.data.distortion import ray_pixels
from picawarp.geometry import extraction, metrics
from picawarp.nerf.render import background_color
from picawarp.progress import bar as progress_bar
from picawarp.train import stylization
from picawarp.train.checkpoint import (CHECKPOINT, STAGE1_CHECKPOINT, load_field, resolve_device,
                                       run_dataset, run_normalization)
from picawarp.warp_ops import ops

REPORT = "report"
WHICH = ("before", "after")
PICTURE_HEIGHT = 192  # normal maps are enlarged to at least this many rows
RENDER_SIZE = 256  # pixels per side of the fields' renders in views_*.png and the lambda strip
FIELD_TURNTABLE_SIZE = 160  # at most this many pixels per side of each field in turntable.gif/.mp4
#                             (24 frames of two fields: the report's costliest renders)
TURNTABLE_WIDTH = 256  # pixels per mesh in a mesh turntable frame
STRIP_LAMBDAS = (0.0, 0.2, 0.5, 1.0, 2.0)
STRIP_RES = 96  # lattice of the strip's other stylizations (previews: Liu & Jacobson's time
#                 grows with the surface's vertices, about res^2)


# ---- inputs ------------------------------------------------------------------------------

def reference_mesh(reference, root: Path | None, normalization: dict | None, config):
    """(mesh in world coordinates or None, where it came from)."""
    if reference is not None:
        if isinstance(reference, (str, Path)):
            return scenes.load_mesh(reference), str(reference)
        return scenes.as_mesh(reference, "the reference"), "given mesh"
    scene_file = root / scenes.SCENE_MESH_FILE if root is not None else None
    if scene_file is not None and scene_file.is_file():
        mesh = scenes.load_mesh(scene_file)
        mesh = scenes.denormalize_mesh(mesh, normalization) if normalization else mesh
        return mesh, f"{scene_file} (denormalized)" if normalization else str(scene_file)
    if config.mesh and Path(config.mesh).is_file():
        return scenes.load_mesh(config.mesh), str(config.mesh)
    return None, None


def test_split(root: Path | None, run: Path, config) -> nerf_synthetic.Split:
    if root is None:
        raise checks.UserError(f"run {run} has no dataset ({run / 'dataset'} or its --data folder): "
                            f"the report needs its test views")
    return captures.load_split(root, "test", background=background_color(config.background).tolist(),
                               downscale=config.downscale, object_box=config.capture_box,
                               background_model=config.background_model)


# ---- appearance --------------------------------------------------------------------------

def render_view(trained, split: nerf_synthetic.Split, i: int, device, sampler, size: int = None,
                c2w=None):
    """Test view i of ``trained`` rendered with ``sampler`` (the run's own: ``trained.sampler``),
    at the dataset's size or, with ``size``, at ``size`` pixels across (the same camera);
    ``c2w``: another camera pose with view i's intrinsics."""
    H, W, K = split.H, split.W, split.intrinsics[i]
    if size:
        scale = size / W
        H, W, K = max(1, round(H * scale)), size, K * scale
    return trained.render(split.c2w[i] if c2w is None else c2w, K, H, W, sampler, device,
                          pixels=_view_pixels(split, i, H, W, K, c2w, device))


def _view_pixels(split, i, H, W, K, c2w, device):
    """The pixels of test view i's rays: its photo's (lens distortion undone), or None (pixel
    centres) for a pinhole camera or another pose."""
    if c2w is not None or split.distortion is None:
        return None
    return ray_pixels(H, W, K, split.distortion[i], device=device)


def appearance(trained, split: nerf_synthetic.Split, n_views: int, device, keep=(),
               desc: str = "test views", progress: bool = True):
    """({psnr, ssim, opacity: means and per view}, the renders of the views ``keep``, in its
    order)."""
    psnrs, ssims, opacities, kept = [], [], [], {}
    sampler = trained.sampler(device)  # its occupancy grid is rebuilt once, not once a view
    for i in progress_bar(range(n_views), desc=desc, unit="view", enabled=progress):
        out = render_view(trained, split, i, device, sampler)
        color, gt = out.color.cpu(), split.images[i]
        psnrs.append(metrics.psnr(color, gt))
        ssims.append(metrics.ssim(color, gt) if min(split.H, split.W) >= 11 else None)
        opacities.append(float(out.opacity.mean()))
        if i in keep:
            kept[i] = out
    valid = [s for s in ssims if s is not None]
    return {"psnr": float(np.mean(psnrs)), "ssim": float(np.mean(valid)) if valid else None,
            "mean_opacity": float(np.mean(opacities)), "psnr_per_view": psnrs,
            "ssim_per_view": ssims, "opacity_per_view": opacities, "views": n_views}, [kept[i] for i in keep]


def surface_points(trained, split: nerf_synthetic.Split, i: int, rendered, device):
    """(points (H W, 3), ray directions (H W, 3), opacity (H W,)): each pixel's expected
    termination point x = o + (depth / opacity) d."""
    H, W = split.H, split.W
    pixels = ray_pixels(H, W, split.intrinsics[i], None if split.distortion is None
                        else split.distortion[i], device=device)
    cam = torch.zeros(pixels.shape[0], dtype=torch.int32, device=device)
    rays = ops.camera_rays(split.c2w[i:i + 1].to(device), split.intrinsics[i:i + 1].to(device), cam,
                           pixels, trained.box)
    opacity = rendered.opacity.reshape(-1).to(device)
    t = rendered.depth.reshape(-1).to(device) / opacity.clamp(min=1e-6)
    return rays.origins + t[:, None] * rays.dirs, rays.dirs, opacity


def shade_normals(n: torch.Tensor, opacity: torch.Tensor, H: int, W: int) -> np.ndarray:
    """(H, W, 3): (n + 1) / 2 in world axes, blended to white by the opacity."""
    a = opacity.clamp(0, 1)[:, None]
    return (0.5 * (n + 1.0) * a + (1.0 - a)).reshape(H, W, 3).detach().cpu().numpy()


def gradient_normal_map(trained, split: nerf_synthetic.Split, i: int, rendered, device) -> np.ndarray:
    """n = -grad sigma / |grad sigma| at the surface points: the normals the cubeness loss sees."""
    x, _, opacity = surface_points(trained, split, i, rendered, device)
    n = -torch.nn.functional.normalize(extraction.density_gradients(trained.field.sigma, x), dim=-1)
    return shade_normals(n, opacity, split.H, split.W)


def depth_normal_map(trained, split: nerf_synthetic.Split, i: int, rendered, device) -> np.ndarray:
    """n = normalize(dx/du x dx/dv) of the surface points over the image (central differences),
    turned towards the camera: the normals of the geometry a viewer sees."""
    H, W = split.H, split.W
    x, d, opacity = surface_points(trained, split, i, rendered, device)
    x = x.reshape(H, W, 3)
    dv, du = torch.gradient(x, dim=(0, 1)) if min(H, W) > 1 else (x * 0, x * 0)
    n = torch.nn.functional.normalize(torch.linalg.cross(du, dv), dim=-1).reshape(-1, 3)
    n = torch.where(((n * d).sum(-1) > 0)[:, None], -n, n)
    return shade_normals(n, opacity, H, W)


# ---- geometry ----------------------------------------------------------------------------

def geometry_summary(result: extraction.Extraction) -> dict:
    """Cubeness and shape facts of one extracted mesh (world units)."""
    mesh = result.mesh
    components, largest = metrics.connected_components(mesh)
    return {"mesh_cubeness": result.mesh_cubeness, "field_cubeness": result.field_cubeness,
            "threshold": result.threshold, "vertices": int(len(mesh.vertices)),
            "faces": int(len(mesh.faces)), "components": components,
            "largest_component_area_fraction": largest, "watertight": metrics.is_watertight(mesh),
            "area": metrics.surface_area(mesh), "volume": metrics.signed_volume(mesh),
            "extraction_seconds": result.seconds}


def compare_shapes(mesh, reference, samples: int) -> dict:
    """The distance and ratio metrics of ``metrics.shape_report`` (units: reference diagonal)."""
    r = metrics.shape_report(mesh, reference, n=samples)
    keys = ("chamfer", "hausdorff", "volume_ratio", "area_ratio", "reference_cubeness")
    return {k: r[k] for k in keys}


# ---- pictures ----------------------------------------------------------------------------

def field_turntable(fields, split: nerf_synthetic.Split, n_frames: int, device,
                    size: int = RENDER_SIZE, progress: bool = True) -> list:
    """Frames of the radiance fields side by side, each with its own sampler, orbiting."""
    samplers = [f.sampler(device) for f in fields]
    frames = []
    cams = cameras.orbit_cameras(split.c2w, n_frames)
    for c2w in progress_bar(cams, desc="turntable", unit="frame", enabled=progress):
        frames.append(images.side_by_side(*(render_view(f, split, 0, device, s, size, c2w).color.cpu().numpy()
                                            for f, s in zip(fields, samplers))))
    return frames


def lambda_strip(before, after, split: nerf_synthetic.Split, device, size: int = RENDER_SIZE,
                 lambdas=STRIP_LAMBDAS, progress: bool = True, view: int = 0) -> np.ndarray | None:
    """Test view ``view`` of ``before`` stylized by the guided method at each lambda (0: ``before``
    itself; ``after``'s own lambda: ``after``; the others on a lattice of at most
    :data:`STRIP_RES`), the other settings those of ``after``'s stylization; None unless
    ``after`` is a guided stylization."""
    from picawarp.stylize import guided
    from picawarp.stylize.deformed import StylizedField

    if not isinstance(after.field, StylizedField) or after.stylize_config is None:
        return None
    cfg = stylization.recorded_guided_config(after.stylize_config, before.config)
    threshold = after.field.profile.threshold
    cfg = dataclasses.replace(cfg, res=min(cfg.res, STRIP_RES))
    lattice = extraction.density_lattice(before.field.sigma, before.box, cfg.res, device=device)
    prepared = None  # the surface, its denoising and Liu & Jacobson's factorization: one for all lambdas
    panels = []
    for lam in progress_bar(lambdas, desc="lambda strip", unit="lambda", enabled=progress):
        field = before
        if lam == after.stylize_config.get("lam"):
            field = after
        elif lam > 0:
            if prepared is None:
                prepared = guided.prepare_surface(lattice, before.box, threshold, cfg,
                                                  cameras.camera_positions(split.c2w))
            styl = guided.guided_stylization(before.field, before.box, threshold,
                                             dataclasses.replace(cfg, lam=float(lam)), lattice=lattice,
                                             prepared=prepared)
            field = dataclasses.replace(before, field=styl.field.to(device))
        panels.append(render_view(field, split, view, device, field.sampler(device), size).color.cpu().numpy())
    return images.side_by_side(*panels)


def turntable(meshes, split: nerf_synthetic.Split, n_frames: int, device, width: int = TURNTABLE_WIDTH,
              progress: bool = True) -> list:
    """Frames of the scene-space meshes side by side, clay, on white, orbiting the scene."""
    scale = width / split.W
    H, W = max(1, round(split.H * scale)), width
    K = split.intrinsics[0].double() * scale
    renderers = [scenes.MeshRenderer(trimesh.Trimesh(m.vertices, m.faces, process=False), device)
                 for m in meshes]
    frames = []
    for c2w in progress_bar(cameras.orbit_cameras(split.c2w, n_frames), desc="mesh turntable",
                            unit="frame", enabled=progress):
        panels = []
        for r in renderers:
            rgba, _ = r.render(c2w, K, H, W, supersample=2)
            rgba = rgba.cpu().numpy()
            panels.append(rgba[..., :3] * rgba[..., 3:] + (1.0 - rgba[..., 3:]))
        frames.append(images.side_by_side(*panels))
    return frames


def enlarge(image: np.ndarray, min_height: int = PICTURE_HEIGHT) -> np.ndarray:
    """Nearest-neighbour enlargement by the smallest integer k with k H >= min_height (k >= 1):
    test views are often tiny, and each pixel stays a visible square."""
    k = max(1, -(-min_height // image.shape[0]))
    return np.repeat(np.repeat(image, k, axis=0), k, axis=1)


def write_pictures(out: Path, trained: dict, split, renders: dict, device,
                   size: int = RENDER_SIZE, shown=None) -> list[Path]:
    """views_{k}.png (ground truth | before | after, the fields rendered at ``size``);
    normals_{k}.png and grad_normals_{k}.png (before | after), of test view ``shown[k]``
    (``renders[w][k]`` its render; default the first views)."""
    written = []
    samplers = {w: trained[w].sampler(device) for w in WHICH}
    shown = range(len(renders["after"])) if shown is None else shown
    for k, i in enumerate(shown):
        views = [render_view(trained[w], split, i, device, samplers[w], size).color.cpu().numpy()
                 for w in WHICH]
        panels = [images.resize_nearest(split.images[i].numpy(), *views[0].shape[:2]), *views]
        written.append(out / f"views_{k}.png")
        images.write_png(written[-1], images.side_by_side(*panels))
        for name, normal_map in (("normals", depth_normal_map), ("grad_normals", gradient_normal_map)):
            normals = [normal_map(trained[w], split, i, renders[w][k], device) for w in WHICH]
            written.append(out / f"{name}_{k}.png")
            images.write_png(written[-1], images.side_by_side(*map(enlarge, normals)))
    return written


# ---- the table ---------------------------------------------------------------------------

TABLE_ROWS = (  # (label, section, key, format)
    ("mesh cubeness", "geometry", "mesh_cubeness", ".4f"),
    ("field cubeness", "geometry", "field_cubeness", ".4f"),
    ("threshold (sigma)", "geometry", "threshold", ".4g"),
    ("vertices", "geometry", "vertices", "d"),
    ("faces", "geometry", "faces", "d"),
    ("components", "geometry", "components", "d"),
    ("largest component (area)", "geometry", "largest_component_area_fraction", ".4f"),
    ("watertight", "geometry", "watertight", ""),
    ("surface area", "geometry", "area", ".4g"),
    ("volume", "geometry", "volume", ".4g"),
    ("Chamfer to reference", "vs_reference", "chamfer", ".5f"),
    ("Hausdorff to reference", "vs_reference", "hausdorff", ".5f"),
    ("volume / reference", "vs_reference", "volume_ratio", ".4f"),
    ("area / reference", "vs_reference", "area_ratio", ".4f"),
    ("test PSNR (dB)", "appearance", "psnr", ".2f"),
    ("test SSIM", "appearance", "ssim", ".4f"),
    ("mean test opacity", "appearance", "mean_opacity", ".4f"),
)


def _cell(value, fmt: str) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool) or not fmt:
        return str(value)
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return format(value, fmt)


def markdown(report: dict) -> str:
    """The metrics as Markdown: one table before | after, then the after-vs-before distances."""
    b, a = report["before"], report["after"]
    lines = [f"# Stylization report: {report['run']}", "",
             f"before: `{b['checkpoint']}` (step {b['step']}); after: `{a['checkpoint']}` "
             f"(step {a['step']}); reference: {report['reference'] or 'none'}; "
             f"lattice {report['res']}^3; distances in units of the reference's bounding-box diagonal.",
             "", "| metric | before | after |", "|---|---|---|"]
    for label, section, key, fmt in TABLE_ROWS:
        if b.get(section) is None:
            continue
        lines.append(f"| {label} | {_cell(b[section].get(key), fmt)} | {_cell(a[section].get(key), fmt)} |")
    d = report["after_vs_before"]
    lines += ["", "## After against before (units: the before mesh's diagonal)", "",
              "| metric | value |", "|---|---|"]
    lines += [f"| {k} | {_cell(d[k], '.5f')} |" for k in ("chamfer", "hausdorff", "volume_ratio", "area_ratio")]
    return "\n".join(lines) + "\n"


# ---- the report --------------------------------------------------------------------------

def _bar(total: int, desc: str, progress: bool):
    return progress_bar(total=total, desc=desc, unit="chunk", enabled=progress)


def _extract(trained, res, normalization, viewpoints, device, progress, desc):
    with _bar(extraction.lattice_chunks(res), desc, progress) as bar:
        return extraction.extract_trained(trained, res, colors=True, viewpoints=viewpoints,
                                          normalization=normalization, device=device,
                                          progress=bar.update)


# what a report writes into its folder (--overwrite removes these first; nothing else)
REPORT_OUTPUTS = ("views_*.png", "normals_*.png", "grad_normals_*.png", "turntable.gif",
                  "turntable.mp4", "mesh_turntable.gif", "lambda_strip.png", "before.ply",
                  "after.ply", "metrics.json", "metrics.md", files.TEMPORARY)


def write_report(run, before=None, after=None, reference=None, *, res: int = 128, out=None,
                 views: int = 0, pictures: int = 3, turntable_frames: int = 24,
                 render_size: int = RENDER_SIZE, strip: bool = True,
                 samples: int = metrics.DEFAULT_SAMPLES, device="auto", overwrite: bool = False,
                 progress: bool = True) -> dict:
    """Write the report of checkpoint ``before`` vs ``after`` of ``run`` (module docstring).

    before/after default to RUN/stage1.pt and RUN/checkpoint.pt; reference: a mesh file or
    trimesh in world coordinates, default the run's source mesh (None if it has none). Returns
    the metrics (what metrics.json holds) with ``files``, the paths written.
    """
    t0 = time.perf_counter()
    extraction.check_lattice_res(res)  # its memory, before any work
    checks.check_image_size(render_size, render_size, "--render-size")
    if turntable_frames:
        checks.check_frames(turntable_frames, "--turntable-frames")
    run = Path(run)
    paths = {"before": Path(before) if before else run / STAGE1_CHECKPOINT, "after": Path(after) if after else run / CHECKPOINT}
    for w, p in paths.items():
        if not p.is_file():
            raise checks.UserError(f"{w} checkpoint {p} does not exist")
    out = Path(out) if out else run / REPORT
    device = resolve_device(device)
    trained = {w: load_field(p, device) for w, p in paths.items()}
    config = trained["after"].config
    root = run_dataset(run, config)
    split = test_split(root, run, config)
    normalization = run_normalization(run, config)
    ref, ref_name = reference_mesh(reference, root, normalization, config)
    files.prepare_output_dir(out, overwrite, what="report", owned=REPORT_OUTPUTS)
    with files.removed_on_failure(out, REPORT_OUTPUTS):
        viewpoints = cameras.camera_positions(split.c2w)  # the test cameras' positions
        n_views = len(split) if views == 0 else min(views, len(split))
        # the pictures: the measured test views seen as a person photographs an object
        shown = cameras.photo_views(split.c2w[:n_views], min(pictures, n_views))
        report = {"run": str(run), "reference": ref_name, "res": int(res), "device": str(device),
                  "pictures": shown}
        extractions, renders, written = {}, {}, []
        for w in WHICH:
            extractions[w] = _extract(trained[w], res, normalization, viewpoints, device, progress,
                                      f"{w}: density")
            written.append(out / f"{w}.ply")
            extraction.export_mesh(extractions[w].mesh, written[-1])
            look, renders[w] = appearance(trained[w], split, n_views, device, shown,
                                          desc=f"{w}: test views", progress=progress)
            report[w] = {"checkpoint": str(paths[w]), "step": trained[w].step,
                         "geometry": geometry_summary(extractions[w]), "appearance": look,
                         "vs_reference": compare_shapes(extractions[w].mesh, ref, samples) if ref else None}
        report["after_vs_before"] = compare_shapes(extractions["after"].mesh, extractions["before"].mesh, samples)
        written += write_pictures(out, trained, split, renders, device, render_size, shown)
        if turntable_frames:
            frames = field_turntable([trained[w] for w in WHICH], split, turntable_frames, device,
                                     min(render_size, FIELD_TURNTABLE_SIZE), progress)
            written.append(out / "turntable.gif")
            images.write_gif(written[-1], frames)
            if images.write_mp4(out / "turntable.mp4", frames):
                written.append(out / "turntable.mp4")
            written.append(out / "mesh_turntable.gif")
            images.write_gif(written[-1], turntable([extractions[w].scene_mesh for w in WHICH], split,
                                                     turntable_frames, device, progress=progress))
        if strip:
            panel = lambda_strip(trained["before"], trained["after"], split, device, render_size,
                                 progress=progress, view=(shown or cameras.photo_views(split.c2w, 1))[0])
            if panel is not None:
                written.append(out / "lambda_strip.png")
                images.write_png(written[-1], panel)
                report["lambda_strip"] = list(STRIP_LAMBDAS)
        written += [out / "metrics.json", out / "metrics.md"]
        report["files"] = [str(f) for f in written]
        report["seconds"] = time.perf_counter() - t0
        with files.atomic_path(out / "metrics.json") as tmp:
            tmp.write_text(json.dumps(report, indent=2))
        with files.atomic_path(out / "metrics.md") as tmp:
            tmp.write_text(markdown(report))
        return report
