"""Signed distance from the nodes of a lattice to a closed triangle mesh, and where each node's
closest point came from on the mesh's rest pose (``wp.Mesh``, BVH).

Node (i, j, k) of an n^3 lattice over the box lo..hi sits at

    x_ijk = lo + (i, j, k) * h,   h = (hi - lo) / (n - 1)

and gets, with c(x) = b0 p_i0 + b1 p_i1 + b2 p_i2 the closest point of the (moved) mesh P on
face f = (i0, i1, i2) at barycentrics (b0, b1, b2) = (u, v, 1 - u - v):

    d(x) = s(x) |x - c(x)|,    s = -1 inside, +1 outside (``mesh_query_point_sign_normal``:
                               the side of the closest face's normal; exact for a closed,
                               consistently wound mesh)
    D(x) = c0(x) - c(x),       c0 = b0 q_i0 + b1 q_i1 + b2 q_i2 on the rest pose Q (same faces)

so that x + D(x) is the rest-pose point that the moved surface point nearest x came from.
Values go flat to index (i * n + j) * n + k (``geometry.extraction``'s lattice layout). Nodes
farther than ``max_dist`` from every face get found = 0 and d = max_dist, D = 0 (the caller
fills them from the nearest found node).
"""

import warp as wp


@wp.kernel
def lattice_closest_points(
    mesh: wp.uint64,  # wp.Mesh.id of the moved pose P (closed, outward-wound)
    rest: wp.array(dtype=wp.vec3),  # (V,) the rest pose Q of the same vertices
    indices: wp.array(dtype=wp.int32),  # (3F,) the faces, as in the mesh
    lo: wp.vec3,  # the lattice's first node
    h: wp.vec3,  # node spacing per axis
    n: wp.int32,  # nodes per axis
    max_dist: wp.float32,  # query radius
    winding: wp.int32,  # 1: the sign from the generalized winding number (robust to folds)
    distance: wp.array(dtype=wp.float32),  # (n^3,) out: d
    displacement: wp.array(dtype=wp.vec3),  # (n^3,) out: D
    found: wp.array(dtype=wp.int32),  # (n^3,) out: 1 where a face lies within max_dist
):
    i, j, k = wp.tid()
    x = lo + wp.cw_mul(h, wp.vec3(float(i), float(j), float(k)))
    flat = (i * n + j) * n + k
    q = wp.mesh_query_point_no_sign(mesh, x, max_dist)
    if winding != 0:
        q = wp.mesh_query_point_sign_winding_number(mesh, x, max_dist)
    else:
        q = wp.mesh_query_point_sign_normal(mesh, x, max_dist)
    if q.result:
        c = wp.mesh_eval_position(mesh, q.face, q.u, q.v)
        b2 = 1.0 - q.u - q.v
        c0 = (q.u * rest[indices[3 * q.face]] + q.v * rest[indices[3 * q.face + 1]]
              + b2 * rest[indices[3 * q.face + 2]])
        distance[flat] = q.sign * wp.length(x - c)
        displacement[flat] = c0 - c
        found[flat] = 1
    else:
        distance[flat] = max_dist
        displacement[flat] = wp.vec3(0.0, 0.0, 0.0)
        found[flat] = 0
