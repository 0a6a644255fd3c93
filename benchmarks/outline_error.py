"""Where a run's test error lies: on the object's outline or off it.

    python benchmarks/outline_error.py RUN [RUN ...] [--out results.json]

Reads each run's own test renders (RUN/test/r_i.png, as the run wrote them) and its dataset's
test images composited on the run's background, and splits the squared error between the
outline ring (the pixels within one pixel of the edge of the mask alpha > 1/2: the partly
covered pixels of a supersampled render and their neighbours) and the rest. Prints a table
and writes JSON:

- PSNR over the whole images (8-bit renders: within about 0.05 dB of metrics.json's);
- the ring's share of the squared error, and the error per image pixel on and off the ring;
- the mean signed error (render - image, over colour channels) just inside and just outside
  the outline: below 0 outside means a dark halo, i.e. a silhouette that grew.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import imageio.v3 as iio
import numpy as np
from scipy import ndimage

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's picawarp

from picawarp import files  # noqa: E402
from picawarp.train import report  # noqa: E402
from picawarp.train.checkpoint import CHECKPOINT, load_field, run_dataset  # noqa: E402


def measure(run: Path) -> dict:
    config = load_field(run / CHECKPOINT).config
    split = report.test_split(run_dataset(run, config), run, config)
    squared = ring_squared = 0.0
    pixels = ring_pixels = 0
    inside, outside = [], []
    for i in range(len(split.images)):
        truth = split.images[i].numpy().astype(np.float64)
        render = iio.imread(run / "test" / f"r_{i}.png")[..., :3] / 255.0
        if render.shape != truth.shape:
            raise SystemExit(f"{run}: test render {i} is {render.shape[:2]}, its image {truth.shape[:2]}")
        solid = split.alpha[i].numpy() > 0.5
        grown, shrunk = ndimage.binary_dilation(solid), ndimage.binary_erosion(solid)
        ring = grown & ~shrunk
        diff = render - truth
        error, signed = (diff ** 2).mean(-1), diff.mean(-1)
        squared += error.sum()
        ring_squared += error[ring].sum()
        pixels += error.size
        ring_pixels += int(ring.sum())
        inside.append(signed[solid & ~shrunk])
        outside.append(signed[grown & ~solid])
    mse = squared / pixels
    return {"run": str(run), "views": len(split.images), "psnr": float(-10 * np.log10(mse)),
            "ring_share_of_error": float(ring_squared / squared),
            "ring_share_of_pixels": ring_pixels / pixels,
            "ring_error_per_pixel": float(ring_squared / pixels),
            "off_ring_error_per_pixel": float((squared - ring_squared) / pixels),
            "psnr_bound_with_this_ring": float(-10 * np.log10(ring_squared / pixels)),
            "signed_error_inside": float(np.concatenate(inside).mean()),
            "signed_error_outside": float(np.concatenate(outside).mean())}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", type=Path, help="run folders (with test/ renders)")
    p.add_argument("--out", type=Path, help="write the results here as JSON")
    args = p.parse_args(argv)
    rows = [measure(run) for run in args.runs]
    print("| run | PSNR | ring share of error (of pixels) | error per pixel on / off the ring "
          "| PSNR bound by the ring | signed error inside / outside |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['run']} | {r['psnr']:.2f} | {r['ring_share_of_error']:.2f} "
              f"({r['ring_share_of_pixels']:.3f}) | {r['ring_error_per_pixel']:.3g} / "
              f"{r['off_ring_error_per_pixel']:.3g} | {r['psnr_bound_with_this_ring']:.2f} | "
              f"{r['signed_error_inside']:+.4f} / {r['signed_error_outside']:+.4f} |")
    if args.out:
        with files.atomic_path(args.out) as tmp:
            tmp.write_text(json.dumps(rows, indent=1))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
