"""``python -m picawarp.warm_cache``: compile every Warp kernel module once (CPU, or a device).

Run it before parallel tests: each pytest worker would otherwise compile everything itself.
"""

import importlib
import pkgutil
import sys
import time

import warp as wp

from . import bridge, kernels


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    device = argv[0] if argv else "cpu"
    bridge.init_warp()
    t0 = time.perf_counter()
    names = [m.name for m in pkgutil.iter_modules(kernels.__path__) if not m.name.startswith("_")]
    for name in names:
        module = importlib.import_module(f"{kernels.__name__}.{name}")
        wp.load_module(module, device=device)
    print(f"warp kernels ready on {device}: {', '.join(names)} ({time.perf_counter() - t0:.1f} s)")


if __name__ == "__main__":
    main()
