"""Geometry out of a radiance field: the density lattice, marching cubes, colours and cubeness.

Lattice       res^3 nodes x_ijk = lo + (hi - lo) (i, j, k) / (res - 1) over the scene box,
              sigma evaluated ``chunk`` nodes at a time without gradients, so memory is the
              lattice (4 res^3 bytes) plus one chunk of the MLP, for any res.
Surface       the level set sigma = tau, by Warp's marching cubes
              (``wp.geometry.IsoSurfaceMarchingCubes``, on the lattice's device, CPU or CUDA).
              The box's outer node layer is set to "empty" (0, the density the renderer sees
              outside the box) first, so that the surface is closed where the object touches
              the box; faces are turned to face outward (towards lower density).
Threshold     by default tau = ln 2 / delta with delta = diag(box) / samples, the longest step the
              training sampler takes (``samples`` stratified samples over a ray's chord of at
              most the box diagonal): the density at which one such step is half opaque,
              alpha = 1 - exp(-tau delta) = 1/2. It depends only on how the field was trained
              (box and samples), not on the field: where sigma > tau, a step of that length
              hides more than half of what lies behind, which is where rendered rays stop; a
              haze that never makes such a step half opaque is not surface. Measured on the
              built-in scene (1500 CPU steps, 96^3): Chamfer to the source mesh 0.0135 at tau,
              0.0095 at tau / 2, 0.048 at 2 tau (diagonal units); the density at the rays'
              median termination points was 1.4 tau.
Cavities      nodes below tau that no path of below-tau nodes (6-neighbours) joins to the
              lattice's boundary layer once the solid's gaps up to two lattice steps wide are
              sealed (a morphological closing by one step): bubbles inside a solid, and pockets
              joined to the outside only through a crack. No camera outside the solid sees them,
              so training leaves the density there unconstrained; a field free to put density
              anywhere (the hash grid) fills an object's inside with them, and each becomes an
              extra, inward-facing surface. By default they are filled (the density of their
              nearest occupied node) before marching cubes; a cavity holding a viewpoint (a
              camera inside a closed room) is seen from inside and stays. Measured on a hash
              field trained 600 s on 100 views of bunny00 (128^3 lattice, Chamfer to the source
              mesh in units of its diagonal): 0.0159 as extracted, 0.0054 with the bubbles
              filled, 0.0030 with the cracks sealed too (an MLP field of the same time: 0.0040,
              0.0039, 0.0039; ``benchmarks/field_geometry.py``).
Floaters      connected pieces (26-neighbours) of {sigma > tau} under a share of its nodes: a
              NeRF's haze, left out of a surface meant to be stylized (``stylize.guided``).
Colours       rgb = F(x_v, d = -n_v) at each vertex, seen along the inward normal (as a camera
              on the outward side sees it); n_v = area-weighted mean of the adjacent face normals.
Field cubeness
              C = sum_f A_f ||g_f / |g_f| ||_1 / sum_f A_f over the faces f of the extracted mesh
              with g_f = grad sigma at the face centroid (autograd), faces with |g_f| <= eps left
              out: the surface-weighted mean of |n|_1 of the normalized density gradient on the
              level set (1 axis-aligned, 1.5 a sphere, sqrt 3 at most), the field's analog of
              ``metrics.mesh_cubeness``.
World coordinates
              a mesh made from a normalized source mesh (``picawarp_normalization``,
              x_scene = s (x_mesh - offset)) is mapped back, x_mesh = x_scene / s + offset.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.ndimage as ndimage
import torch
import trimesh

from picawarp.checks import UserError, check_box, check_memory
from picawarp.data import scenes
from picawarp.files import atomic_path
from picawarp.geometry import metrics
from picawarp.warp_ops import bridge

DEFAULT_CHUNK = 1 << 16  # lattice nodes per MLP evaluation
LN2 = math.log(2.0)


# ---- the lattice ---------------------------------------------------------------------------

def box_arrays(box) -> tuple[np.ndarray, np.ndarray]:
    """(lo (3,), hi (3,)) float64 of a box given as (lo, hi) or a (2, 3) array/tensor."""
    lo, hi = check_box(np.asarray(box.tolist() if isinstance(box, torch.Tensor) else box,
                                  np.float64).reshape(-1), "box")
    return np.array(lo), np.array(hi)


def lattice_spacing(box, res: int) -> np.ndarray:
    """(3,) node spacing (hi - lo) / (res - 1) of a res^3 lattice over ``box``."""
    lo, hi = box_arrays(box)
    return (hi - lo) / (res - 1)


def lattice_points(box, res: int, start: int, stop: int, device=None) -> torch.Tensor:
    """(stop - start, 3) float32 positions of the lattice nodes with flat indices start:stop,
    flat index = (i res + j) res + k for node (i, j, k) along (x, y, z); on ``device`` (None:
    the CPU)."""
    lo, hi = box_arrays(box)
    idx = torch.arange(start, stop, device=device, dtype=torch.int64)
    ijk = torch.stack([idx // (res * res), (idx // res) % res, idx % res], -1).to(torch.float64)
    lo_t = torch.as_tensor(lo, device=device)
    step = torch.as_tensor((hi - lo) / (res - 1), device=device)
    return (lo_t + ijk * step).to(torch.float32)


def nearest_node(points: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor, res: int) -> torch.Tensor:
    """(..., 3) int64 index (i, j, k) of the node of a res^3 lattice over [lo, hi] nearest to
    each of ``points`` (..., 3), clamped into the lattice."""
    return ((points - lo) / (hi - lo) * (res - 1)).round().long().clamp(0, res - 1)


# the lattice (float32), its closed copy, marching cubes' own arrays (24); filling its cavities:
# a copy and the nearest occupied node's three int32 indices (16)
LATTICE_BYTES_PER_NODE = 40


def check_lattice_res(res) -> int:
    if isinstance(res, bool) or not isinstance(res, (int, np.integer)) or res < 2:
        raise UserError(f"lattice resolution must be an integer >= 2, not {res!r}")
    check_memory(float(res) ** 3 * LATTICE_BYTES_PER_NODE, f"a {res}^3 lattice", "--res")
    return int(res)


@torch.no_grad()
def density_lattice(field_sigma_fn, box, res: int, chunk: int = DEFAULT_CHUNK, device=None,
                    progress=None) -> torch.Tensor:
    """(res, res, res) float32 sigma at the lattice nodes, [i, j, k] = sigma(x_i, y_j, z_k).

    ``field_sigma_fn``: (N, 3) float32 -> (N,) densities (e.g. ``RadianceField.sigma``);
    evaluated ``chunk`` nodes at a time, with no gradient, on ``device`` (None: the field's,
    ``bridge.device_of``); ``progress(k)`` after each chunk.
    """
    res = check_lattice_res(res)
    device = bridge.device_of(field_sigma_fn) if device is None else torch.device(device)
    if chunk < 1:
        raise UserError(f"chunk must be positive, not {chunk}")
    n = res ** 3
    out = torch.empty(n, device=device, dtype=torch.float32)
    for start in range(0, n, chunk):
        stop = min(n, start + chunk)
        sigma = field_sigma_fn(lattice_points(box, res, start, stop, device))
        out[start:stop] = sigma.reshape(-1).to(torch.float32)
        if progress is not None:
            progress(1)
    return out.reshape(res, res, res)


def lattice_chunks(res: int, chunk: int = DEFAULT_CHUNK) -> int:
    """Number of chunks :func:`density_lattice` evaluates (for a progress bar's total)."""
    return -(-int(res) ** 3 // int(chunk))


# ---- the threshold -------------------------------------------------------------------------

def step_length(box, samples: int) -> float:
    """delta = diag(box) / samples: the longest step of ``samples`` stratified samples per ray
    (a ray's chord through the box is at most its diagonal)."""
    lo, hi = box_arrays(box)
    return float(np.linalg.norm(hi - lo)) / int(samples)


def default_threshold(box, samples: int) -> float:
    """tau = ln 2 / delta: the density at which one training step of length delta is half
    opaque, 1 - exp(-tau delta) = 1/2."""
    return LN2 / step_length(box, samples)


def empty_value(threshold: float) -> float:
    """What the box's outer layer is set to: 0 (no density: what the renderer sees outside the
    box), or threshold - 1 where 0 is not below the threshold."""
    return min(0.0, float(threshold) - 1.0)


def check_level_set(lattice: torch.Tensor, threshold: float) -> None:
    """UserError unless the lattice has nodes on both sides of the threshold."""
    lo, hi = float(lattice.min()), float(lattice.max())
    res = lattice.shape[0]
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise UserError(f"the density is not finite on the {res}^3 lattice")
    if hi <= threshold:
        raise UserError(f"the level set sigma = {threshold:.4g} is empty: the density is below it "
                        f"everywhere on the {res}^3 lattice (max {hi:.4g}): train the field "
                        f"longer, or extract it at a lower threshold (picawarp.extract --threshold)")
    if lo > threshold:
        raise UserError(f"the level set sigma = {threshold:.4g} is empty: the density is above it "
                        f"everywhere in the box (min {lo:.4g} on the {res}^3 lattice); extract it "
                        f"at a higher threshold (picawarp.extract --threshold)")


# ---- marching cubes ------------------------------------------------------------------------

def close_boundary(lattice: torch.Tensor, threshold: float, inplace: bool = False) -> torch.Tensor:
    """The lattice with its outer node layer clamped to at most :func:`empty_value` (a copy
    unless ``inplace``)."""
    closed = lattice if inplace else lattice.clone()
    e = empty_value(threshold)
    for axis in range(3):
        for end in (0, -1):
            closed.select(axis, end).clamp_(max=e)
    return closed


def marching_cubes(lattice: torch.Tensor, box, threshold: float, close: bool = True,
                   inplace: bool = False):
    """(vertices (V, 3) float64, faces (F, 3) int64) of the level set lattice = threshold.

    Warp's marching cubes on the lattice's device; node (i, j, k) sits at
    lo + (hi - lo) (i, j, k) / (res - 1). Faces face outward, towards lower values (Warp's
    winding faces the higher side and is reversed). ``close``: see :func:`close_boundary`;
    ``inplace``: close the given lattice itself instead of a copy (saves 4 res^3 bytes).
    """
    import warp as wp
    import warp.geometry  # noqa: F401  (the submodule is not imported by ``import warp``)

    bridge.init_warp()
    check_level_set(lattice, threshold)
    field = close_boundary(lattice, threshold, inplace) if close else lattice
    field = field.to(torch.float32).contiguous()
    lo, hi = box_arrays(box)
    with bridge.torch_stream(field):
        verts, indices = wp.geometry.IsoSurfaceMarchingCubes.extract(
            bridge.warp_view(field), float(threshold), lower=tuple(map(float, lo)),
            upper=tuple(map(float, hi)))
        vertices = verts.numpy().astype(np.float64)
        faces = indices.numpy().astype(np.int64).reshape(-1, 3)[:, ::-1].copy()
    if len(faces) == 0:
        raise UserError(f"the level set sigma = {threshold:.4g} has no faces on the "
                        f"{lattice.shape[0]}^3 lattice; try a finer --res or another --threshold")
    return vertices, faces


# ---- the solid: cavities and floaters --------------------------------------------------

def viewpoint_nodes(viewpoints, box, res: int) -> np.ndarray:
    """(K, 3) int64 lattice nodes nearest to the ``viewpoints`` (N, 3) that lie inside ``box``."""
    if viewpoints is None:
        return np.zeros((0, 3), np.int64)
    points = np.asarray(viewpoints, np.float64).reshape(-1, 3)
    lo, hi = box_arrays(box)
    inside = np.all((points >= lo) & (points <= hi), axis=1)
    return nearest_node(torch.from_numpy(points[inside]), torch.from_numpy(lo), torch.from_numpy(hi),
                        res).numpy()


SEAL_STEPS = 1  # gaps of the solid up to 2 lattice steps wide are sealed before cavities are found


def cavity_mask(lattice: torch.Tensor, threshold: float, viewpoints=None, box=None,
                seal: int = SEAL_STEPS) -> np.ndarray:
    """(n, n, n) bool: the cavities of the solid {lattice > threshold} (module docstring): the
    nodes below the threshold inside the solid once it is sealed (closed by ``seal`` lattice
    steps, 6-neighbours), those in a cavity holding a node nearest to one of ``viewpoints``
    (scene coordinates, in ``box``) left out."""
    occupied = lattice.cpu().numpy() > threshold
    sealed = occupied
    if seal > 0:
        sealed = ndimage.binary_closing(occupied, ndimage.generate_binary_structure(3, 1), seal)
    cavities = ndimage.binary_fill_holes(sealed) & ~occupied
    nodes = viewpoint_nodes(viewpoints, box, occupied.shape[0]) if box is not None else np.zeros((0, 3))
    if cavities.any() and len(nodes):
        labels, _ = ndimage.label(cavities)  # 6-neighbours, as binary_fill_holes joins them
        seen = np.unique(labels[nodes[:, 0], nodes[:, 1], nodes[:, 2]])
        cavities &= ~np.isin(labels, seen[seen > 0])
    return cavities


def fill_cavities(lattice: torch.Tensor, threshold: float, viewpoints=None, box=None,
                  seal: int = SEAL_STEPS) -> tuple[torch.Tensor, int]:
    """The lattice with its cavities (:func:`cavity_mask`) given the density of their nearest
    occupied node: (lattice, number of filled nodes). The lattice itself when none is filled."""
    cavities = cavity_mask(lattice, threshold, viewpoints, box, seal)
    if not cavities.any():
        return lattice, 0
    values = lattice.cpu().numpy().copy()
    nearest = ndimage.distance_transform_edt(values <= threshold, return_distances=False,
                                             return_indices=True)
    values[cavities] = values[tuple(nearest[k][cavities] for k in range(3))]
    return torch.from_numpy(values).to(lattice), int(cavities.sum())


def keep_mask(lattice: torch.Tensor, threshold: float, min_share: float, margin: int) -> np.ndarray:
    """(n, n, n) bool, False around the floaters: the connected pieces (26-neighbours) of
    {sigma > threshold} holding less than ``min_share`` of its nodes, grown by ``margin``
    nodes but never into a piece that stays."""
    occupied = lattice.cpu().numpy() > threshold
    labels, n = ndimage.label(occupied, structure=np.ones((3, 3, 3)))
    if n == 0:
        return np.ones_like(occupied)
    sizes = np.bincount(labels.ravel())[1:]
    big = np.nonzero(sizes >= min_share * sizes.sum())[0] + 1
    kept = np.isin(labels, big)
    floaters = occupied & ~kept
    if margin:
        floaters = ndimage.binary_dilation(floaters, structure=np.ones((3, 3, 3)), iterations=margin)
    return ~floaters | kept


def drop_floaters(mesh: trimesh.Trimesh, keep: np.ndarray, box) -> trimesh.Trimesh:
    """The faces of ``mesh`` whose centroid lies on a kept node of ``keep`` (nearest)."""
    lo, hi = (torch.as_tensor(c, dtype=torch.float64) for c in box_arrays(box))
    centres = torch.tensor(mesh.triangles_center, dtype=torch.float64)
    ijk = nearest_node(centres, lo, hi, keep.shape[0]).numpy()
    out = mesh.copy()
    out.update_faces(keep[ijk[:, 0], ijk[:, 1], ijk[:, 2]])
    out.remove_unreferenced_vertices()
    return out


# ---- mesh operations -----------------------------------------------------------------------

def largest_component(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The edge-connected component of largest area, its unused vertices dropped."""
    faces = np.asarray(mesh.faces)
    labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=len(faces))
    area = np.bincount(labels, weights=metrics.face_areas(mesh))
    keep = faces[labels == int(np.argmax(area))]
    used, inverse = np.unique(keep.reshape(-1), return_inverse=True)
    return trimesh.Trimesh(np.asarray(mesh.vertices)[used], inverse.reshape(-1, 3), process=False)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) unit normals: n_v = sum over adjacent faces of (b - a) x (c - a) (area-weighted),
    normalized; (0, 0, 0) for a vertex of zero-area faces only."""
    cross = metrics.face_cross(vertices, faces)
    n = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(n, faces[:, k], cross)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, length, out=np.zeros_like(n), where=length > 0)


@torch.no_grad()
def vertex_colors(field_fn, vertices: np.ndarray, normals: np.ndarray, chunk: int = DEFAULT_CHUNK,
                  device=None) -> np.ndarray:
    """(V, 4) uint8 RGBA: rgb = field_fn(x_v, -n_v)[1], the colour seen along the inward normal
    (evaluated on ``device``; None: the field's)."""
    device = bridge.device_of(field_fn) if device is None else torch.device(device)
    rgb = np.empty((len(vertices), 3), np.float32)
    for start in range(0, len(vertices), chunk):
        x = torch.as_tensor(vertices[start:start + chunk], dtype=torch.float32, device=device)
        d = -torch.as_tensor(normals[start:start + chunk], dtype=torch.float32, device=device)
        _, c = field_fn(x, d)
        rgb[start:start + chunk] = c.float().cpu().numpy()
    rgba = np.concatenate([rgb, np.ones((len(rgb), 1), np.float32)], axis=1)
    return np.round(np.clip(rgba, 0.0, 1.0) * 255.0).astype(np.uint8)


def density_gradients(field_sigma_fn, points: torch.Tensor, chunk: int = DEFAULT_CHUNK) -> torch.Tensor:
    """(N, 3) grad sigma at ``points`` by autograd, ``chunk`` points at a time (no graph kept)."""
    out = torch.empty_like(points)
    for start in range(0, points.shape[0], chunk):
        with torch.enable_grad():
            x = points[start:start + chunk].detach().clone().requires_grad_(True)
            (g,) = torch.autograd.grad(field_sigma_fn(x).sum(), x)
        out[start:start + chunk] = g.detach()
    return out


def field_cubeness(field_sigma_fn, vertices: np.ndarray, faces: np.ndarray, chunk: int = DEFAULT_CHUNK,
                   device=None, eps: float = 1e-8) -> float:
    """sum_f A_f ||g_f / |g_f| ||_1 / sum_f A_f at face centroids (module docstring), where
    |g_f| > eps; NaN if no face has a gradient. On ``device`` (None: the field's)."""
    device = bridge.device_of(field_sigma_fn) if device is None else torch.device(device)
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    area = 0.5 * np.linalg.norm(metrics.face_cross(v, f), axis=1)
    centroids = torch.as_tensor(v[f].mean(axis=1), dtype=torch.float32, device=device)
    g = density_gradients(field_sigma_fn, centroids, chunk).double().cpu().numpy()
    norm = np.linalg.norm(g, axis=1)
    ok = (norm > eps) & (area > 0)
    if not ok.any():
        return float("nan")
    l1 = np.abs(g[ok]).sum(axis=1) / norm[ok]
    return float((area[ok] * l1).sum() / area[ok].sum())


# ---- extraction ----------------------------------------------------------------------------

@dataclass
class Extraction:
    """An extracted mesh, in world coordinates and in the scene's, with how it was made."""

    mesh: trimesh.Trimesh  # world coordinates (normalization undone), vertex colours if asked
    scene_mesh: trimesh.Trimesh  # the same faces in the field's (scene) coordinates
    threshold: float
    res: int
    mesh_cubeness: float
    field_cubeness: float
    seconds: float
    cavity_nodes_filled: int = 0

    def summary(self) -> dict:
        return {"vertices": int(len(self.mesh.vertices)), "faces": int(len(self.mesh.faces)),
                "threshold": self.threshold, "res": self.res, "mesh_cubeness": self.mesh_cubeness,
                "field_cubeness": self.field_cubeness, "cavity_nodes_filled": self.cavity_nodes_filled,
                "seconds": self.seconds}


def extract_mesh(field_sigma_fn, box, threshold: float, res: int = 256, *, field_fn=None,
                 largest: bool = False, cavities: bool = False, viewpoints=None,
                 normalization: dict | None = None, chunk: int = DEFAULT_CHUNK, device=None,
                 progress=None) -> Extraction:
    """The level set sigma = threshold of a field over ``box`` as a closed, outward mesh.

    ``field_fn(x, d) -> (sigma, rgb)``: given, vertices get the colour seen along -n.
    ``largest``: keep the largest connected component only. ``cavities``: keep the surfaces of
    the cavities inside solids (by default they are filled, but for those holding one of
    ``viewpoints`` (N, 3), camera positions in scene coordinates). ``normalization``
    ({"scale", "offset"}): the returned ``mesh`` is mapped back to source coordinates.
    Cubeness of the mesh and of the field (its density gradient at the face centroids). The
    field is evaluated on ``device`` (None: the field's own, ``bridge.device_of``).
    """
    t0 = time.perf_counter()
    res = check_lattice_res(res)
    device = bridge.device_of(field_sigma_fn) if device is None else torch.device(device)
    lattice = density_lattice(field_sigma_fn, box, res, chunk, device, progress)
    filled = 0
    if not cavities:  # (an empty level set has none: marching cubes then names the problem)
        lattice, filled = fill_cavities(lattice, float(threshold), viewpoints, box)
    vertices, faces = marching_cubes(lattice, box, float(threshold), inplace=True)
    del lattice
    scene_mesh = trimesh.Trimesh(vertices, faces, process=False)
    if largest:
        scene_mesh = largest_component(scene_mesh)
    v, f = np.asarray(scene_mesh.vertices), np.asarray(scene_mesh.faces)
    if field_fn is not None:
        scene_mesh.visual.vertex_colors = vertex_colors(field_fn, v, vertex_normals(v, f), chunk, device)
    cube_field = field_cubeness(field_sigma_fn, v, f, chunk, device)
    mesh = scenes.denormalize_mesh(scene_mesh, normalization) if normalization else scene_mesh.copy()
    return Extraction(mesh, scene_mesh, float(threshold), res, metrics.mesh_cubeness(scene_mesh),
                      cube_field, time.perf_counter() - t0, filled)


def extract_trained(trained, res: int = 256, threshold: float | None = None, *, colors: bool = False,
                    largest: bool = False, cavities: bool = False, viewpoints=None,
                    normalization: dict | None = None, chunk: int = DEFAULT_CHUNK, device=None,
                    progress=None) -> Extraction:
    """:func:`extract_mesh` of a ``trainer.TrainedField``; threshold None: the default
    ln 2 / delta of its box and training samples per ray."""
    if threshold is None:
        threshold = default_threshold(trained.box, trained.config.samples)
    return extract_mesh(trained.field.sigma, trained.box, threshold, res,
                        field_fn=trained.field if colors else None, largest=largest,
                        cavities=cavities, viewpoints=viewpoints, normalization=normalization,
                        chunk=chunk, device=device, progress=progress)


MESH_FORMATS = ("ply", "obj", "glb")


def export_mesh(mesh: trimesh.Trimesh, path) -> None:
    """Write a mesh atomically; the format (ply, obj, glb) from the file's extension."""
    path = Path(path)
    kind = path.suffix.lower().lstrip(".")
    if kind not in MESH_FORMATS:
        raise UserError(f"{path}: unknown mesh format {path.suffix!r}; use one of "
                        f"{', '.join('.' + k for k in MESH_FORMATS)}")
    if not np.all(np.isfinite(np.asarray(mesh.vertices, np.float32))):
        raise UserError(f"{path}: the mesh's coordinates do not fit in float32 (its units are too "
                        "large or small for a mesh file)")
    with atomic_path(path) as tmp:
        mesh.export(tmp, file_type=kind)
