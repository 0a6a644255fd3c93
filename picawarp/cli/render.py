"""``python -m picawarp.render RUN``: a video of a trained run along a camera path.

The path is an orbit about the scene (``--up`` its axis), a spiral (two turns, the elevation
swinging 20 degrees up and down), the run's test cameras, or a nerfstudio ``camera_path.json``
(what its viewer exports; poses in the run's scene coordinates). The field is the run's final
one (the stylized field of a two-stage run), ``--which stage1`` the stage-1 field, and
``--compare`` both side by side; each renders with the run's own sampler. MP4 (H.264) through
imageio-ffmpeg, or GIF by the extension or where no ffmpeg is installed.
"""

from __future__ import annotations

import sys
from pathlib import Path

from picawarp import checks
from picawarp.cli import common
from picawarp.train import renders
from picawarp.train.checkpoint import resolve_device
from picawarp.warp_ops import bridge


def build_parser() -> common.ArgumentParser:
    p = common.ArgumentParser(prog="python -m picawarp.render", description=__doc__.split("\n\n")[0],
                              formatter_class=common.formatter,
                              epilog="examples: python -m picawarp.render runs/latest --compare; "
                                     "python -m picawarp.render runs/latest --path spiral --res 400 "
                                     "--out spiral.mp4; python -m picawarp.render runs/latest "
                                     "--path camera_path.json")
    p.add_argument("run", help="run folder (checkpoint.pt; its dataset gives the cameras)")
    p.add_argument("--path", default="orbit", metavar="PATH",
                   help="orbit, spiral, test (the run's test cameras) or a nerfstudio "
                        "camera_path.json file")
    p.add_argument("--frames", type=checks.positive_int, default=None,
                   help=f"frames of an orbit or spiral (default {renders.DEFAULT_FRAMES}); of "
                        "test: the first N test cameras (default all)")
    p.add_argument("--fps", type=checks.positive_float, default=None,
                   help=f"frames per second (default: a camera_path.json's own, else "
                        f"{renders.DEFAULT_FPS})")
    p.add_argument("--res", type=checks.positive_int, default=None, metavar="WIDTH",
                   help="image width in pixels, the height keeping the camera's aspect (default: "
                        "the dataset's image size, or a camera_path.json's render_width)")
    p.add_argument("--which", choices=[renders.STAGE1, renders.STYLIZED], default=None,
                   help="the field to render (default: the run's final field, the stylized one "
                        "after two stages)")
    p.add_argument("--compare", action="store_true",
                   help="stage 1 | stylized side by side (each --res wide)")
    p.add_argument("--checkpoint", default=None,
                   help="the stylized field's checkpoint (default RUN/checkpoint.pt; e.g. "
                        "RUN/stylized/checkpoint.pt)")
    orbit = p.add_argument_group("orbit and spiral")
    orbit.add_argument("--up", type=float, nargs=3, default=(0.0, 0.0, 1.0), metavar=("X", "Y", "Z"),
                       help="the orbit's axis (the image's up)")
    orbit.add_argument("--center", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                       help="the point the cameras look at (default: the scene box's centre)")
    orbit.add_argument("--radius", type=checks.positive_float, default=None,
                       help="distance from the centre (default: the training cameras' mean)")
    orbit.add_argument("--elevation", type=checks.finite_float, default=None, metavar="DEGREES",
                       help="angle above the plane normal to --up (default: the training cameras' "
                            "mean, clamped to 20-35)")
    p.add_argument("--out", default=None,
                   help="video file, .mp4 or .gif (default RUN/renders/<path>_<field>.mp4)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing video file")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto")
    return p


def default_out(run: Path, path: str, names: list[str]) -> Path:
    stem = Path(path).stem if path not in renders.PATHS else path
    return run / "renders" / f"{stem}_{'_vs_'.join(names)}.mp4"


@common.main_wrapper
def main(argv=None):
    args = build_parser().parse_args(sys.argv[1:] if argv is None else list(argv))
    if args.compare and args.which:
        raise checks.UserError("--compare renders both fields: leave out --which")
    run = renders.check_run(args.run)
    which = [renders.STAGE1, renders.STYLIZED] if args.compare else ([args.which] if args.which else None)
    bridge.init_warp()
    device = resolve_device(args.device)
    fields = renders.run_fields(run, which, args.checkpoint, device)
    first = next(iter(fields.values()))
    path = renders.camera_path(run, first, args.path, args.frames, args.up, args.center,
                               args.radius, args.elevation, args.res)
    asked = Path(args.out) if args.out else default_out(run, args.path, list(fields))
    out = renders.output_path(asked, args.overwrite)
    written = renders.render_video(list(fields.values()), path, out, args.fps, device,
                                   overwrite=True)  # (out was checked just above)
    note = "" if written.suffix == asked.suffix else " (a GIF: no ffmpeg is installed for an MP4)"
    print(f"{written}: {len(path)} frames of {' | '.join(fields)}, {path.width}x{path.height} "
          f"each, {args.fps or path.fps or renders.DEFAULT_FPS:g} fps{note}")
    return 0


if __name__ == "__main__":
    main()
