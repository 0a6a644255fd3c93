"""Training: configuration, the trainer, run folders and checkpoints, logs, renders along camera
paths, the stylization report.

The package is callable: ``picawarp.train(config, ...)`` is :func:`picawarp.api.train` (the
package and the function share the name ``picawarp.train``).
"""

import sys
import types


class _TrainPackage(types.ModuleType):
    def __call__(self, *args, **kwargs):
        from picawarp.api import train

        return train(*args, **kwargs)


sys.modules[__name__].__class__ = _TrainPackage
