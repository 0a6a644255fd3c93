"""Render a mesh into a NeRF-synthetic dataset (python -m picawarp.make_dataset MESH OUT).

MESH is any file trimesh reads (OBJ, PLY, OFF, STL, GLB, ...; a scene's meshes are joined), or
``builtin`` for the built-in scene. OUT receives transforms_{train,val,test}.json, the PNGs
and scene_mesh.ply (see ``picawarp.scenes`` for the extra json keys).
"""

from __future__ import annotations

import argparse
import math

from picawarp import checks
from picawarp.cli import common
from picawarp.data import up_axis

EPILOG = """\
The mesh is turned so that its --up axis points up (+Z), then centred and scaled so that its
largest half-extent is 1 (the rotation, scale and offset are stored as
"picawarp_normalization" in every transforms_*.json, the up axis and how it was chosen as
"picawarp_up", the scene box as "picawarp_box"). --up auto takes the file format's
convention (+y for OBJ, glTF and GLB, +z for the others) where the mesh stands on a base
that way up, else the axis of the six along which it stands on the widest base (feet,
legs, a flat bottom; picawarp.data.up_axis), else the convention. Cameras lie on a
Fibonacci sphere (or the upper hemisphere, +Z up) around it, looking at its centre; colours
are the mesh's face or vertex colours (grey otherwise) under two fixed lights, so that they
do not change with the view.

examples:
  python -m picawarp.make_dataset builtin data/builtin
  python -m picawarp.make_dataset bunny.obj data/bunny --views 200 --res 200 --hemisphere
  python -m picawarp.make_dataset scan.ply data/scan --up -y
"""


class _Formatter(common.DefaultsFormatter, argparse.RawDescriptionHelpFormatter):
    """common.formatter's defaults and widths, with the epilog's lines and examples kept as written."""


def _formatter(prog):
    return _Formatter(prog, max_help_position=36, width=100)


def build_parser():
    p = common.ArgumentParser(prog="python -m picawarp.make_dataset", description=__doc__.splitlines()[0],
                           epilog=EPILOG, formatter_class=_formatter)
    p.add_argument("mesh", metavar="MESH", help="mesh file, or 'builtin' for the built-in scene")
    p.add_argument("out", metavar="OUT", help="output dataset folder (must be empty or new)")
    p.add_argument("--views", type=checks.positive_int, default=100, metavar="N", help="training views")
    p.add_argument("--val", type=checks.nonnegative_int, default=10, metavar="N", help="validation views")
    p.add_argument("--test", type=checks.nonnegative_int, default=20, metavar="N", help="test views")
    p.add_argument("--res", type=checks.positive_int, nargs="+", default=[128], metavar="PX",
                   help="image size in pixels: W, or W H")
    p.add_argument("--fov", type=checks.positive_float, default=40.0, metavar="DEG",
                   help="horizontal field of view in degrees")
    p.add_argument("--up", choices=up_axis.UP_CHOICES, default="auto", metavar="AXIS",
                   help="the mesh's axis that points up, turned to +Z: +x -x +y -y +z -z, or "
                        "auto (see below)")
    p.add_argument("--hemisphere", action="store_true", help="cameras on the upper hemisphere only (z > 0)")
    p.add_argument("--supersample", type=checks.positive_int, default=3, metavar="N",
                   help="N x N jittered rays per pixel (antialiased alpha edges)")
    p.add_argument("--seed", type=checks.nonnegative_int, default=0, help="turns the camera spirals and jitter")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto", help="where to ray-cast")
    p.add_argument("--overwrite", action="store_true", help="replace a dataset already in OUT")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def parse_args(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    if len(args.res) > 2:
        parser.error(f"--res takes W or W H, not {len(args.res)} numbers")
    if not args.fov < 180.0:
        parser.error(f"--fov {args.fov} must be below 180 degrees")
    if args.supersample > 16:
        parser.error(f"--supersample {args.supersample} is more than 16 ({args.supersample ** 2} rays a pixel)")
    return args


@common.main_wrapper
def main(argv=None):
    args = parse_args(argv)
    from picawarp.data import scenes
    from picawarp.warp_ops import bridge

    device = None if args.device == "auto" else args.device
    if device == "cuda" and not bridge.cuda_available():
        raise checks.UserError("--device cuda: no CUDA device is available to torch and Warp")
    W = args.res[0]
    H = args.res[1] if len(args.res) > 1 else W
    mesh = scenes.builtin_scene_mesh() if args.mesh == "builtin" else args.mesh  # a file: read there
    info = scenes.make_mesh_dataset(
        mesh, args.out, n_train=args.views, n_val=args.val, n_test=args.test, H=H, W=W,
        hemisphere=args.hemisphere, fov=args.fov, seed=args.seed, supersample=args.supersample,
        overwrite=args.overwrite, progress=not args.quiet, device=device, up=args.up,
    )
    n = args.views + args.val + args.test
    print(f"wrote {n} views of {W}x{H} to {info['out_dir']} in {info['seconds']:.1f} s "
          f"(camera distance {info['radius']:.2f}, fov {math.degrees(info['camera_angle_x']):.1f} deg); "
          f"up axis {info['up']} ({info['up_chosen']})")
    return 0


if __name__ == "__main__":
    main()
