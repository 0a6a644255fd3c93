"""A trained run's stage-1 field stylized again (another lambda, regions, pins, the cube's
orientation) without training: ``python -m picawarp.stylize`` and :meth:`picawarp.Run.stylize`.

Writes OUT (default RUN/stylized/): ``checkpoint.pt`` (the stage-1 checkpoint with the
stylization, a stage-2 checkpoint every command reads), ``mesh.ply`` (the stylized surface in
the dataset's world coordinates) and ``metrics.json`` (the settings, cubeness before and after,
Chamfer against the stage-1 surface).
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from picawarp import checks, files
from picawarp.geometry import extraction
from picawarp.stylize.deformed import deformation_state
from picawarp.stylize.guided import run_guided_stage2
from picawarp.stylize.learned import run_stage2
from picawarp.train import stylization
from picawarp.train.checkpoint import (CHECKPOINT, STAGE1_CHECKPOINT, field_from_state,
                                       load_checkpoint, resolve_device, run_normalization)
from picawarp.train.renders import run_viewpoints

OUT = "stylized"
OUTPUTS = (CHECKPOINT, "mesh.ply", "metrics.json", files.TEMPORARY)  # what --overwrite removes first
METHODS = ("guided", "deform")


def stage1_checkpoint(run: Path, given=None) -> Path:
    """``given``, else RUN/stage1.pt, else RUN/checkpoint.pt (a stage-1 run's)."""
    if given:
        return Path(given)
    for name in (STAGE1_CHECKPOINT, CHECKPOINT):
        if (Path(run) / name).exists():
            return Path(run) / name
    raise checks.UserError(f"{run} has no {STAGE1_CHECKPOINT} or {CHECKPOINT}: not a run folder")


def stylize_run(run, checkpoint=None, method: str = "guided", lam: float | None = None,
                regions=None, pins=None, rotation=None, res: int | None = None, iters: int = None,
                out=None, overwrite: bool = False, device=None) -> tuple[Path, dict]:
    """Stylize ``run``'s stage-1 field (``checkpoint``: another one) by ``method`` into ``out``
    (the module docstring); ``regions`` [x0 y0 z0 x1 y1 z1 lambda] and ``pins`` [x0 .. z1]
    boxes and ``rotation`` (degrees about x, y, z) are the guided method's. Every setting left
    None is the run's own (``stylization.guided_config``: the stylization the run made, redone
    where none is changed). Returns (the folder written, the stylization's summary: cubeness
    before and after, Chamfer, ...). On ``device`` (None: CUDA where there is one, else the CPU)."""
    run = Path(run)
    if method not in METHODS:
        raise checks.UserError(f"unknown stylization method {method!r}: {' or '.join(METHODS)}")
    if lam is not None:
        checks.check_lambda(lam, "lambda")
    if iters is not None and (isinstance(iters, bool) or not isinstance(iters, int) or iters < 1):
        raise checks.UserError(f"iters {iters!r}: must be a positive whole number")
    for region in regions or []:
        checks.check_region(region)
    for pin in pins or []:
        checks.check_box(pin, "--pin")
    ckpt = stage1_checkpoint(run, checkpoint)
    if res is not None:
        res = extraction.check_lattice_res(res)  # its memory, before any work
    device = resolve_device("auto") if device is None else torch.device(device)
    state = load_checkpoint(ckpt)
    trained = field_from_state({**state, "stylization": None}, device, source=ckpt)
    if res is None:
        res = extraction.check_lattice_res(trained.config.stylize_res)
    out = files.prepare_output_dir(Path(out) if out else run / OUT, overwrite=overwrite,
                                   what="stylization", owned=OUTPUTS)
    regions = None if regions is None else [list(r) for r in regions]
    pins = None if pins is None else [list(p) for p in pins]
    viewpoints = run_viewpoints(run, trained)
    if method == "guided":
        cfg = stylization.guided_config(trained.config, lam=lam, regions=regions, pins=pins,
                                        rotation=None if rotation is None else list(rotation),
                                        res=res, max_cubify_iters=iters)
        field, summary = run_guided_stage2(trained, cfg, viewpoints=viewpoints)
    else:
        cfg = stylization.deform_config(trained.config, lam=lam, iters=iters, res=res)
        field, summary = run_stage2(trained, cfg)
    summary.pop("history", None)
    stylized = {**state, "stylization": deformation_state(field, cfg), "stage": 2,
                "stage_metrics": {**state.get("stage_metrics", {}), "stage2_method": method,
                                  method: {k: v for k, v in summary.items()
                                           if isinstance(v, (int, float))}}}
    with files.atomic_path(out / CHECKPOINT) as tmp:
        torch.save(stylized, tmp)
    norm = run_normalization(run, trained.config)
    ext = extraction.extract_mesh(field.sigma, trained.box, summary["threshold"], res,
                                  field_fn=field, viewpoints=viewpoints, normalization=norm)
    extraction.export_mesh(ext.mesh, out / "mesh.ply")
    with files.atomic_path(out / "metrics.json") as tmp:
        tmp.write_text(json.dumps({"checkpoint": str(ckpt.resolve()), "method": method,
                                   "config": cfg.to_dict(), **summary}, indent=1, default=float))
    return out, summary
