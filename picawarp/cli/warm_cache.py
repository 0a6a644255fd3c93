"""``python -m picawarp.warm_cache``: compile every Warp kernel module once (CPU, or a device).

Run it before parallel tests: each pytest worker would otherwise compile everything itself.
"""

import argparse
import importlib
import pkgutil
import time

import warp as wp

from picawarp import kernels
from picawarp.warp_ops import bridge


def main(argv=None):
    parser = argparse.ArgumentParser(
        prog="python -m picawarp.warm_cache",
        description="Compile every Warp kernel module once, on the CPU or a device, so that "
                    "parallel test workers find them cached.")
    parser.add_argument("device", nargs="?", default="cpu", help="a Warp device: cpu, cuda, cuda:1, ...")
    device = parser.parse_args(argv).device
    bridge.init_warp()
    try:
        wp.get_device(device)
    except (ValueError, RuntimeError):
        parser.error(f"no Warp device {device!r} here (have: {', '.join(str(d) for d in wp.get_devices())})")
    t0 = time.perf_counter()
    names = [m.name for m in pkgutil.iter_modules(kernels.__path__) if not m.name.startswith("_")]
    for name in names:
        module = importlib.import_module(f"{kernels.__name__}.{name}")
        wp.load_module(module, device=device)
    print(f"warp kernels ready on {device}: {', '.join(names)} ({time.perf_counter() - t0:.1f} s)")


if __name__ == "__main__":
    main()
