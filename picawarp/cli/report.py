"""``python -m picawarp.report RUN``: what stylization did, checkpoint before vs checkpoint after
(``picawarp.train.report`` says what it writes)."""

from __future__ import annotations

import sys
from pathlib import Path

from picawarp import checks
from picawarp.cli import common
from picawarp.geometry import metrics
from picawarp.train.checkpoint import CHECKPOINT, STAGE1_CHECKPOINT
from picawarp.train.report import REPORT, write_report
from picawarp.warp_ops import bridge


def build_parser() -> common.ArgumentParser:
    p = common.ArgumentParser(prog="python -m picawarp.report", description=__doc__.split("\n\n")[0],
                           formatter_class=common.formatter)
    p.add_argument("run", help="run folder (its dataset gives the test views and the reference)")
    p.add_argument("--before", default=None, help=f"checkpoint before stylization; default RUN/{STAGE1_CHECKPOINT}")
    p.add_argument("--after", default=None, help=f"checkpoint after stylization; default RUN/{CHECKPOINT}")
    p.add_argument("--reference", default=None,
                   help="reference mesh (world coordinates); default the run's source mesh, if any")
    p.add_argument("--res", type=checks.positive_int, default=128, help="marching-cubes lattice nodes per axis")
    p.add_argument("--out", default=None, help=f"report folder; default RUN/{REPORT}")
    p.add_argument("--views", type=checks.nonnegative_int, default=0, help="test views to score (0: all)")
    p.add_argument("--pictures", type=checks.nonnegative_int, default=3, help="test views to draw")
    p.add_argument("--turntable-frames", type=checks.nonnegative_int, default=24, help="0: no turntable")
    p.add_argument("--render-size", type=checks.positive_int, default=256,
                   help="pixels across the fields' renders (views and turntable)")
    p.add_argument("--strip", type=checks.yes_no, default=True,
                   help="a guided stylization: also render the strip over lambda 0, 0.2, 0.5, 1, 2")
    p.add_argument("--samples", type=checks.positive_int, default=metrics.DEFAULT_SAMPLES,
                   help="surface samples per mesh for Chamfer/Hausdorff")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto")
    p.add_argument("--overwrite", action="store_true", help="replace an existing report folder")
    return p


@common.main_wrapper
def main(argv=None):
    args = build_parser().parse_args(sys.argv[1:] if argv is None else list(argv))
    bridge.init_warp()
    r = write_report(args.run, args.before, args.after, args.reference, res=args.res, out=args.out,
                     views=args.views, pictures=args.pictures, turntable_frames=args.turntable_frames,
                     render_size=args.render_size, strip=args.strip,
                     samples=args.samples, device=args.device, overwrite=args.overwrite)
    b, a = r["before"]["geometry"], r["after"]["geometry"]
    print(f"cubeness mesh {b['mesh_cubeness']:.4f} -> {a['mesh_cubeness']:.4f}, field "
          f"{b['field_cubeness']:.4f} -> {a['field_cubeness']:.4f}; test PSNR "
          f"{r['before']['appearance']['psnr']:.2f} -> {r['after']['appearance']['psnr']:.2f} dB; "
          f"Chamfer after/before {r['after_vs_before']['chamfer']:.5f}; report in "
          f"{Path(r['files'][-1]).parent}")
    return 0


if __name__ == "__main__":
    main()
