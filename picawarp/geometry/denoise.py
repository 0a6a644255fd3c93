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
import torch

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


# ---- the same in torch, for a GPU ----------------------------------------------------------

def _torch_face_normals_areas(vertices: torch.Tensor, faces: torch.Tensor):
    """(unit normals (F, 3), areas (F,), centroids (F, 3)) of the faces."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    cross = torch.linalg.cross(b - a, c - a)
    twice_area = torch.linalg.norm(cross, dim=1)
    return cross / twice_area.clamp(min=1e-300)[:, None], 0.5 * twice_area, (a + b + c) / 3.0


def _torch_face_neighbours(faces: torch.Tensor, n_vertices: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(i, j) index pairs of faces sharing at least one vertex, (i, i) included, each pair once
    (sorted by i, then j)."""
    F = len(faces)
    corner_vertex = faces.reshape(-1)
    order = torch.argsort(corner_vertex, stable=True)
    face_of = order // 3  # the faces around each vertex, vertex by vertex
    degree = torch.bincount(corner_vertex, minlength=n_vertices)
    start = torch.cumsum(degree, 0) - degree
    # every (face, face) pair around each vertex: corner c of vertex v meets the deg(v) corners of v
    vertex_of = corner_vertex[order]
    repeats = degree[vertex_of]
    first = torch.repeat_interleave(torch.arange(len(order), device=faces.device), repeats)
    offset = torch.arange(len(first), device=faces.device) - torch.repeat_interleave(
        torch.cumsum(repeats, 0) - repeats, repeats)
    second = start[vertex_of[first]] + offset
    key = torch.unique(face_of[first] * F + face_of[second])
    return key // F, key % F


def torch_bilateral_normal_filter(vertices, faces, *, sigma_normal: float = DEFAULT_SIGMA_NORMAL,
                                  normal_iters: int = DEFAULT_NORMAL_ITERS,
                                  vertex_iters: int = DEFAULT_VERTEX_ITERS, device=None) -> np.ndarray:
    """:func:`bilateral_normal_filter` in torch, float64, on ``device`` (a GPU's: there it takes
    a fraction of the numpy version's time; on the CPU it is the slower)."""
    x = torch.tensor(np.asarray(vertices, dtype=np.float64), device=device)
    faces = torch.as_tensor(np.asarray(faces, dtype=np.int64), device=device)
    if normal_iters <= 0 or len(faces) == 0:
        return x.cpu().numpy()
    i, j = _torch_face_neighbours(faces, len(x))
    normals, areas, centroids = _torch_face_normals_areas(x, faces)
    d2 = torch.sum((centroids[i] - centroids[j]) ** 2, dim=1)
    off = i != j
    sigma_s2 = float(torch.sqrt(d2[off]).mean()) ** 2 if bool(off.any()) else 1.0
    spatial = areas[j] * torch.exp(-d2 / (2.0 * sigma_s2))
    for _ in range(normal_iters):
        r2 = torch.sum((normals[i] - normals[j]) ** 2, dim=1)
        w = spatial * torch.exp(-r2 / (2.0 * sigma_normal ** 2))
        filtered = torch.zeros_like(normals).index_add_(0, i, w[:, None] * normals[j])
        normals = filtered / torch.linalg.norm(filtered, dim=1, keepdim=True).clamp(min=1e-300)
    per_vertex = torch.bincount(faces.reshape(-1), minlength=len(x)).to(x.dtype).clamp(min=1.0)
    for _ in range(vertex_iters):
        centroids = x[faces].mean(dim=1)
        step = torch.zeros_like(x)
        for k in range(3):
            v = faces[:, k]
            push = normals * torch.sum(normals * (centroids - x[v]), dim=1, keepdim=True)
            step.index_add_(0, v, push)
        x += step / per_vertex[:, None]
    return x.cpu().numpy()
