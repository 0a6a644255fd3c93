"""Stage 2 by a mesh-guided deformation: Liu & Jacobson on the extracted stage-1 surface, carried
to the field as a backward deformation on a lattice.

The frozen stage-1 field F0 = (sigma0, rgb0) is stylized by moving it, as in ``stylize`` (the
``deform`` method), but the deformation is not learned from the field's normals: it is the one
Liu & Jacobson's cubic stylization (``picawarp.cubify``, ARAP + lambda a_i |R_i n_i|_1, per-vertex
rotations) gives the stage-1 surface itself:

0. the stage-1 density is resampled on the res^3 extraction lattice (trilinear between nodes,
   ``stylize.LatticeDensityField``): the NeRF's bumps below the lattice scale would otherwise
   come back when the moved field is extracted again (bunny: 1.458 against the stylized mesh's
   1.408 with the MLP's density, 1.357 with the lattice's);
1. S = its level set sigma0 = tau, extracted on that lattice (``geometry``);
2. v_i -> v'_i: S cubified at lambda (0.2 on the unit box, the paper's default);
3. the backward map B(x) = x + D(x) must send each stylized vertex back where it came from,
   B(v'_i) = v_i; D lives on a lattice of the scene box (trilinear) and is the smoothest field
   that does so, in the least-squares sense

       min_D  sum_i a_i |D(v'_i) - (v_i - v'_i)|^2  +  mu h sum_(a,b) |D_a - D_b|^2

   (a_i the stylized vertex areas, (a, b) the lattice edges, h the lattice step, mu = smooth
   cells x h, so that D keeps the displacement's detail down to about that many cells and
   extends it harmonically into empty space and the interior);
4. sigma'(x) = sigma0(B(x)) (the lattice's), rgb'(x, d) = rgb0(B(x), d) (the MLP's;
   ``stylize.DeformedField``): the level set
   of sigma' is S moved onto the stylized mesh, colour carried along.

Floaters and bubbles: the small pieces of {sigma0 > tau} (each under ``floaters`` = 1% of it)
are left out of the stylized field (its density is 0 where B(x) falls near them), and the
cavities inside solids (lattice nodes below tau enclosed by occupied ones) are filled, so the
stylized scene is its objects alone: Liu & Jacobson stylize a clean mesh, not a NeRF's haze.

Density is only moved: the geometry can neither vaporize nor crumple, and it is exactly as cubic
as the mesh stylization of the same surface, up to the lattice's interpolation.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np
import scipy.ndimage as ndimage
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch
import trimesh
from torch import nn

from picawarp.geometry import extraction, metrics
from picawarp.stylize import cubify
from picawarp.stylize.deformed import DeformedField, GridDeformation, LatticeDensityField


@dataclass
class GuidedConfig:
    lam: float = cubify.DEFAULT_LAMBDA  # Liu & Jacobson's lambda (on the unit box)
    res: int = 128  # lattice of the stage-1 extraction (the surface that is stylized)
    grid: int = 0  # nodes per axis of the deformation lattice (0: res; a finer lattice than
    #                the surface's vertices leaves tents between them, measured on a sphere)
    smooth: float = 0.01  # mu in lattice steps (sphere, 64^3: fit residual 0.3% of the motion)
    cg_iters: int = 400  # conjugate-gradient iterations at the finest level
    max_cubify_iters: int = cubify.DEFAULT_MAX_ITERS
    threshold: float | None = None  # level of the surface; None: geometry's default
    floaters: float = 0.01  # density is left out of the pieces of {sigma0 > tau} holding less
    #                         than this share of it (NeRF floaters; 0: keep everything)
    floater_margin: int = 2  # lattice nodes left out around a floater
    fill_cavities: bool = True  # fill the bubbles inside solids (unseen, but extra surfaces)

    def to_dict(self) -> dict:
        return asdict(self)


# ---- the least-squares lattice fit ------------------------------------------------------------

def trilinear_matrix(points: np.ndarray, lo: np.ndarray, hi: np.ndarray, n: int) -> sp.csr_matrix:
    """(P, n^3) weights of trilinear interpolation of node values at ``points`` (flat node index
    (i * n + j) * n + k); points outside the lattice are clamped to it."""
    u = np.clip((points - lo) / (hi - lo) * (n - 1), 0.0, n - 1 - 1e-9)
    base = np.floor(u).astype(np.int64)
    f = u - base
    rows, cols, vals = [], [], []
    for corner in range(8):
        o = np.array([(corner >> 2) & 1, (corner >> 1) & 1, corner & 1])
        idx = base + o
        w = np.prod(np.where(o == 1, f, 1.0 - f), axis=1)
        rows.append(np.arange(len(points)))
        cols.append((idx[:, 0] * n + idx[:, 1]) * n + idx[:, 2])
        vals.append(w)
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(len(points), n ** 3))


def lattice_laplacian(n: int) -> sp.csr_matrix:
    """sum over the lattice edges (a, b) of |x_a - x_b|^2 as x^T L x (the graph Laplacian)."""
    diff = sp.diags([-np.ones(n - 1), np.ones(n - 1)], [0, 1], shape=(n - 1, n))
    d1 = (diff.T @ diff).tocsr()
    eye = sp.identity(n, format="csr")
    return (sp.kron(sp.kron(d1, eye), eye) + sp.kron(sp.kron(eye, d1), eye)
            + sp.kron(sp.kron(eye, eye), d1)).tocsr()


def upsample_lattice(values: np.ndarray, n: int) -> np.ndarray:
    """(3, m, m, m) node values -> (3, n, n, n) by trilinear interpolation (coarse-to-fine start)."""
    v = torch.as_tensor(values, dtype=torch.float64)[None]
    return nn.functional.interpolate(v, size=(n, n, n), mode="trilinear",
                                     align_corners=True)[0].numpy()


def fit_lattice(points: np.ndarray, targets: np.ndarray, weights: np.ndarray, box, n: int,
                smooth: float, iters: int, x0: np.ndarray | None = None) -> np.ndarray:
    """(3, n, n, n) lattice D minimizing sum_i w_i |D(p_i) - t_i|^2 + mu h sum_edges |D_a - D_b|^2
    (w_i areas: the first sum is the surface integral of the misfit; mu h sum_edges |dD|^2 is
    mu times the volume integral of |grad D|^2; mu = smooth h), by Jacobi-preconditioned
    conjugate gradients on the normal equations."""
    lo, hi = (np.asarray(c, dtype=np.float64) for c in box)
    h = float(np.max(hi - lo)) / (n - 1)
    A = trilinear_matrix(points, lo, hi, n)
    W = sp.diags(weights)
    M = (A.T @ W @ A + (smooth * h * h) * lattice_laplacian(n)).tocsr()
    precond = sp.diags(1.0 / np.maximum(M.diagonal(), 1e-30))
    out = np.empty((3, n ** 3))
    for c in range(3):
        b = A.T @ (weights * targets[:, c])
        start = None if x0 is None else x0[c].reshape(-1)
        out[c], _ = spla.cg(M, b, x0=start, M=precond, maxiter=iters, rtol=1e-8)
    return out.reshape(3, n, n, n)


def fit_deformation(points, targets, weights, box, n: int, smooth: float, iters: int) -> np.ndarray:
    """:func:`fit_lattice` coarse to fine (n/4, n/2, n), each level started from the last one
    upsampled: the harmonic extension far from the surface converges on the coarse lattices."""
    levels = [m for m in (n // 4, n // 2) if m >= 8] + [n]
    values = None
    for m in levels:
        start = None if values is None else upsample_lattice(values, m)
        values = fit_lattice(points, targets, weights, box, m, smooth, iters, start)
    return values


# ---- the method ---------------------------------------------------------------------------------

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


def fill_cavities(lattice: torch.Tensor, threshold: float) -> tuple[torch.Tensor, int]:
    """The lattice with its cavities filled: nodes below ``threshold`` that no path of such
    nodes joins to the box's boundary (bubbles inside a solid, which no camera sees but whose
    walls are extra surface pieces) get the density of their nearest occupied node. Returns
    (lattice, number of filled nodes)."""
    occupied = lattice.cpu().numpy() > threshold
    cavities = ndimage.binary_fill_holes(occupied) & ~occupied
    if not cavities.any():
        return lattice, 0
    _, nearest = ndimage.distance_transform_edt(~occupied, return_indices=True)
    values = lattice.cpu().numpy().copy()
    idx = tuple(nearest[k][cavities] for k in range(3))
    values[cavities] = values[idx]
    return torch.from_numpy(values).to(lattice), int(cavities.sum())


def clean_mesh(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The extracted mesh made fit for Liu & Jacobson: duplicate vertices merged, the zero-area
    slivers marching cubes leaves removed (merging can make new ones: three rounds)."""
    cleaned = trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)
    for _ in range(3):
        scale = float(np.ptp(cleaned.vertices, 0).max())
        cleaned.update_faces(cleaned.area_faces > 1e-9 * scale ** 2)
        cleaned.remove_unreferenced_vertices()
        cleaned.merge_vertices()
    return cleaned


def drop_floaters(mesh: trimesh.Trimesh, keep: np.ndarray, box) -> trimesh.Trimesh:
    """The faces of ``mesh`` whose centroid lies on a kept node of ``keep`` (nearest)."""
    lo, hi = (torch.as_tensor(c, dtype=torch.float64) for c in box)
    centres = torch.tensor(mesh.triangles_center, dtype=torch.float64)
    ijk = extraction.nearest_node(centres, lo, hi, keep.shape[0]).numpy()
    out = mesh.copy()
    out.update_faces(keep[ijk[:, 0], ijk[:, 1], ijk[:, 2]])
    out.remove_unreferenced_vertices()
    return out


@dataclass
class GuidedResult:
    lattice: torch.Tensor  # (res^3) stage-1 densities at the extraction lattice's nodes
    deformation: GridDeformation
    keep: np.ndarray | None  # (res^3) bool lattice: where density is kept (None: everywhere)
    rest_mesh: trimesh.Trimesh  # the stage-1 surface that was stylized (scene coordinates)
    stylized_mesh: trimesh.Trimesh  # Liu & Jacobson's result on it
    summary: dict


def guided_deformation(sigma_fn, box, threshold: float, cfg: GuidedConfig = GuidedConfig(),
                       progress=None, lattice: torch.Tensor | None = None) -> GuidedResult:
    """Steps 0-3 of the module docstring: the density lattice and the deformation D for the
    field ``sigma_fn`` (``lattice``: its cfg.res^3 density lattice, if already evaluated)."""
    t0 = time.perf_counter()
    if lattice is None:
        lattice = extraction.density_lattice(sigma_fn, box, cfg.res)
    filled = 0
    if cfg.fill_cavities:
        lattice, filled = fill_cavities(lattice, threshold)
    rest = clean_mesh(trimesh.Trimesh(*extraction.marching_cubes(lattice, box, threshold),
                                      process=False))
    keep = None
    if cfg.floaters > 0:
        keep = keep_mask(lattice, threshold, cfg.floaters, cfg.floater_margin)
        rest = drop_floaters(rest, keep, box)
    vertices, faces = np.asarray(rest.vertices, np.float64), np.asarray(rest.faces)
    callback = None if progress is None else (lambda it, *_: progress(it, cfg.max_cubify_iters))
    styl = cubify.cubify(vertices, faces, cfg.lam, max_iters=cfg.max_cubify_iters, callback=callback)
    t1 = time.perf_counter()
    moved = styl.vertices
    areas = cubify.barycentric_areas(moved, faces)
    n = cfg.grid or cfg.res
    values = fit_deformation(moved, vertices - moved, areas, box, n, cfg.smooth, cfg.cg_iters)
    deformation = GridDeformation(box, n, torch.from_numpy(values))
    with torch.no_grad():
        fitted = deformation(torch.from_numpy(moved).float()).double().numpy() + moved
    residual = np.linalg.norm(fitted - vertices, axis=1)
    stylized = trimesh.Trimesh(moved, faces, process=False)
    summary = {"cubify_iterations": styl.iterations, "cubify_seconds": t1 - t0,
               "fit_seconds": time.perf_counter() - t1,
               "cubeness_rest": metrics.mesh_cubeness(rest),
               "cubeness_stylized_mesh": metrics.mesh_cubeness(stylized),
               "fit_residual_mean": float(np.average(residual, weights=areas)),
               "fit_residual_max": float(residual.max()),
               "displacement_mean": float(np.average(np.linalg.norm(vertices - moved, axis=1),
                                                     weights=areas)),
               "cavity_nodes_filled": filled}
    if keep is not None:
        summary["kept_fraction"] = float(keep.mean())
    return GuidedResult(lattice, deformation, keep, rest, stylized, summary)


def guided_field(base: nn.Module, result: GuidedResult, box) -> DeformedField:
    """The stylized field: ``base``'s density resampled on the lattice, moved by B, floaters out;
    colour rgb0(B(x), d)."""
    return DeformedField(LatticeDensityField(base, result.lattice, box), result.deformation, box,
                         result.keep)


def run_guided_stage2(trained, cfg: GuidedConfig = GuidedConfig(), *, threshold: float | None = None,
                      progress=None) -> tuple[DeformedField, dict]:
    """Stylize a ``trainer.TrainedField`` (frozen) by the guided method: (DeformedField, summary)
    with the extracted meshes' cubeness and shape metrics before and after (as
    ``stylize.run_stage2``). ``progress(iteration, max_iterations)`` follows Liu & Jacobson."""
    if threshold is None:
        threshold = cfg.threshold or extraction.default_threshold(trained.box, trained.config.samples)
    # the stage-1 lattice is evaluated once: for the mesh before, and for the method itself
    lattice = extraction.density_lattice(trained.field.sigma, trained.box, cfg.res)
    before = trimesh.Trimesh(*extraction.marching_cubes(lattice, trained.box, threshold), process=False)
    result = guided_deformation(trained.field.sigma, trained.box, threshold, cfg, progress, lattice)
    deformed = guided_field(trained.field, result, trained.box)
    after = extraction.extract_mesh(deformed.sigma, trained.box, threshold, cfg.res)
    summary = {"threshold": threshold, **result.summary,
               "cubeness_before": metrics.mesh_cubeness(before),
               "cubeness_after": after.mesh_cubeness,
               **metrics.shape_report(after.scene_mesh, before)}
    return deformed, summary
