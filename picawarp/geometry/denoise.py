"""Denoising of an extracted surface that keeps its sharp features: bilateral normal filtering
(Zheng, Fu, Au, Tai 2011) followed by the vertex update of Sun et al. (2007).

A NeRF's level set carries bumps at the scale of its extraction lattice. Smoothing the vertices
(Laplacian, Taubin) flattens them but rounds every edge and corner too; filtering the *face
normals* with a weight that falls off with the normal difference averages the normals within
a face's flat neighbourhood and not across a crease, and the vertices then follow the filtered
normals.

Normals, ``normal_iters`` times, for every face i with centroid c_i, area A_i, unit normal n_i
and N(i) the faces sharing a vertex with it (i among them):

    n_i <- normalize( sum_{j in N(i)} A_j W_s(|c_i - c_j|) W_r(|n_i - n_j|) n_j ),
    W_s(t) = exp(-t^2 / (2 sigma_s^2)),  sigma_s = the mean centroid distance of neighbours,
    W_r(t) = exp(-t^2 / (2 sigma_r^2)).

Vertices, ``vertex_iters`` times, F(v) the faces around vertex v:

    x_v <- x_v + 1/|F(v)| sum_{f in F(v)} n_f (n_f . (c_f - x_v))

(each face pulls its vertices onto the plane through its centroid with the filtered normal).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

DEFAULT_SIGMA_NORMAL = 0.35  # Zheng et al.'s range for CAD-like and scanned shapes: 0.2-0.6
DEFAULT_NORMAL_ITERS = 10
DEFAULT_VERTEX_ITERS = 10


def face_normals_areas(vertices: np.ndarray, faces: np.ndarray):
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    cross = np.cross(b - a, c - a)
    twice_area = np.linalg.norm(cross, axis=1)
    return cross / np.maximum(twice_area, 1e-300)[:, None], 0.5 * twice_area, (a + b + c) / 3.0


def face_neighbours(faces: np.ndarray, n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """(i, j) index pairs of faces sharing at least one vertex, (i, i) included."""
    F = len(faces)
    incidence = sp.csr_matrix((np.ones(3 * F), (np.repeat(np.arange(F), 3), faces.reshape(-1))),
                              shape=(F, n_vertices))
    pairs = (incidence @ incidence.T).tocoo()
    return pairs.row, pairs.col


def bilateral_normal_filter(vertices, faces, *, sigma_normal: float = DEFAULT_SIGMA_NORMAL,
                            normal_iters: int = DEFAULT_NORMAL_ITERS,
                            vertex_iters: int = DEFAULT_VERTEX_ITERS) -> np.ndarray:
    """(V, 3) denoised vertex positions of the mesh (vertices (V, 3), faces (F, 3)); the faces
    stay as they are. See the module docstring for the two steps."""
    x = np.asarray(vertices, dtype=np.float64).copy()
    faces = np.asarray(faces, dtype=np.int64)
    if normal_iters <= 0 or len(faces) == 0:
        return x
    i, j = face_neighbours(faces, len(x))
    normals, areas, centroids = face_normals_areas(x, faces)
    d2 = np.sum((centroids[i] - centroids[j]) ** 2, axis=1)
    off = i != j
    sigma_s2 = np.mean(np.sqrt(d2[off])) ** 2 if off.any() else 1.0
    spatial = areas[j] * np.exp(-d2 / (2.0 * sigma_s2))
    for _ in range(normal_iters):
        r2 = np.sum((normals[i] - normals[j]) ** 2, axis=1)
        w = spatial * np.exp(-r2 / (2.0 * sigma_normal ** 2))
        filtered = np.zeros_like(normals)
        for c in range(3):
            filtered[:, c] = np.bincount(i, weights=w * normals[j, c], minlength=len(faces))
        normals = filtered / np.maximum(np.linalg.norm(filtered, axis=1, keepdims=True), 1e-300)
    per_vertex = np.bincount(faces.reshape(-1), minlength=len(x)).astype(np.float64)
    for _ in range(vertex_iters):
        centroids = x[faces].mean(axis=1)
        step = np.zeros_like(x)
        for k in range(3):
            v = faces[:, k]
            push = normals * np.sum(normals * (centroids - x[v]), axis=1, keepdims=True)
            for c in range(3):
                step[:, c] += np.bincount(v, weights=push[:, c], minlength=len(x))
        x += step / np.maximum(per_vertex, 1.0)[:, None]
    return x
