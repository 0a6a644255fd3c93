"""python -m picawarp.stylize RUN: stylize a trained run again (another lambda, regions, pins,
the cube's orientation) without training it again (``picawarp.train.restylize``)."""

from __future__ import annotations

from picawarp import checks
from picawarp.cli import common
from picawarp.train.checkpoint import resolve_device
from picawarp.train.restylize import stylize_run
from picawarp.warp_ops import bridge


def build_parser():
    p = common.ArgumentParser(prog="python -m picawarp.stylize",
                              description="Cubic stylization of a trained run's stage-1 field, "
                                          "written to RUN/stylized/ (checkpoint.pt, mesh.ply, "
                                          "metrics.json), with the run's own stylization settings "
                                          "but those given; `python -m picawarp.report RUN --after "
                                          "RUN/stylized/checkpoint.pt` compares it with stage 1",
                              formatter_class=common.formatter)
    p.add_argument("run", help="run folder with stage1.pt (or checkpoint.pt of a stage-1 run)")
    p.add_argument("--checkpoint", default=None,
                   help="the stage-1 field to stylize; default RUN/stage1.pt, else RUN/checkpoint.pt")
    p.add_argument("--method", choices=["guided", "deform"], default="guided",
                   help="guided: Liu & Jacobson on the extracted surface; deform: a learnt deformation")
    p.add_argument("--lambda", dest="lam", type=checks.nonnegative_float, default=None,
                   metavar="LAMBDA", help="cubeness strength (guided: Liu & Jacobson's lambda on the "
                                          "unit box); default the run's")
    p.add_argument("--lambda-region", dest="regions", type=checks.finite_float, nargs=7, action="append", default=None,
                   metavar=("X0", "Y0", "Z0", "X1", "Y1", "Z1", "L"),
                   help="guided: lambda L inside this box of the scene (repeat for more); default the run's")
    p.add_argument("--pin", dest="pins", type=checks.finite_float, nargs=6, action="append", default=None,
                   metavar=("X0", "Y0", "Z0", "X1", "Y1", "Z1"),
                   help="guided: the surface inside this box does not move (repeat for more); "
                        "default the run's")
    p.add_argument("--cube-rotation", type=checks.finite_float, nargs=3, default=None, metavar=("RX", "RY", "RZ"),
                   help="guided: the cube's axes turned by these degrees about x, then y, then z; "
                        "default the run's")
    p.add_argument("--iters", type=checks.positive_int, default=None,
                   help="guided: at most this many Liu & Jacobson iterations (1000); deform: Adam "
                        "steps (300); default the run's")
    p.add_argument("--res", type=checks.positive_int, default=None,
                   help="extraction lattice; default the run's (--config stylize_res, 128)")
    p.add_argument("--overwrite", action="store_true", help="replace RUN/stylized")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto",
                   help="where the field is evaluated and the Warp kernels run (auto: CUDA where "
                        "there is one)")
    return p


def main(argv=None):
    @common.main_wrapper
    def _main(argv):
        args = build_parser().parse_args(argv)
        bridge.init_warp()
        out, summary = stylize_run(args.run, args.checkpoint, args.method, args.lam, args.regions,
                                   args.pins, args.cube_rotation, args.res, args.iters,
                                   overwrite=args.overwrite, device=resolve_device(args.device))
        print(f"cubeness {summary['cubeness_before']:.3f} -> {summary['cubeness_after']:.3f}, "
              f"Chamfer {summary['chamfer']:.4f}; written to {out}")
        return 0

    return _main(argv)


if __name__ == "__main__":
    main()
