"""How fast the viewer (``python -m picawarp.view``) renders its frames: seconds a frame of each
field (stage 1, stylized) at each resolution, with the frames' own code path
(``picawarp.train.viewing.RunFields.render``: the run's sampler, bands of rows), from cameras on
an orbit around the scene at a 16:9 viewport.

    python benchmarks/viewer_speed.py --run RUN
    python benchmarks/viewer_speed.py --run RUN --device cuda --res 256 1024
    python benchmarks/viewer_speed.py --run RUN --restylize 0.5 1.0

``--restylize`` also times Apply lambda: the guided stylization of stage 1 redone at each lambda
(the run's other settings; stage 1's density lattice evaluated for the first only, then kept).

The first frame of each field and resolution warms up (Warp kernels, allocator) and is not
timed; then ``--frames`` cameras around the orbit are rendered and the median is kept. Prints a
table and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's picawarp

from train_speed import sync  # noqa: E402 (beside this script)

from picawarp import checks  # noqa: E402
from picawarp.cli import common  # noqa: E402
from picawarp.data import cameras  # noqa: E402
from picawarp.train import viewing  # noqa: E402
from picawarp.warp_ops import bridge  # noqa: E402


def orbit(fields: viewing.RunFields, n: int, aspect: float) -> list[viewing.Camera]:
    """``n`` cameras on the viewer's home orbit (its starting distance and elevation)."""
    eye, target = viewing.home_camera(fields.box)
    offset = eye - target
    cams = []
    for k in range(n):
        a = 2 * math.pi * k / n
        turn = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
        cams.append(viewing.Camera(cameras.look_at(target + turn @ offset, target), math.radians(40), aspect))
    return cams


def time_frames(fields, which, cams, res, device) -> dict:
    fields.render(which, cams[0], res)  # warm-up
    seconds = []
    for cam in cams:
        sync(device)
        t0 = time.perf_counter()
        fields.render(which, cam, res)
        sync(device)
        seconds.append(time.perf_counter() - t0)
    H, W = viewing.frame_size(res, cams[0].aspect)
    s = statistics.median(seconds)
    return {"field": which, "res": res, "height": H, "width": W, "seconds": s,
            "fps": 1 / s, "pixels_per_s": H * W / s, "seconds_all": seconds}


@common.main_wrapper
def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--run", required=True, help="a picawarp.train output folder")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--res", type=int, nargs="+", default=[96, 256],
                   help="pixels across the long side (the viewer's --move-res and --res)")
    p.add_argument("--aspect", type=float, default=16 / 9, help="viewport width / height")
    p.add_argument("--frames", type=int, default=5, help="timed frames, around the orbit")
    p.add_argument("--restylize", type=float, nargs="*", default=[], metavar="LAMBDA",
                   help="also time Apply lambda (the guided stylization of stage 1 again) at these")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    p.add_argument("--out", default="benchmarks/results/viewer_speed.json")
    args = p.parse_args(argv)
    if args.frames < 1 or min(args.res) < 1:
        raise checks.UserError("--frames and --res must be at least 1")
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise checks.UserError("--device cuda: no CUDA device here")
    if args.threads:
        torch.set_num_threads(args.threads)
    bridge.init_warp()
    fields = viewing.RunFields.from_run(args.run, device=device)
    cams = orbit(fields, args.frames, args.aspect)
    print(f"{'field':>9s} {'res':>5s} {'frame':>9s} {'s':>7s} {'fps':>6s} {'pixels/s':>10s}")
    rows = []
    for which in fields.names:
        for res in args.res:
            row = time_frames(fields, which, cams, res, device)
            rows.append(row)
            print(f"{which:>9s} {res:5d} {row['width']:4d}x{row['height']:<4d} {row['seconds']:7.3f} "
                  f"{row['fps']:6.2f} {row['pixels_per_s']:10,.0f}", flush=True)
    restyled = []
    for lam in args.restylize:
        t0 = time.perf_counter()
        summary = fields.restylize(lam)
        restyled.append({"lambda": lam, "seconds": time.perf_counter() - t0,
                         "res": fields.guided_config(lam).res,
                         "cubify_iterations": summary["cubify_iterations"]})
        print(f"Apply lambda {lam:g}: {restyled[-1]['seconds']:.1f} s ({restyled[-1]['res']}^3 lattice, "
              f"{summary['cubify_iterations']} Liu & Jacobson iterations)", flush=True)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"config": vars(args), "torch": torch.__version__,
                               "threads": torch.get_num_threads(), "device": str(device),
                               "frames": rows, "restylize": restyled}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
