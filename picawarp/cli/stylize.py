"""python -m picawarp.stylize RUN: the learned deformation (ARAP + L1 on rotated normals) on a trained run."""

from __future__ import annotations

import json
from pathlib import Path

from picawarp import checks, files
from picawarp.cli import common
from picawarp.geometry import extraction
from picawarp.stylize.deformed import save_deformation
from picawarp.stylize.learned import StylizeConfig, run_stage2
from picawarp.train.checkpoint import load_field, run_normalization
from picawarp.warp_ops import bridge


def build_parser():
    p = common.ArgumentParser(prog="python -m picawarp.stylize",
                           description="Cubic stylization of a trained run by a learned deformation "
                                       "(the original L_NeRF + lambda L_n formulation is "
                                       "`python -m picawarp.train --init RUN/stage1.pt --stage2-iters N`)",
                           formatter_class=common.formatter)
    p.add_argument("run", help="run folder with stage1.pt (or checkpoint.pt)")
    p.add_argument("--checkpoint", default=None, help="field to stylize; default RUN/stage1.pt, else RUN/checkpoint.pt")
    p.add_argument("--lam", type=checks.nonnegative_float, default=StylizeConfig.lam, help="cubeness weight")
    p.add_argument("--iters", type=checks.positive_int, default=StylizeConfig.iters, help="Adam steps")
    p.add_argument("--res", type=checks.positive_int, default=StylizeConfig.res, help="extraction lattice")
    p.add_argument("--overwrite", action="store_true", help="replace RUN/stylized")
    return p


def main(argv=None):
    @common.main_wrapper
    def _main(argv):
        args = build_parser().parse_args(argv)
        run = Path(args.run)
        ckpt = Path(args.checkpoint) if args.checkpoint else next(
            (run / n for n in ("stage1.pt", "checkpoint.pt") if (run / n).exists()), run / "stage1.pt")
        bridge.init_warp()
        trained = load_field(ckpt)
        out = run / "stylized"
        files.prepare_output_dir(out, overwrite=args.overwrite, what="stylization")
        cfg = StylizeConfig(lam=args.lam, iters=args.iters, res=args.res)
        deformed, summary = run_stage2(trained, cfg)
        save_deformation(out / "deformation.pt", deformed, cfg, {"checkpoint": str(ckpt.resolve())})
        norm = run_normalization(run, trained.config)
        ext = extraction.extract_mesh(deformed.sigma, trained.box, summary["threshold"], cfg.res,
                                    field_fn=deformed, normalization=norm)
        extraction.export_mesh(ext.mesh, out / "mesh.ply")
        (out / "metrics.json").write_text(json.dumps(summary, indent=1, default=float))
        print(f"cubeness {summary['cubeness_before']:.3f} -> {summary['cubeness_after']:.3f}, "
              f"Chamfer {summary['chamfer']:.4f}; written to {out}")
        return 0

    return _main(argv)


if __name__ == "__main__":
    main()
