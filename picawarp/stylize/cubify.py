"""Cubic stylization of a triangle mesh (Liu & Jacobson, SIGGRAPH Asia 2019), computed as the
authors' own implementation (HTDerekLiu/CubicStylization_Cpp, libigl) computes it.

The mesh is scaled so that its bounding box's longest side is 1 (lambda = 0.2 is the paper's
default at that scale); the result is mapped back to the input's coordinates. Per vertex i:
d = rest and d~ = deformed edge vectors of the half-edges (j -> k) of every face around i
("spokes and rims"), n_i its unit area-weighted normal (libigl's ``per_vertex_normals``), a_i its
barycentric area (``massmatrix``), and two sets of cotangent weights:

- w_fe = cot(theta) / 2, theta the angle opposite edge e in face f (``cotmatrix_entries``);
- W_jk = sum of w_fe over the faces f of the edge (j, k): the ``cotmatrix`` entry L(j, k),
  1/2 (cot alpha + cot beta) for an edge between two faces.

Local-global iterations, alternately:
- local (``kernels/cubify.py``, one Warp launch for all vertices): every R_i by the ADMM on
      E_i(R) = 1/2 sum_{f ni i} sum_{(j -> k) in f} W_jk ||R d_jk - d~_jk||^2 + lambda_i a_i ||R n_i||_1
  (the authors weight each half-edge by its edge's cotmatrix entry: about twice the face's own
  w_fe of the global step, so lambda weighs half as much against ARAP as in a single energy);
  its constants and start are the authors' too (:class:`ADMMSettings`);
- global: with R fixed, U minimizes
      sum_i 1/2 sum_{f ni i} sum_{e = (j -> k) in f} w_fe ||R_i d_e - d~_e||^2
  (libigl's ``arap_rhs`` with spokes and rims, solved by ``min_quad_with_fixed`` on the
  ``cotmatrix``). An edge e of face f lies in the sets of f's three corners, so with
  R_f = R_f0 + R_f1 + R_f2, dE/dU = 0 at every free vertex is L U = K R: L the cotangent
  Laplacian sum_f w_fe (positive semi-definite), K R = G b / 3 with b_fe = w_fe R_f d_e and G the
  edge incidence (+1 at the head, -1 at the tail of an edge). L restricted to the free vertices,
  L_ff, is factored once (SuperLU) and solved for x, y and z every iteration; or (on a GPU,
  ``global_solve="cg"``) the whole iteration stays on the device: from the last positions U_f,
  conjugate gradients preconditioned by a multigrid V-cycle (``stylize.multigrid``) solve
  L_ff dU = b - L_ff U_f until the residual is CG_TOL of where it started (the solve's error a
  small part of the step), one CUDA graph an iteration. Neither L, K nor the factor depend on lambda: a :class:`CubifySystem` made once
  serves stylizations at several lambdas.
- stop when max |U - U_prev| < tol max |U - V| (relative displacement, tol 1e-3), at most 1000
  iterations.

Pins: the vertices the caller pins keep their rest positions; a connected component with none of
them pins one vertex, the first corner of its first face (the authors' F(0, 0)), so it stays
free to turn as a whole, which the L1 term rewards (2-13 degrees on common meshes). With
``keep_centroid`` such a component is moved afterwards (rigidly, which changes no term) so that
its area-weighted centroid is the rest one's: the same shape tessellated twice then lands in
the same place, wherever its first vertex is.
"""

from __future__ import annotations

import inspect
import math
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph
import scipy.sparse.linalg
import warp as wp
import warp.optim.linear

from picawarp.data.orientation import orient_faces
from picawarp.geometry.extraction import vertex_normals
from picawarp.kernels import cubify as kernels
from picawarp.kernels import sparse as sparse_kernels
from picawarp.stylize import multigrid
from picawarp.warp_ops import bridge

DEFAULT_LAMBDA = 0.2
DEFAULT_TOL = 1e-3
DEFAULT_MAX_ITERS = 1000
TINY_DISPLACEMENT = 1e-9  # floor of the displacement's denominator, in unit-box lengths
CG_TOL = 1e-3  # the conjugate-gradient global step: |residual| reduced by this factor (from the last U)
STATS_THREADS = 1024  # threads that place the solved vertices and sum an iteration's statistics
# the conjugate gradients' preconditioner: "multigrid" (stylize.multigrid's V-cycle) or
# "jacobi" (the diagonal; docs/stylization.md has both measured)
PRECONDITIONER = "multigrid"


@dataclass(frozen=True)
class ADMMSettings:
    """The per-vertex ADMM's constants (the authors' code: its ``cube_style_data::reset()`` sets
    ABSTOL 1e-5, over the struct's 1e-6)."""

    rho_init: float = 1e-3
    abstol: float = 1e-5
    reltol: float = 1e-3
    mu: float = 10.0
    tau: float = 2.0
    max_iters: int = 100
    # z and u start as the authors' program starts them (:func:`authors_admm_start`); False:
    # z = n_i, u = 0 (R = I's split). The ADMM takes about one step a vertex an iteration, so
    # its state carries the path, and the stopping rule (relative displacement < 1e-3) fires
    # somewhere along it: from z = n_i, u = 0 the authors' own program stops on their beetle at
    # lambda 1 after 202 iterations instead of 712, 0.006 of the diagonal (Chamfer) away.
    authors_start: bool = True
    # save z, u and rho of a vertex whose ADMM ran max_iters steps unconverged (False: it
    # starts from its last converged state next time, as in the authors' code; its rotation is
    # the last iterate either way). Saving them moves the same beetle result as much.
    keep_unconverged: bool = False


class MeshError(ValueError):
    """A mesh the stylization can't work on (no faces, non-manifold edges, degenerate faces)."""


@dataclass
class CubifyResult:
    vertices: np.ndarray  # (V, 3) stylized, in the input's coordinates
    faces: np.ndarray  # (F, 3), as given, each component wound one way (outward where closed)
    pins: np.ndarray  # the vertices held at their rest positions
    iterations: int
    converged: bool
    initial_energy: float  # the local energy at the rest shape with R = I: lambda sum_i a_i ||n_i||_1
    energies: list = field(default_factory=list)  # each iteration's local energy (the authors' objVal)
    displacements: list = field(default_factory=list)  # relative displacement of each iteration
    admm_iterations: list = field(default_factory=list)  # mean ADMM iterations per vertex
    seconds: float = 0.0  # precomputation + iterations
    cpu_seconds: float = 0.0  # the same, this process's CPU time (all its threads)


# ---- checks and mesh quantities ------------------------------------------------------------

def check_mesh(vertices: np.ndarray, faces: np.ndarray) -> None:
    """Raise MeshError where the stylization is undefined: no faces, bad indices, vertices in no
    face, zero-area faces, edges shared by more than two faces. A face listed more than once
    (the same three vertices) is allowed: every copy counts, as in the authors' code."""
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
        raise MeshError("the mesh has no triangle faces")
    if not np.all(np.isfinite(vertices)):
        raise MeshError("the mesh has non-finite vertex coordinates")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise MeshError("a face refers to a vertex that does not exist")
    unused = len(vertices) - np.unique(faces).size
    if unused:
        raise MeshError(f"{unused} vertices belong to no face")
    scale = max(float(np.ptp(vertices, axis=0).max()), 1e-300)
    twice_area = np.linalg.norm(_cross(vertices, faces), axis=1)
    degenerate = int(np.sum(twice_area <= 1e-12 * scale**2))
    if degenerate:
        raise MeshError(f"{degenerate} faces have zero area (cotangent weights are undefined)")
    unique = faces[np.unique(np.sort(faces, axis=1), axis=0, return_index=True)[1]]  # repeats once
    edges = np.sort(np.concatenate([unique[:, [0, 1]], unique[:, [1, 2]], unique[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges[:, 0] * len(vertices) + edges[:, 1], return_counts=True)
    shared = int(np.sum(counts > 2))
    if shared:
        raise MeshError(f"the mesh is not edge-manifold: {shared} edges are shared by more than two faces")


def _cross(vertices, faces):
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    return np.cross(b - a, c - a)


def oriented_faces(vertices, faces):
    """:func:`orient_faces` of ``faces``, where a face listed more than once is oriented once and
    every copy takes its winding (``faces`` itself where nothing changes)."""
    _, first, inverse = np.unique(np.sort(faces, axis=1), axis=0, return_index=True, return_inverse=True)
    if len(first) == len(faces):
        return orient_faces(vertices, faces)
    order = np.argsort(first)  # the triangles in the order of their first listing
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    oriented = orient_faces(vertices, faces[first[order]])[rank[inverse.reshape(-1)]]
    return faces if np.array_equal(oriented, faces) else oriented


def glibc_rand(count: int, seed: int = 1) -> np.ndarray:
    """The first ``count`` numbers of glibc's rand() after srand(seed) (seed 1: no srand call),
    as int64: its additive feedback generator r_i = r_{i-3} + r_{i-31} mod 2^32, output r >> 1."""
    r = [seed]
    for _ in range(30):
        hi, lo = divmod(r[-1], 127773)
        word = 16807 * lo - 2836 * hi
        r.append(word + 2147483647 if word < 0 else word)
    r += r[0:3]
    for i in range(34, 344 + count):
        r.append((r[i - 31] + r[i - 3]) & 0xFFFFFFFF)
    return np.array(r[344:], dtype=np.int64) >> 1


def authors_admm_start(n_vertices: int, ids=None) -> tuple[np.ndarray, np.ndarray]:
    """(z, u) (V, 3) each, as CubicStylization_Cpp's precomputation sets them: Eigen 3.4's
    ``setRandom()`` on 3 x N matrices (column-major: vertex by vertex), z first, each number
    -1 + 2 rand() / RAND_MAX with glibc's rand() from its default seed. ids: the vertices'
    indices among the N of the file as read (N = max + 1; default 0 .. V - 1)."""
    ids = np.arange(n_vertices) if ids is None else np.asarray(ids, dtype=np.int64)
    N = int(ids.max()) + 1
    values = -1.0 + 2.0 * glibc_rand(6 * N).astype(np.float64) / 2147483647.0
    return values[:3 * N].reshape(-1, 3)[ids], values[3 * N:].reshape(-1, 3)[ids]


def normalize_to_unit_box(vertices):
    """(vertices - centre) / scale with the bounding box's longest side -> 1, centred at 0."""
    lo, hi = vertices.min(0), vertices.max(0)
    centre, scale = (lo + hi) / 2, float((hi - lo).max())
    return (vertices - centre) / scale, centre, scale


def edge_vectors(vertices, faces):
    """(F, 3, 3): per face the edges 0->1, 1->2, 2->0 as vectors."""
    return vertices[faces[:, [1, 2, 0]]] - vertices[faces]


def cotangent_weights(vertices, faces):
    """(F, 3): cot / 2 of the angle opposite each edge 0->1, 1->2, 2->0 (at corner 2, 0, 1)."""
    p = vertices[faces]  # (F, 3 corners, 3)
    twice_area = np.linalg.norm(_cross(vertices, faces), axis=1)
    w = np.empty((len(faces), 3))
    for edge, corner in ((0, 2), (1, 0), (2, 1)):
        a = p[:, (corner + 1) % 3] - p[:, corner]
        b = p[:, (corner + 2) % 3] - p[:, corner]
        w[:, edge] = 0.5 * np.einsum("ij,ij->i", a, b) / twice_area
    return w


def cotmatrix_weights(faces, weights, n_vertices):
    """(F, 3): for each face's edge (j, k) (0->1, 1->2, 2->0) libigl's ``cotmatrix`` entry L(j, k),
    the sum of ``weights`` (cot / 2 of :func:`cotangent_weights`) over all faces of that edge."""
    j, k = (x.reshape(-1) for x in _edge_ends(faces))
    key = np.minimum(j, k) * np.int64(n_vertices) + np.maximum(j, k)
    _, edge = np.unique(key, return_inverse=True)
    return np.bincount(edge, weights=weights.reshape(-1))[edge].reshape(faces.shape)


def barycentric_areas(vertices, faces):
    """(V,): a third of the area of every face around the vertex."""
    area = 0.5 * np.linalg.norm(_cross(vertices, faces), axis=1)
    return np.bincount(faces.reshape(-1), weights=np.repeat(area / 3, 3), minlength=len(vertices))


def rotation_from_degrees(rx: float, ry: float, rz: float) -> np.ndarray:
    """Rz Ry Rx: turn about x, then y, then z (fixed axes), in degrees."""
    cx, sx = math.cos(math.radians(rx)), math.sin(math.radians(rx))
    cy, sy = math.cos(math.radians(ry)), math.sin(math.radians(ry))
    cz, sz = math.cos(math.radians(rz)), math.sin(math.radians(rz))
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


# ---- the global step's matrices ------------------------------------------------------------

def _edge_ends(faces):
    """(F, 3) tail j and head k of each face's edges 0->1, 1->2, 2->0."""
    return faces, faces[:, [1, 2, 0]]


def arap_laplacian(faces, weights, n_vertices):
    """L = sum over faces and edges (j, k) of w (e_j - e_k)(e_j - e_k)^T (positive semi-definite)."""
    j, k = (x.reshape(-1) for x in _edge_ends(faces))
    w = weights.reshape(-1)
    rows = np.concatenate([j, k, j, k])
    cols = np.concatenate([k, j, j, k])
    vals = np.concatenate([-w, -w, w, w])
    return sp.csr_matrix((vals, (rows, cols)), shape=(n_vertices, n_vertices))


def edge_incidence(faces, n_vertices):
    """G (V, 3F): column 3 f + e has +1 at the head and -1 at the tail of face f's edge e."""
    tail, head = (x.reshape(-1) for x in _edge_ends(faces))
    cols = np.arange(3 * len(faces))
    rows = np.concatenate([head, tail])
    vals = np.concatenate([np.ones(len(cols)), -np.ones(len(cols))])
    return sp.csr_matrix((vals, (rows, np.concatenate([cols, cols]))), shape=(n_vertices, 3 * len(faces)))


def rotation_rhs_matrix(faces, rest_edges, weights, n_vertices):
    """K (V, 3V) with K Rs = G b / 3, b_fe = w_e R_f d_e, Rs[3 i + a, c] = R_i[c, a] (stacked R_i^T).

    b = M Rs with M (3F, 3V): row 3 f + e holds w_e d_e[a] at column 3 f_s + a for each corner s.
    """
    F = len(faces)
    data = np.broadcast_to(weights[:, :, None, None] * rest_edges[:, :, None, :], (F, 3, 3, 3))
    cols = np.broadcast_to(3 * faces[:, None, :, None] + np.arange(3), (F, 3, 3, 3))
    M = sp.csr_matrix((data.reshape(-1), cols.reshape(-1), np.arange(0, 27 * F + 1, 9)),
                      shape=(3 * F, 3 * n_vertices))
    return (edge_incidence(faces, n_vertices) @ M / 3.0).tocsr()


def component_labels(faces, n_vertices) -> np.ndarray:
    """(V,) the connected component of every vertex (0, 1, ...)."""
    j, k = (x.reshape(-1) for x in _edge_ends(faces))
    graph = sp.coo_matrix((np.ones(len(j)), (j, k)), shape=(n_vertices, n_vertices))
    return scipy.sparse.csgraph.connected_components(graph, directed=False)[1]


def component_pins(faces, n_vertices, pinned=(), label=None):
    """The vertices to pin: ``pinned``, and for each connected component that has none of them
    the first corner of its first face (faces[0, 0] for the first face's component: the authors'
    one pinned vertex F(0, 0)). ``label``: the vertices' :func:`component_labels`, if known."""
    label = component_labels(faces, n_vertices) if label is None else label
    pinned = np.unique(np.asarray(pinned, dtype=np.int64))
    _, first_face = np.unique(label[faces[:, 0]], return_index=True)
    first = faces[first_face, 0]
    unpinned = first[~np.isin(label[first], label[pinned])]
    return np.union1d(pinned, unpinned)


def vertex_face_csr(faces, n_vertices):
    """(offsets (V + 1,), faces (3F,)): faces of vertex i are faces[offsets[i]:offsets[i + 1]]."""
    corner_vertex = faces.reshape(-1)
    order = np.argsort(corner_vertex, kind="stable")
    offsets = np.concatenate([[0], np.cumsum(np.bincount(corner_vertex, minlength=n_vertices))])
    return offsets.astype(np.int32), (order // 3).astype(np.int32)


# ---- the mesh's part: everything but lambda ------------------------------------------------

GLOBAL_SOLVES = ("auto", "factor", "cg")


class CubifySystem:
    """What the iterations need of one mesh that does not depend on lambda: the mesh in the
    unit box of the cube's frame, its weights, normals, areas and pins, and the global step's
    matrices L and K with the factor of L over the free vertices (made on first use) and its
    conjugate-gradient form on a device (:class:`DeviceGlobalStep`, one per device). Made once
    per mesh, it serves :func:`cubify` at any number of lambdas (the report's lambda strip):
    neither L, K nor the factor depend on lambda or on the iteration.

    vertices, faces, pinned, axes_rotation: as :class:`CubicStylizer` takes them.
    """

    def __init__(self, vertices, faces, *, pinned=(), axes_rotation=None):
        vertices = np.asarray(vertices, dtype=np.float64)
        given_faces = np.asarray(faces, dtype=np.int64)
        check_mesh(vertices, given_faces)
        self.faces = faces = oriented_faces(vertices, given_faces)  # vertex normals need one winding per component
        self.axes = np.eye(3) if axes_rotation is None else np.asarray(axes_rotation, dtype=np.float64)
        if not np.allclose(self.axes @ self.axes.T, np.eye(3), atol=1e-9) or np.linalg.det(self.axes) < 0:
            raise ValueError("axes_rotation must be a rotation matrix")
        pinned = np.asarray(pinned, dtype=np.int64).reshape(-1)
        if len(pinned) and (pinned.min() < 0 or pinned.max() >= len(vertices)):
            raise ValueError("a pinned vertex index is out of range")
        self.user_pins = np.unique(pinned)
        self.source = (vertices.copy(), given_faces.copy())  # what it was made from (:meth:`matches`)
        self.rest, self.centre, self.scale = normalize_to_unit_box(vertices @ self.axes)
        V = len(vertices)

        self.rest_edges = edge_vectors(self.rest, faces)
        self.weights = cotangent_weights(self.rest, faces)  # w_fe: the global step
        self.local_weights = cotmatrix_weights(faces, self.weights, V)  # W_jk: the local step
        self.normals = vertex_normals(self.rest, faces)
        self.areas = barycentric_areas(self.rest, faces)

        self.labels = component_labels(faces, V)
        self.pins = component_pins(given_faces, V, self.user_pins, self.labels)
        self.L = L = arap_laplacian(faces, self.weights, V).tocsc()
        self.K = rotation_rhs_matrix(faces, self.rest_edges, self.weights, V)
        self.free = np.setdiff1d(np.arange(V), self.pins)
        self.L_free = L[self.free][:, self.free].tocsc()
        self.pinned_rhs = L[self.free][:, self.pins] @ self.rest[self.pins]  # moved to the right
        self._factor = None
        self._device_steps = {}

    def matches(self, vertices, faces, pinned=(), axes_rotation=None) -> bool:
        """Whether this system was made from these vertices, faces, pins and axes."""
        axes = np.eye(3) if axes_rotation is None else np.asarray(axes_rotation, dtype=np.float64)
        pinned = np.unique(np.asarray(pinned, dtype=np.int64).reshape(-1))
        v, f = np.asarray(vertices), np.asarray(faces)
        return (v.shape == self.source[0].shape and f.shape == self.source[1].shape
                and np.array_equal(v, self.source[0]) and np.array_equal(f, self.source[1])
                and np.array_equal(pinned, self.user_pins) and np.array_equal(axes, self.axes))

    @property
    def factor(self):
        """SuperLU's factor of L over the free vertices (made on first use, then kept)."""
        if self._factor is None:
            self._factor = scipy.sparse.linalg.splu(self.L_free, permc_spec="MMD_AT_PLUS_A",
                                                    options={"SymmetricMode": True})
        return self._factor

    def device_step(self, device) -> "DeviceGlobalStep":
        """The global step's arrays and conjugate-gradient solver on a Warp device (made on
        first use per device, then kept)."""
        key = str(wp.get_device(device))
        if key not in self._device_steps:
            self._device_steps[key] = DeviceGlobalStep(self, device)
        return self._device_steps[key]


def default_global_solve(device, dtype="float64") -> str:
    """The global step's solver that is the faster on ``device``: SuperLU's factor on the CPU
    (also for a float32 local step), conjugate gradients on CUDA (docs/stylization.md)."""
    return "cg" if wp.get_device(device).is_cuda and dtype == "float64" else "factor"


class DeviceGlobalStep:
    """The global step's constant arrays on a Warp device, float64: L_ff (CSR) as a
    ``warp.optim.linear.LinearOperator`` with its preconditioner (``PRECONDITIONER``), the
    right-hand side's coefficients (``kernels.free_rotated_rhs``), L_fp V_p, the free vertices
    and the rest positions."""

    def __init__(self, system: CubifySystem, device, preconditioner: str | None = None):
        d = self.device = wp.get_device(device)
        L = system.L_free.tocsr()
        L.sort_indices()
        n = L.shape[0]
        self.offsets = wp.array(L.indptr.astype(np.int32), dtype=wp.int32, device=d)
        self.columns = wp.array(L.indices.astype(np.int32), dtype=wp.int32, device=d)
        self.values = wp.array(L.data.astype(np.float64), dtype=wp.float64, device=d)
        # (K R)_r = sum_i R_i c_ri with c_ri[a] = K[f_r, 3 i + a]
        K = system.K[system.free].tocoo()
        V = len(system.rest)
        pair, slot = np.unique(K.row.astype(np.int64) * V + K.col // 3, return_inverse=True)
        coefficients = np.zeros((len(pair), 3))
        np.add.at(coefficients, (slot.reshape(-1), K.col % 3), K.data)
        counts = np.bincount(pair // V, minlength=n)
        self.rhs_offsets = wp.array(np.r_[0, np.cumsum(counts)].astype(np.int32), dtype=wp.int32, device=d)
        self.rhs_vertices = wp.array((pair % V).astype(np.int32), dtype=wp.int32, device=d)
        self.rhs_coefficients = wp.array(coefficients, dtype=wp.vec3d, device=d)
        self.pinned_rhs = wp.array(np.asarray(system.pinned_rhs, dtype=np.float64), dtype=wp.vec3d, device=d)
        self.free = wp.array(system.free.astype(np.int32), dtype=wp.int32, device=d)
        self.rest = wp.array(system.rest, dtype=wp.vec3d, device=d)
        self.operator = warp.optim.linear.LinearOperator((n, n), wp.float64, d, self.product)
        kind = preconditioner or PRECONDITIONER
        if kind == "multigrid":
            self.preconditioner = multigrid.VCycle(L, d).operator
        elif kind == "jacobi":
            self.inverse_diagonal = wp.array(1.0 / L.diagonal(), dtype=wp.float64, device=d)
            self.preconditioner = warp.optim.linear.LinearOperator((n, n), wp.float64, d, self.jacobi)
        else:
            raise ValueError(f"unknown preconditioner {kind!r}: multigrid or jacobi")

    def product(self, x, y, z, alpha, beta):
        """z = alpha L_ff x + beta y."""
        wp.launch(sparse_kernels.csr_product, dim=x.shape[0], device=self.device,
                  inputs=[self.offsets, self.columns, self.values, x, y, wp.float64(alpha), wp.float64(beta)],
                  outputs=[z])

    def jacobi(self, x, y, z, alpha, beta):
        """z = alpha D^-1 x + beta y, D the diagonal of L_ff."""
        wp.launch(sparse_kernels.jacobi_product, dim=x.shape[0], device=self.device,
                  inputs=[self.inverse_diagonal, x, y, wp.float64(alpha), wp.float64(beta)], outputs=[z])


# ---- the solver ----------------------------------------------------------------------------

class CubicStylizer:
    """Precomputed state of one stylization; :meth:`step` runs one local-global iteration.

    vertices (V, 3), faces (F, 3): the input mesh (any position and scale).
    lam: lambda, a number or one value per vertex (>= 0).
    pinned: indices of vertices that must not move; a component with none of them pins the first
        corner of its first face (module docstring).
    axes_rotation: 3x3 rotation whose columns are the cube's axes; the mesh is stylized in that
        frame (normalized there too) and turned back. None: the coordinate axes.
    keep_centroid: move each component without user pins so that its area-weighted centroid
        stays where it was (the result's shape is the same).
    device: Warp device of the local step ("cpu", "cuda", "cuda:0").
    dtype: "float64" (default) or "float32" for the local step; the global step is float64.
    start_ids: (V,) each vertex's index in the file it was read from, where vertices were
        merged or dropped since (the authors' ADMM start is drawn per file vertex).
    system: a :class:`CubifySystem` of the same vertices, faces, pins and axes, shared by
        several stylizations (None: made here).
    global_solve: "factor" (SuperLU's factor on the CPU, the rotations copied there and the
        positions back every iteration), "cg" (conjugate gradients on ``device``, warm-started
        from the last positions: every iteration stays there; float64 only), or "auto": the
        faster on the device (:func:`default_global_solve`).
    """

    def __init__(self, vertices, faces, lam=DEFAULT_LAMBDA, *, pinned=(), axes_rotation=None,
                 keep_centroid=False, device="cpu", dtype="float64", admm: ADMMSettings = ADMMSettings(),
                 start_ids=None, system: CubifySystem | None = None, global_solve="auto"):
        bridge.init_warp()
        if system is None:
            system = CubifySystem(vertices, faces, pinned=pinned, axes_rotation=axes_rotation)
        elif not system.matches(vertices, faces, pinned, axes_rotation):
            raise ValueError("the CubifySystem was made from other vertices, faces, pins or axes")
        V = len(system.rest)
        lam = np.broadcast_to(np.asarray(lam, dtype=np.float64), (V,)).copy()
        if not np.all(np.isfinite(lam)) or lam.min() < 0:
            raise ValueError("lambda must be finite and >= 0")
        if global_solve not in GLOBAL_SOLVES:
            raise ValueError(f"global_solve must be one of {', '.join(GLOBAL_SOLVES)}, not {global_solve!r}")
        if global_solve == "auto":
            global_solve = default_global_solve(device, dtype)
        if global_solve == "cg" and dtype != "float64":
            raise ValueError("the conjugate-gradient global step runs in float64 only")
        self.system, self.admm, self.device = system, admm, device
        self.global_solve = global_solve
        self.keep_centroid = bool(keep_centroid)
        for name in ("faces", "axes", "user_pins", "rest", "centre", "scale", "rest_edges", "weights",
                     "local_weights", "normals", "areas", "labels", "pins", "L", "K", "free", "pinned_rhs"):
            setattr(self, name, getattr(system, name))
        self.penalty = lam * self.areas
        self._U = self.rest.copy()
        self._init_device_state(dtype, start_ids)
        self._rotations = np.broadcast_to(np.eye(3), (V, 3, 3)).copy()
        self.last_admm_iterations = 0.0
        self.last_energy = self.energy()

    @property
    def solver(self):
        """SuperLU's factor of the global step (the system's)."""
        return self.system.factor

    def _init_device_state(self, dtype, start_ids=None):
        """Warp arrays of the local step: mesh constants and the warm-started ADMM state."""
        self.np_dtype = {"float64": np.float64, "float32": np.float32}[dtype]
        T = {"float64": wp.float64, "float32": wp.float32}[dtype]
        self.T, self.vec3, self.mat33 = T, wp.types.vector(3, T), wp.types.matrix((3, 3), T)
        V, d, f = len(self.rest), self.device, self.np_dtype
        offsets, vf = vertex_face_csr(self.faces, V)
        self.wp_faces = wp.array(self.faces.astype(np.int32), dtype=wp.int32, device=d)
        self.wp_rest_edges = wp.array(self.rest_edges.astype(f), dtype=self.vec3, device=d)
        self.wp_weights = wp.array(self.local_weights.astype(f), dtype=T, device=d)
        self.wp_offsets = wp.array(offsets, dtype=wp.int32, device=d)
        self.wp_vf = wp.array(vf, dtype=wp.int32, device=d)
        self.wp_normals = wp.array(self.normals.astype(f), dtype=self.vec3, device=d)
        self.wp_penalty = wp.array(self.penalty.astype(f), dtype=T, device=d)
        # ADMM state, kept from one local step to the next
        if self.admm.authors_start:
            z, u = authors_admm_start(V, start_ids)
        else:
            z, u = self.normals, np.zeros((V, 3))
        self.wp_z = wp.array(z.astype(f), dtype=self.vec3, device=d)
        self.wp_u = wp.array(u.astype(f), dtype=self.vec3, device=d)
        self.wp_rho = wp.full(V, self.admm.rho_init, dtype=T, device=d)
        self.wp_positions = wp.zeros(V, dtype=self.vec3, device=d)
        self.wp_covariance = wp.zeros(V, dtype=self.mat33, device=d)
        self.wp_spread = wp.zeros(V, dtype=T, device=d)
        self.wp_rotations = wp.zeros(V, dtype=self.mat33, device=d)
        self.wp_iterations = wp.zeros(V, dtype=wp.int32, device=d)
        self.wp_energy = wp.zeros(V, dtype=T, device=d)
        if self.global_solve == "cg":
            self._init_device_iteration()

    # -- the positions and rotations, wherever they are kept --

    @property
    def U(self) -> np.ndarray:
        """(V, 3) float64 current positions (unit box, the cube's frame); with the
        conjugate-gradient global step they live on the device and are copied when asked for."""
        if self._U is None:
            self._U = self.wp_positions.numpy().astype(np.float64)
        return self._U

    @U.setter
    def U(self, value):
        self._U = np.array(value, dtype=np.float64)
        if self.global_solve == "cg":
            self.wp_positions.assign(self._U)
            self.wp_solution.assign(self._U[self.free])

    @property
    def last_rotations(self) -> np.ndarray:
        """(V, 3, 3) float64 rotations of the last local step (I before any)."""
        if self._rotations is None:
            self._rotations = self.wp_rotations.numpy().astype(np.float64)
        return self._rotations

    # -- the two steps --

    def _launch_local_step(self):
        """The covariance and ADMM launches of the local step at wp_positions."""
        V, T, a = len(self.rest), self.T, self.admm
        wp.launch(kernels.spokes_rims_covariance, dim=V, device=self.device,
                  inputs=[self.wp_faces, self.wp_rest_edges, self.wp_weights, self.wp_positions,
                          self.wp_offsets, self.wp_vf, self.wp_covariance, self.wp_spread])
        wp.launch(kernels.admm_rotations, dim=V, device=self.device,
                  inputs=[self.wp_covariance, self.wp_spread, self.wp_normals, self.wp_penalty, self.wp_z,
                          self.wp_u, self.wp_rho, int(a.max_iters), T(a.abstol), T(a.reltol), T(a.mu),
                          T(a.tau), int(a.keep_unconverged), self.wp_rotations, self.wp_iterations,
                          self.wp_energy])

    def local_step(self) -> np.ndarray:
        """(V, 3, 3) float64: every vertex's rotation for the current U (one ADMM launch);
        ``last_energy``: the local energy sum_i E_i(R_i) at U."""
        self.wp_positions.assign(self.U.astype(self.np_dtype))
        self._launch_local_step()
        self.last_admm_iterations = float(self.wp_iterations.numpy().mean())
        self.last_energy = float(self.wp_energy.numpy().sum(dtype=np.float64))
        self._rotations = self.wp_rotations.numpy().astype(np.float64)
        return self._rotations

    def global_step(self, R: np.ndarray) -> np.ndarray:
        """(V, 3): the minimizer of energy(., R, self.weights) with the pins at rest (three solves,
        one factor)."""
        rhs = self.rotated_rhs(R)
        U = self.rest.copy()
        U[self.free] = self.solver.solve(rhs[self.free] - self.pinned_rhs)
        return U

    def rotated_rhs(self, R: np.ndarray) -> np.ndarray:
        """(V, 3) K R = sum_{f, e = (j -> k)} w_fe R_f d_e / 3 added at k, subtracted at j."""
        return self.K @ R.transpose(0, 2, 1).reshape(-1, 3)

    def step(self) -> tuple[float, float]:
        """One local-global iteration: (the local energy sum_i E_i(R_i) at its start, with the
        rotations it found (the authors' ``objVal``), relative displacement)."""
        if self.global_solve == "cg":
            return self._device_step()
        R = self.local_step()
        U = self.global_step(R)
        moved = np.abs(U - self.U).max()
        total = max(np.abs(U - self.rest).max(), TINY_DISPLACEMENT)
        self.U = U
        return self.last_energy, float(moved / total)

    # -- the whole iteration on the device (global_solve "cg") --

    def _init_device_iteration(self):
        """The conjugate-gradient state of the global step (warm-started from the positions:
        the free ones are its unknowns) and the iteration's statistics."""
        d = self.device
        self._global = step = self.system.device_step(d)
        self.wp_positions.assign(self.rest)
        self.wp_solution = wp.array(self.rest[self.free], dtype=wp.vec3d, device=d)
        self.wp_rhs = wp.zeros(len(self.free), dtype=wp.vec3d, device=d)
        self.wp_residual = wp.zeros(len(self.free), dtype=wp.vec3d, device=d)
        self.wp_correction = wp.zeros(len(self.free), dtype=wp.vec3d, device=d)
        self.wp_partial = wp.zeros((STATS_THREADS, 4), dtype=wp.float64, device=d)
        self.wp_stats = wp.zeros(4, dtype=wp.float64, device=d)
        self._graph = None
        self._iterations_run = 0
        self._capture = wp.get_device(d).is_cuda and wp.is_conditional_graph_supported()
        # on CUDA without conditional graph nodes the solver checks its residual on the host
        # (Warp >= 1.20 asks whether the solver captures graphs of its own; 1.19 has no such
        # option, and with check_every 0 its solver is capturable as it is)
        graph_option = ({"use_graph": self._capture} if "use_graph" in
                        inspect.signature(wp.optim.linear.CG.__init__).parameters else {})
        self._cg = wp.optim.linear.CG(step.operator, self.wp_residual, self.wp_correction, tol=CG_TOL, atol=0.0,
                                      M=step.preconditioner, check_every=0 if self._capture or
                                      not wp.get_device(d).is_cuda else 10, **graph_option)

    def _launch_iteration(self):
        """Every launch of one iteration: local step, right-hand side b, its residual at the
        last positions, conjugate gradients for the correction, the new positions and the
        statistics."""
        g, d = self._global, self.device
        self._launch_local_step()
        wp.launch(kernels.free_rotated_rhs, dim=len(self.free), device=d,
                  inputs=[g.rhs_offsets, g.rhs_vertices, g.rhs_coefficients, self.wp_rotations,
                          g.pinned_rhs], outputs=[self.wp_rhs])
        g.product(self.wp_solution, self.wp_rhs, self.wp_residual, -1.0, 1.0)  # b - L_ff U_f
        self.wp_correction.zero_()
        self._cg()
        wp.launch(kernels.place_free_vertices, dim=STATS_THREADS, device=d,
                  inputs=[g.free, self.wp_correction, g.rest, self.wp_energy, self.wp_iterations,
                          STATS_THREADS], outputs=[self.wp_solution, self.wp_positions, self.wp_partial])
        wp.launch(kernels.iteration_stats, dim=1, device=d, inputs=[self.wp_partial],
                  outputs=[self.wp_stats])

    def _device_step(self) -> tuple[float, float]:
        """:meth:`step` with every array on the device: one CUDA graph per iteration after the
        first (which loads the modules), and four numbers copied back."""
        if self._graph is None and self._capture and self._iterations_run > 0:
            with wp.ScopedCapture(device=self.device) as capture:
                self._launch_iteration()
            self._graph = capture.graph
        if self._graph is not None:
            wp.capture_launch(self._graph)
        else:
            self._launch_iteration()
        self._iterations_run += 1
        energy, taken, moved, total = self.wp_stats.numpy()
        self._U = self._rotations = None  # on the device now
        self.last_energy = float(energy)
        self.last_admm_iterations = float(taken) / len(self.rest)
        return self.last_energy, float(moved / max(total, TINY_DISPLACEMENT))

    # -- energy and output --

    def energy(self, U=None, R=None, weights=None) -> float:
        """sum_i E_i(R_i) at U: the local steps' energy (W, the authors' ``objVal``), or with
        ``weights`` (F, 3) for W (self.weights: the energy the global step minimizes);
        defaults: the current U and the last rotations (E(V, I) before any step)."""
        U = self.U if U is None else U
        R = self.last_rotations if R is None else R
        weights = self.local_weights if weights is None else weights
        deformed = edge_vectors(U, self.faces)
        arap = 0.0
        for corner in range(3):  # every edge of a face, rotated by each of its corners
            rotated = np.matmul(self.rest_edges, R[self.faces[:, corner]].transpose(0, 2, 1))  # R d
            arap += 0.5 * np.sum(weights * np.sum((rotated - deformed) ** 2, axis=-1))
        Rn = (R * self.normals[:, None, :]).sum(axis=-1)
        cube = np.abs(Rn).sum(axis=1) @ self.penalty
        return float(arap + cube)

    def anchored(self, U) -> np.ndarray:
        """U with every component that has no user pin moved so that its area-weighted centroid
        (rest areas) is the rest one's."""
        U = U.copy()
        n = self.labels.max() + 1
        held = np.zeros(n, dtype=bool)
        held[self.labels[self.user_pins]] = True
        weight = np.bincount(self.labels, weights=self.areas, minlength=n)
        for c in range(3):
            shift = np.bincount(self.labels, weights=self.areas * (self.rest[:, c] - U[:, c]), minlength=n)
            U[:, c] += np.where(held, 0.0, shift / np.maximum(weight, 1e-300))[self.labels]
        return U

    def output_vertices(self, U=None) -> np.ndarray:
        """U (anchored where keep_centroid) mapped back to the input's frame, position and scale."""
        U = self.U if U is None else U
        if self.keep_centroid:
            U = self.anchored(U)
        return (U * self.scale + self.centre) @ self.axes.T


def cubify(vertices, faces, lam=DEFAULT_LAMBDA, *, max_iters=DEFAULT_MAX_ITERS, tol=DEFAULT_TOL,
           pinned=(), axes_rotation=None, keep_centroid=False, device="cpu", dtype="float64",
           admm: ADMMSettings = ADMMSettings(), start_ids=None, callback=None,
           system: CubifySystem | None = None, global_solve="auto") -> CubifyResult:
    """Stylize (vertices, faces) until the relative displacement is < tol or max_iters.

    callback(iteration, energy, displacement, admm_iterations), if given, runs after each
    iteration (a progress bar). ``system``: a :class:`CubifySystem` of the same mesh, pins and
    axes, to share its factorization between calls at several lambdas. See
    :class:`CubicStylizer` for the other arguments.
    """
    start, cpu_start = time.perf_counter(), time.process_time()
    solver = CubicStylizer(vertices, faces, lam, pinned=pinned, axes_rotation=axes_rotation,
                           keep_centroid=keep_centroid, device=device, dtype=dtype, admm=admm,
                           start_ids=start_ids, system=system, global_solve=global_solve)
    result = CubifyResult(vertices=None, faces=solver.faces, pins=solver.pins, iterations=0, converged=False,
                          initial_energy=solver.energy())
    for it in range(1, max_iters + 1):
        energy, displacement = solver.step()
        result.iterations = it
        result.energies.append(energy)
        result.displacements.append(displacement)
        result.admm_iterations.append(solver.last_admm_iterations)
        if callback is not None:
            callback(it, energy, displacement, solver.last_admm_iterations)
        if displacement < tol:
            result.converged = True
            break
    result.vertices = solver.output_vertices()
    result.seconds = time.perf_counter() - start
    result.cpu_seconds = time.process_time() - cpu_start
    return result
