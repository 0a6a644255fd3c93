"""picawarp: cubic stylization of neural radiance fields, with NVIDIA Warp kernels."""

import importlib.util as _ilu
import os as _os
import sys as _sys

__version__ = "0.1.0"


def _mount_kernels():
    """Make ``picawarp.kernels`` importable from a source checkout too.

    An install maps the top-level ``kernels/`` folder to ``picawarp.kernels`` (pyproject's
    package-dir). Running from the checkout (``python -m picawarp.train`` in the repo root)
    finds this package first, without that mapping, so mount the folder by hand.
    """
    name = __name__ + ".kernels"
    if name in _sys.modules:
        return
    here = _os.path.dirname(_os.path.abspath(__file__))
    if _os.path.isdir(_os.path.join(here, "kernels")):
        return  # installed layout: the subpackage is a real folder
    src = _os.path.join(_os.path.dirname(here), "kernels")
    spec = _ilu.spec_from_file_location(
        name, _os.path.join(src, "__init__.py"), submodule_search_locations=[src]
    )
    module = _ilu.module_from_spec(spec)
    _sys.modules[name] = module
    spec.loader.exec_module(module)


_mount_kernels()
