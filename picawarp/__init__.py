"""picawarp: cubic stylization of neural radiance fields, with NVIDIA Warp kernels.

Layers, lowest first; each imports only from those below it:
``kernels`` (Warp only) -> ``warp_ops`` (torch <-> Warp: views, launches, autograd Functions)
-> ``data`` (datasets in and out, scenes, pictures) and ``nerf`` (field, samplers, occupancy
grid, renderer) -> ``geometry`` (extraction, metrics) -> ``stylize`` (deformed fields, the
guided and learned stylizations, the original cubeness loss, the mesh stylizer) -> ``train``
(configuration, trainer, run folders and checkpoints, report) -> ``cli`` (the commands).
"""

__version__ = "0.1.0"
