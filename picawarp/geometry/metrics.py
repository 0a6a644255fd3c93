"""Shape and image metrics shared by training, mesh extraction, stylization and the report.

Meshes are ``trimesh.Trimesh`` objects or ``(vertices, faces)`` pairs; everything is computed
in float64 from the vertex and face arrays (no trimesh caches, no processing of the input).

Definitions
-----------
cubeness        sum_f A_f ||n_f||_1 / sum_f A_f over face unit normals n_f and face areas A_f:
                1 when every face is axis-aligned (a cube), 1.5 for a sphere (E|n_x| = 1/2 per
                axis), sqrt(3) at most.
surface samples points drawn uniformly by area (face chosen with probability A_f / A, then a
                uniform point of that triangle), reproducible from ``seed``.
Chamfer         with P ~ mesh and Q ~ reference, n samples each, and d(x, Y) the distance from x
                to the nearest sample of Y (scipy cKDTree):
                    chamfer = (mean_{p in P} d(p, Q) + mean_{q in Q} d(q, P)) / 2 / diag(reference)
Hausdorff           hausdorff = max(max_{p in P} d(p, Q), max_{q in Q} d(q, P)) / diag(reference)
                diag(reference) is the length of the reference's axis-aligned bounding-box
                diagonal. Both are sample-to-sample distances: for two identical surfaces sampled
                differently they read about 0.5 sqrt(area / n) / diag (the mean sample spacing), not 0;
                with the same mesh and seed the samples coincide and both are exactly 0.
                Query time grows with the gap between the surfaces (100k samples on this 2-core box:
                0.4 s for a gap of 1% of the diagonal, 2.6 s for 5%); pass a smaller n for far-apart shapes.
volume ratio    V(mesh) / V(reference), signed volumes by the divergence theorem (meaningful for
                closed, consistently oriented meshes: see :func:`is_watertight`).
area ratio      A(mesh) / A(reference).
components      faces joined by shared edges; the count and the largest one's share of the area.
watertight      every undirected edge is used by exactly two faces, once in each direction
                (closed, edge-manifold and consistently oriented).
PSNR            10 log10(1 / MSE) for images in [0, 1].
SSIM            Wang et al. 2004: 11x11 Gaussian window, sigma 1.5, C1 = 0.01^2, C2 = 0.03^2,
                over the window positions that fit inside the image ("valid"), averaged over
                positions and channels.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components as _graph_components
from scipy.spatial import cKDTree

DEFAULT_SAMPLES = 100_000


# ---- mesh basics ---------------------------------------------------------------------------

def mesh_arrays(mesh):
    """(vertices (V, 3) float64, faces (F, 3) int64) of a trimesh or a (vertices, faces) pair."""
    if isinstance(mesh, tuple | list):
        vertices, faces = mesh
    else:
        vertices, faces = mesh.vertices, mesh.faces
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    return vertices, faces


def face_cross(vertices, faces):
    """(F, 3) cross products (b - a) x (c - a): twice the area times the unit normal."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    return np.cross(b - a, c - a)


def face_areas(mesh):
    """(F,) triangle areas."""
    return 0.5 * np.linalg.norm(face_cross(*mesh_arrays(mesh)), axis=1)


def bbox_diagonal(mesh) -> float:
    """Length of the axis-aligned bounding box's diagonal."""
    vertices, _ = mesh_arrays(mesh)
    return float(np.linalg.norm(vertices.max(0) - vertices.min(0)))


def surface_area(mesh) -> float:
    return float(face_areas(mesh).sum())


def signed_volume(mesh) -> float:
    """Enclosed volume by the divergence theorem: sum_f a . (b x c) / 6 (outward faces: > 0)."""
    vertices, faces = mesh_arrays(mesh)
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    return float(np.einsum("ij,ij->", a, np.cross(b, c)) / 6.0)


# ---- cubeness ------------------------------------------------------------------------------

def mesh_cubeness(mesh) -> float:
    """Area-weighted mean of ||n_f||_1 over the face unit normals (1 cube, 1.5 sphere)."""
    cross = face_cross(*mesh_arrays(mesh))
    twice_area = np.linalg.norm(cross, axis=1)
    total = twice_area.sum()
    if total <= 0:
        raise ValueError("cubeness of a mesh with no area")
    # A_f ||n_f||_1 = ||cross_f||_1 / 2: no division by tiny areas.
    return float(np.abs(cross).sum() / total)


# ---- surface distances ---------------------------------------------------------------------

def surface_samples(mesh, n: int = DEFAULT_SAMPLES, seed: int = 0) -> np.ndarray:
    """(n, 3) points uniform by area on the surface, the same for the same mesh and seed."""
    vertices, faces = mesh_arrays(mesh)
    areas = 0.5 * np.linalg.norm(face_cross(vertices, faces), axis=1)
    if len(faces) == 0 or areas.sum() <= 0:
        raise ValueError("can't sample a mesh with no area")
    rng = np.random.default_rng(seed)
    face = rng.choice(len(faces), size=n, p=areas / areas.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)  # uniform in the triangle: (1 - s) a + s (1 - r2) b + s r2 c
    a, b, c = (vertices[faces[face, k]] for k in range(3))
    return (1 - s)[:, None] * a + (s * (1 - r2))[:, None] * b + (s * r2)[:, None] * c


def _nearest_distances(mesh, reference, n, seed):
    """Distances sample -> nearest sample, both ways, and the reference's diagonal."""
    p = surface_samples(mesh, n, seed)
    q = surface_samples(reference, n, seed)
    d_pq, _ = cKDTree(q).query(p, workers=-1)
    d_qp, _ = cKDTree(p).query(q, workers=-1)
    return d_pq, d_qp, bbox_diagonal(reference)


def chamfer_distance(mesh, reference, n: int = DEFAULT_SAMPLES, seed: int = 0) -> float:
    """Symmetric Chamfer distance: mean of the two mean nearest-sample distances / diag(ref)."""
    d_pq, d_qp, diag = _nearest_distances(mesh, reference, n, seed)
    return float(0.5 * (d_pq.mean() + d_qp.mean()) / diag)


def hausdorff_distance(mesh, reference, n: int = DEFAULT_SAMPLES, seed: int = 0) -> float:
    """Symmetric Hausdorff distance between the two sample sets / diag(reference)."""
    d_pq, d_qp, diag = _nearest_distances(mesh, reference, n, seed)
    return float(max(d_pq.max(), d_qp.max()) / diag)


def volume_ratio(mesh, reference) -> float | None:
    """V(mesh) / V(reference); None where the reference encloses no volume (an open surface, a
    single triangle: up to 1e-12 of its bounding box's)."""
    v_ref = signed_volume(reference)
    extent = np.ptp(mesh_arrays(reference)[0], axis=0)
    if not abs(v_ref) > 1e-12 * float(np.prod(np.maximum(extent, extent.max() * 1e-6))):
        return None
    return signed_volume(mesh) / v_ref


def area_ratio(mesh, reference) -> float:
    return surface_area(mesh) / surface_area(reference)


# ---- topology ------------------------------------------------------------------------------

def _directed_edges(faces):
    """The 3F directed edges (a->b, b->c, c->a of every face) and each one's undirected index."""
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    _, index = np.unique(np.sort(directed, axis=1), axis=0, return_inverse=True)
    return directed, index.reshape(-1)


def connected_components(mesh) -> tuple[int, float]:
    """(number of edge-connected face components, largest component's share of the area)."""
    vertices, faces = mesh_arrays(mesh)
    if len(faces) == 0:
        return 0, 0.0
    _, edge = _directed_edges(faces)
    n_faces = len(faces)
    # Bipartite graph faces -- edges: faces sharing an edge meet through it.
    rows = np.tile(np.arange(n_faces), 3)
    cols = n_faces + edge
    size = n_faces + int(edge.max()) + 1
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(size, size))
    count, label = _graph_components(graph, directed=False)
    label = label[:n_faces]
    _, label = np.unique(label, return_inverse=True)
    areas = face_areas((vertices, faces))
    per_component = np.bincount(label, weights=areas)
    total = per_component.sum()
    return int(per_component.size), float(per_component.max() / total) if total > 0 else 1.0


def is_watertight(mesh) -> bool:
    """Every edge used by exactly two faces, once in each direction."""
    _, faces = mesh_arrays(mesh)
    if len(faces) == 0:
        return False
    directed, edge = _directed_edges(faces)
    uses = np.bincount(edge)
    forward = np.bincount(edge, weights=directed[:, 0] < directed[:, 1])
    return bool(np.all(uses == 2) and np.all(forward == 1))


def shape_report(mesh, reference, n: int = DEFAULT_SAMPLES, seed: int = 0) -> dict:
    """Every shape metric of ``mesh`` against ``reference``, as a JSON-ready dict."""
    d_pq, d_qp, diag = _nearest_distances(mesh, reference, n, seed)
    components, largest = connected_components(mesh)
    return {
        "cubeness": mesh_cubeness(mesh),
        "reference_cubeness": mesh_cubeness(reference),
        "chamfer": float(0.5 * (d_pq.mean() + d_qp.mean()) / diag),
        "hausdorff": float(max(d_pq.max(), d_qp.max()) / diag),
        "volume_ratio": volume_ratio(mesh, reference),
        "area_ratio": area_ratio(mesh, reference),
        "components": components,
        "largest_component_area_fraction": largest,
        "watertight": is_watertight(mesh),
        "reference_watertight": is_watertight(reference),
        "vertices": int(len(mesh_arrays(mesh)[0])),
        "faces": int(len(mesh_arrays(mesh)[1])),
        "samples": int(n),
        "distance_unit": "reference bounding-box diagonal",
    }


# ---- images --------------------------------------------------------------------------------

def _as_image(x) -> torch.Tensor:
    """A float64 CPU tensor (..., H, W, C); a 2-D input becomes one channel."""
    t = torch.as_tensor(np.asarray(x) if not torch.is_tensor(x) else x.detach().cpu())
    t = t.to(torch.float64)
    return t[..., None] if t.ndim == 2 else t


def psnr_from_mse(mse: float) -> float:
    """-10 log10(mse): the PSNR in dB of images in [0, 1] with that mean squared error (100 dB
    for a zero error, as a training loss can reach)."""
    return -10.0 * math.log10(max(mse, 1e-10))


def psnr(a, b) -> float:
    """Peak signal-to-noise ratio in dB of images in [0, 1] (inf for identical images)."""
    a, b = _as_image(a), _as_image(b)
    mse = float(torch.mean((a - b) ** 2))
    return math.inf if mse == 0 else psnr_from_mse(mse)


def gaussian_window(size: int = 11, sigma: float = 1.5) -> torch.Tensor:
    """Normalized 1-D Gaussian of ``size`` taps (the 2-D window is its outer product)."""
    x = torch.arange(size, dtype=torch.float64) - (size - 1) / 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    return g / g.sum()


def ssim(a, b, window: int = 11, sigma: float = 1.5, k1: float = 0.01, k2: float = 0.03) -> float:
    """Mean structural similarity of images (H, W) or (..., H, W, C) with values in [0, 1].

    SSIM = (2 mu_a mu_b + C1)(2 cov_ab + C2) / ((mu_a^2 + mu_b^2 + C1)(var_a + var_b + C2)),
    local statistics under the Gaussian window (separable, valid positions only).
    """
    a, b = _as_image(a), _as_image(b)
    if a.shape != b.shape:
        raise ValueError(f"image shapes differ: {tuple(a.shape)} vs {tuple(b.shape)}")
    h, w = a.shape[-3], a.shape[-2]
    if h < window or w < window:
        raise ValueError(f"SSIM needs images of at least {window}x{window}, got {h}x{w}")
    # (..., H, W, C) -> (N, 1, H, W): every channel of every image is one plane.
    planes = lambda t: t.movedim(-1, -3).reshape(-1, 1, h, w)  # noqa: E731
    a, b = planes(a), planes(b)
    g = gaussian_window(window, sigma)
    blur = lambda t: torch.nn.functional.conv2d(  # noqa: E731
        torch.nn.functional.conv2d(t, g.view(1, 1, -1, 1)), g.view(1, 1, 1, -1)
    )
    mu_a, mu_b = blur(a), blur(b)
    var_a = blur(a * a) - mu_a**2
    var_b = blur(b * b) - mu_b**2
    cov = blur(a * b) - mu_a * mu_b
    c1, c2 = k1**2, k2**2
    s = ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / ((mu_a**2 + mu_b**2 + c1) * (var_a + var_b + c2))
    return float(s.mean())
