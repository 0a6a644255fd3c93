"""Consistent face winding of triangle meshes: every connected component wound one way, outward
where it is closed.

Mesh files often mix windings (faces flipped by an editor, exporters that disagree), and
whatever depends on the side a face's normal points to changes with them: the area-weighted
vertex normals of the cubic stylization (a flipped face cancels its neighbours' normals), signed
volumes. Two faces sharing an edge agree when they run through it in opposite directions
(a -> b in one, b -> a in the other). Per connected component (faces joined by edges shared by
exactly two faces), a spanning tree of those adjacencies, from the component's first face,
decides which faces to flip so that each agrees with its parent; the component is then turned
as a whole to the winding most of its faces had, and a closed one (each of its edges shared by
two of its faces) so that its signed volume sum_f a . (b x c) / 6 is positive: outward. A
non-orientable component (a Moebius strip) keeps the tree's winding.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph


def orient_faces(vertices, faces) -> np.ndarray:
    """(F, 3) ``faces`` with some rows reversed so that each connected component is consistently
    wound, outward where it is closed (module docstring); the faces' order and vertices are kept.
    Returns ``faces`` itself where nothing needed flipping."""
    faces = np.asarray(faces)
    vertices = np.asarray(vertices, dtype=np.float64)
    F = len(faces)
    if F == 0:
        return faces
    flip, labels, closed = _tree_flips(faces, len(vertices))
    n = labels.max() + 1
    # the component's majority winding, then outward where closed
    majority = np.bincount(labels, weights=flip, minlength=n) * 2 > np.bincount(labels, minlength=n)
    flip ^= majority[labels]
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    volume = np.einsum("ij,ij->i", a, np.cross(b, c)) * np.where(flip, -1.0, 1.0)
    inward = closed & (np.bincount(labels, weights=volume, minlength=n) < 0)
    flip ^= inward[labels]
    if not flip.any():
        return faces
    out = faces.copy()
    out[flip] = faces[flip][:, ::-1]
    return out


def _tree_flips(faces: np.ndarray, n_vertices: int):
    """(flip (F,) bool: faces to reverse for a consistent winding of each component, labels (F,)
    the components, closed (components,) bool)."""
    F = len(faces)
    tail = faces.reshape(-1).astype(np.int64)  # half-edge 3f + k runs corner k -> k + 1 of f
    head = faces[:, [1, 2, 0]].reshape(-1).astype(np.int64)
    key = np.minimum(tail, head) * n_vertices + np.maximum(tail, head)
    order = np.argsort(key, kind="stable")
    key_sorted = key[order]
    starts = np.flatnonzero(np.r_[True, key_sorted[1:] != key_sorted[:-1]])
    counts = np.diff(np.r_[starts, len(key)])
    pairs = starts[counts == 2]  # manifold edges: exactly two half-edges
    h0, h1 = order[pairs], order[pairs + 1]
    f0, f1 = h0 // 3, h1 // 3
    keep = f0 != f1
    h0, h1, f0, f1 = h0[keep], h1[keep], f0[keep], f1[keep]
    disagree = tail[h0] == tail[h1]  # the same direction: one of the two must be flipped
    # two faces sharing more than one edge (a face repeated): their first shared edge decides
    _, once = np.unique(np.minimum(f0, f1) * F + np.maximum(f0, f1), return_index=True)
    f0, f1, disagree = f0[once], f1[once], disagree[once]
    # the graph of faces, and a virtual node F joined to each component's first face, so that
    # one breadth-first search reaches every face; edge values 1 (agree) or 2 (disagree)
    graph = sp.coo_matrix((np.ones(len(f0)), (f0, f1)), shape=(F, F)).tocsr()
    n, labels = scipy.sparse.csgraph.connected_components(graph, directed=False)
    first = np.full(n, F, dtype=np.int64)
    np.minimum.at(first, labels, np.arange(F))
    rows = np.r_[f0, f1, np.full(n, F)]
    cols = np.r_[f1, f0, first]
    values = np.r_[1 + disagree, 1 + disagree, np.ones(n)]
    tree_graph = sp.coo_matrix((values, (rows, cols)), shape=(F + 1, F + 1)).tocsr()
    _, parent = scipy.sparse.csgraph.breadth_first_order(tree_graph, F, directed=True,
                                                         return_predecessors=True)
    parent = parent[:F].astype(np.int64)  # every face has one: the virtual root reaches all
    step = np.asarray(tree_graph[parent, np.arange(F)]).reshape(-1) == 2  # disagrees with parent
    step = np.r_[step, False]
    up = np.r_[parent, F]
    # pointer jumping: flip = XOR of the disagreements on the path to the root
    while np.any(up[:F] != F):
        step = step ^ step[up]
        up = up[up]
    # a component is closed where each of its edges is shared by exactly two faces
    face_of_edge = order[starts] // 3
    open_edge = counts != 2
    closed = np.bincount(labels[face_of_edge], weights=open_edge, minlength=n) == 0
    return step[:F].copy(), labels, closed
