"""Mesh queries as torch functions: the signed distance lattice of a closed triangle mesh and
the displacement back to its rest pose (``kernels/distance.py``)."""

from __future__ import annotations

import numpy as np
import scipy.ndimage as ndimage
import torch
import warp as wp

from picawarp.kernels import distance as distance_kernels
from picawarp.warp_ops import bridge


def closest_point_lattices(vertices, faces, box, n: int, band: float | None = None,
                           rest_vertices=None, winding: bool = False, *,
                           device) -> tuple[torch.Tensor, torch.Tensor]:
    """(distance (n, n, n), displacement (3, n, n, n)), float32, over the n^3 lattice of ``box``
    ((lo, hi)): the signed distance (negative inside) to the closed mesh (vertices (V, 3),
    faces (F, 3), outward-wound), and D = (the closest point's position on ``rest_vertices``,
    the same mesh in another pose) - (the closest point), 0 without a rest pose.

    ``band``: values are exact within it; a node beyond takes the nearest in-band node's
    displacement and sign, and distance +-band (to change side, a path must cross the band).
    None: exact everywhere (slower: every query searches the whole BVH). The lattices are
    made on ``device``, where the mesh's BVH is built and the kernel runs."""
    bridge.init_warp()
    device = torch.device(device)
    lo, hi = (np.asarray(c, dtype=np.float64) for c in box)
    h = (hi - lo) / (n - 1)
    band = float(np.linalg.norm(hi - lo)) if band is None else float(band)
    kw = dict(dtype=torch.float32, device=device)
    points = torch.as_tensor(np.asarray(vertices), **kw).contiguous()
    rest = points if rest_vertices is None else torch.as_tensor(np.asarray(rest_vertices), **kw).contiguous()
    indices = torch.as_tensor(np.asarray(faces, dtype=np.int32).reshape(-1), device=device).contiguous()
    mesh = wp.Mesh(points=wp.from_torch(points, dtype=wp.vec3), indices=wp.from_torch(indices),
                   support_winding_number=bool(winding))
    distance = torch.empty(n ** 3, **kw)
    displacement = torch.empty(n ** 3, 3, **kw)
    found = torch.empty(n ** 3, dtype=torch.int32, device=device)
    v = bridge.launch_arg
    bridge.launch(distance_kernels.lattice_closest_points, (n, n, n),
                  [mesh.id, v(rest, wp.vec3), v(indices), wp.vec3(*lo), wp.vec3(*h), int(n), band, int(bool(winding)),
                   v(distance), v(displacement, wp.vec3), v(found)], distance)
    distance, displacement = distance.reshape(n, n, n), displacement.reshape(n, n, n, 3)
    found = found.reshape(n, n, n).bool()
    if not found.all():
        if not found.any():
            raise ValueError("no lattice node lies within the band of the mesh")
        inside = found.cpu().numpy()
        _, nearest = ndimage.distance_transform_edt(~inside, return_indices=True)
        nearest = tuple(torch.from_numpy(a).to(device) for a in nearest)
        far = ~found
        distance = torch.where(far, torch.sign(distance[nearest]) * band, distance)
        displacement = torch.where(far[..., None], displacement[nearest], displacement)
    return distance, displacement.permute(3, 0, 1, 2).contiguous()

