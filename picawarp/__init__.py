"""picawarp: cubic stylization of neural radiance fields, with NVIDIA Warp kernels.

From Python (``picawarp.api``; imported on first use, so ``import picawarp`` stays fast)::

    import picawarp
    run = picawarp.train({"iters": 300}, out="runs/api")   # or picawarp.load("runs/latest")
    image, mesh = run.render(0), run.extract(res=128)

Layers, lowest first; each imports only from those below it:
``kernels`` (Warp only) -> ``warp_ops`` (torch <-> Warp: views, launches, autograd Functions)
-> ``data`` (datasets in and out, cameras and paths, scenes, pictures) and ``nerf`` (field,
samplers, occupancy grid, renderer) -> ``geometry`` (extraction, metrics) -> ``stylize``
(deformed fields, the guided and learned stylizations, the original cubeness loss, the mesh
stylizer) -> ``train`` (configuration, trainer, run folders and checkpoints, logs, renders,
report) -> ``cli`` (the commands) and ``api`` (the Python API).

``picawarp.train`` is both the training package and, called, :func:`picawarp.api.train`.
"""

__version__ = "0.1.0"

__all__ = ["train", "load", "Run", "UserError", "TrainingError", "TrainConfig"]


def __getattr__(name):
    if name in ("load", "Run"):
        from picawarp import api

        return getattr(api, name)
    if name in ("UserError", "TrainingError"):
        from picawarp import checks

        return getattr(checks, name)
    if name == "TrainConfig":
        from picawarp.train.config import TrainConfig

        return TrainConfig
    if name == "train":  # the package, callable (picawarp/train/__init__.py)
        import picawarp.train

        return picawarp.train
    raise AttributeError(f"module 'picawarp' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + __all__)
