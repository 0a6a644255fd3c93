"""python -m picawarp.stylize RUN: stylize a trained run again (another lambda, regions, pins,
the cube's orientation) without training it again."""

from __future__ import annotations

import json
from pathlib import Path

import torch

from picawarp import checks, files
from picawarp.cli import common
from picawarp.geometry import extraction
from picawarp.stylize.deformed import deformation_state
from picawarp.stylize.guided import GuidedConfig, run_guided_stage2
from picawarp.stylize.learned import StylizeConfig, run_stage2
from picawarp.train.checkpoint import (STAGE1_CHECKPOINT, field_from_state, load_checkpoint,
                                       run_normalization)
from picawarp.warp_ops import bridge

OUT = "stylized"


def build_parser():
    p = common.ArgumentParser(prog="python -m picawarp.stylize",
                              description="Cubic stylization of a trained run's stage-1 field, "
                                          "written to RUN/stylized/ (checkpoint.pt, mesh.ply, "
                                          "metrics.json); `python -m picawarp.report RUN --after "
                                          "RUN/stylized/checkpoint.pt` compares it with stage 1",
                              formatter_class=common.formatter)
    p.add_argument("run", help="run folder with stage1.pt (or checkpoint.pt of a stage-1 run)")
    p.add_argument("--checkpoint", default=None,
                   help="the stage-1 field to stylize; default RUN/stage1.pt, else RUN/checkpoint.pt")
    p.add_argument("--method", choices=["guided", "deform"], default="guided",
                   help="guided: Liu & Jacobson on the extracted surface; deform: a learnt deformation")
    p.add_argument("--lambda", dest="lam", type=checks.nonnegative_float, default=GuidedConfig.lam,
                   metavar="LAMBDA", help="cubeness strength (guided: Liu & Jacobson's lambda on the unit box)")
    p.add_argument("--lambda-region", dest="regions", type=float, nargs=7, action="append", default=[],
                   metavar=("X0", "Y0", "Z0", "X1", "Y1", "Z1", "L"),
                   help="guided: lambda L inside this box of the scene (repeat for more)")
    p.add_argument("--pin", dest="pins", type=float, nargs=6, action="append", default=[],
                   metavar=("X0", "Y0", "Z0", "X1", "Y1", "Z1"),
                   help="guided: the surface inside this box does not move (repeat for more)")
    p.add_argument("--cube-rotation", type=float, nargs=3, default=None, metavar=("RX", "RY", "RZ"),
                   help="guided: the cube's axes turned by these degrees about x, then y, then z")
    p.add_argument("--iters", type=checks.positive_int, default=None,
                   help="guided: at most this many Liu & Jacobson iterations (1000); deform: Adam steps (300)")
    p.add_argument("--res", type=checks.positive_int, default=GuidedConfig.res, help="extraction lattice")
    p.add_argument("--overwrite", action="store_true", help="replace RUN/stylized")
    return p


def stage1_checkpoint(run: Path, given: str | None) -> Path:
    if given:
        return Path(given)
    for name in (STAGE1_CHECKPOINT, "checkpoint.pt"):
        if (run / name).exists():
            return run / name
    raise checks.UserError(f"{run} has no {STAGE1_CHECKPOINT} or checkpoint.pt: not a run folder")


def main(argv=None):
    @common.main_wrapper
    def _main(argv):
        args = build_parser().parse_args(argv)
        run = Path(args.run)
        ckpt = stage1_checkpoint(run, args.checkpoint)
        extraction.check_lattice_res(args.res)  # its memory, before any work
        bridge.init_warp()
        state = load_checkpoint(ckpt)
        trained = field_from_state({**state, "stylization": None}, source=ckpt)
        out = run / OUT
        files.prepare_output_dir(out, overwrite=args.overwrite, what="stylization")
        if args.method == "guided":
            for box in [*args.regions, *args.pins]:
                if any(a >= b for a, b in zip(box[:3], box[3:6])):
                    raise checks.UserError(f"box {' '.join(f'{v:g}' for v in box[:6])}: each lo must be below its hi")
            cfg = GuidedConfig(lam=args.lam, regions=args.regions, pins=args.pins,
                               rotation=args.cube_rotation, res=args.res,
                               max_cubify_iters=args.iters or GuidedConfig.max_cubify_iters)
            field, summary = run_guided_stage2(trained, cfg)
        else:
            cfg = StylizeConfig(lam=args.lam, iters=args.iters or StylizeConfig.iters, res=args.res)
            field, summary = run_stage2(trained, cfg)
        summary.pop("history", None)
        stylized = {**state, "stylization": deformation_state(field, cfg), "stage": 2,
                    "stage_metrics": {**state.get("stage_metrics", {}), "stage2_method": args.method,
                                      args.method: {k: v for k, v in summary.items()
                                                    if isinstance(v, (int, float))}}}
        with files.atomic_path(out / "checkpoint.pt") as tmp:
            torch.save(stylized, tmp)
        norm = run_normalization(run, trained.config)
        ext = extraction.extract_mesh(field.sigma, trained.box, summary["threshold"], args.res,
                                      field_fn=field, normalization=norm)
        extraction.export_mesh(ext.mesh, out / "mesh.ply")
        with files.atomic_path(out / "metrics.json") as tmp:
            tmp.write_text(json.dumps({"checkpoint": str(ckpt.resolve()), "method": args.method,
                                       "config": cfg.to_dict(), **summary}, indent=1, default=float))
        print(f"cubeness {summary['cubeness_before']:.3f} -> {summary['cubeness_after']:.3f}, "
              f"Chamfer {summary['chamfer']:.4f}; written to {out}")
        return 0

    return _main(argv)


if __name__ == "__main__":
    main()
