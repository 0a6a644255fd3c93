"""Stage 2 by Liu & Jacobson on the extracted stage-1 surface: the stylized field is built from
the stylized surface itself, its colour carried from the stage-1 field.

The stage-1 field F0 = (sigma0, rgb0) stays frozen:

1. its density on the res^3 extraction lattice, smoothed by a Gaussian of one lattice step
   (half a pixel's footprint at 64 px: below it no view constrains the surface, and a hash
   grid's density is bumpy there); the cavities inside solids (nodes below tau enclosed by
   occupied ones once cracks are sealed: bubbles no camera sees) filled, as
   ``geometry.extraction`` does; S the level set sigma0 = tau, cleaned, with the floaters
   (pieces of {sigma0 > tau} under 1% of it) left out: Liu & Jacobson stylize a clean mesh,
   not a NeRF's haze;
2. S denoised by bilateral normal filtering (``geometry.denoise``): the NeRF's bumps at the
   lattice scale go, its edges and corners stay (without it, L&J spend their per-vertex
   rotations on the bumps);
3. S -> S' by Liu & Jacobson (``stylize.cubify``) at lambda (a number, or per region of the
   scene box), about the cube axes given by a rotation, with pinned regions kept in place;
   on the stage-1 field's device (on a GPU the whole iteration stays there);
4. d(x), the signed distance to S', and D(x) = c0(x) - c(x), c(x) the point of S' nearest x and
   c0(x) where that point was on S, both on the res^3 lattice (one Warp pass,
   ``warp_ops.meshes``);
5. sigma'(x) = sigma_in sigmoid(logit(tau / sigma_in) - d(x) / w) (``deformed.SurfaceProfile``:
   tau on S' exactly, w at most half a lattice step and sigma_in >= 4 / w: as sharp as the
   lattice holding d allows, whatever the stage-1 field's softness; ``surface_profile``), and
   rgb'(x, v) = rgb0(x + D(x), v) (``deformed.StylizedField``).

The stylized field's level set is S' itself, up to the lattice's trilinear interpolation of
the distance (exact on flat faces): it can neither vaporize nor crumple, and it is exactly as
cubic as the mesh stylization.

Everything but steps 3-4 is the same at every lambda: :func:`prepare_surface` makes it once
(:class:`PreparedSurface`: S, S denoised, its pins, Liu & Jacobson's system with its
factorization, the density profile) for :func:`guided_stylization` at several lambdas (the
report's lambda strip, the viewer's Apply lambda).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import numpy as np
import scipy.ndimage as ndimage
import torch
import trimesh

from picawarp.geometry import denoise, extraction, metrics
from picawarp.stylize import cubify
from picawarp.stylize.deformed import GridDeformation, StylizedField, SurfaceProfile
from picawarp.warp_ops import bridge
from picawarp.warp_ops.meshes import closest_point_lattices


@dataclass
class GuidedConfig:
    lam: float = cubify.DEFAULT_LAMBDA  # Liu & Jacobson's lambda (on the unit box)
    regions: list = field(default_factory=list)  # [lo_x, lo_y, lo_z, hi_x, hi_y, hi_z, lambda]:
    #                                              lambda of the vertices in that box (later wins)
    pins: list = field(default_factory=list)  # [lo_x, lo_y, lo_z, hi_x, hi_y, hi_z]: the surface in
    #                                           these boxes does not move
    rotation: list | None = None  # [rx, ry, rz] degrees: the cube's axes (cubify.rotation_from_degrees)
    res: int = 128  # lattice of the extraction and of the stylized field's d and D
    max_cubify_iters: int = cubify.DEFAULT_MAX_ITERS
    denoise_iters: int = denoise.DEFAULT_NORMAL_ITERS  # bilateral normal filtering (0: none)
    denoise_sigma: float = denoise.DEFAULT_SIGMA_NORMAL
    band: float = 8.0  # lattice steps around S' where d and D are exact (beyond: clamped)
    threshold: float | None = None  # level of the surface; None: geometry's default
    floaters: float = 0.01  # pieces of {sigma0 > tau} holding less than this share are left out
    floater_margin: int = 2  # lattice nodes left out around a floater
    fill_cavities: bool = True  # fill the bubbles inside solids (unseen, but extra surfaces)
    smooth: float = 1.0  # lattice steps: the Gaussian the density is smoothed by before S is made

    def to_dict(self) -> dict:
        return asdict(self)


# ---- the rest surface ----------------------------------------------------------------------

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


def smoothed(lattice: torch.Tensor, steps: float) -> torch.Tensor:
    """The lattice convolved with a Gaussian of ``steps`` lattice steps (beyond the box, its
    border nodes' values repeated)."""
    values = ndimage.gaussian_filter(lattice.cpu().numpy().astype(np.float32), float(steps),
                                     mode="nearest")
    return torch.from_numpy(values).to(lattice)


def rest_surface(lattice: torch.Tensor, box, threshold: float, cfg: GuidedConfig, viewpoints=None):
    """Step 1: (the level set mesh, cleaned and without floaters; nodes of filled cavities).
    ``viewpoints`` (N, 3): camera positions; a cavity holding one is not filled."""
    filled = 0
    if cfg.smooth > 0:
        lattice = smoothed(lattice, cfg.smooth)
    if cfg.fill_cavities:
        lattice, filled = extraction.fill_cavities(lattice, threshold, viewpoints, box)
    rest = clean_mesh(trimesh.Trimesh(*extraction.marching_cubes(lattice, box, threshold),
                                      process=False))
    if cfg.floaters > 0:
        keep = extraction.keep_mask(lattice, threshold, cfg.floaters, cfg.floater_margin)
        rest = extraction.drop_floaters(rest, keep, box)
    return rest, filled


SHARPEST_WIDTH, SOFTEST_WIDTH = 0.25, 0.5  # the profile's width w, in lattice steps
OPAQUE_DEPTH = 4.0  # sigma_in w: optical depth per width inside the surface


def lattice_gradient_at(values: np.ndarray, h: np.ndarray, ijk: np.ndarray) -> np.ndarray:
    """(K, 3) np.gradient(values, *h) at the nodes ijk (K, 3), computed there alone: central
    differences inside, one-sided ones on the lattice's faces."""
    n = np.array(values.shape)
    grads = np.empty((len(ijk), 3))
    for axis in range(3):
        up, down = ijk.copy(), ijk.copy()
        up[:, axis] = np.minimum(ijk[:, axis] + 1, n[axis] - 1)
        down[:, axis] = np.maximum(ijk[:, axis] - 1, 0)
        span = (up[:, axis] - down[:, axis]) * h[axis]
        grads[:, axis] = (values[tuple(up.T)] - values[tuple(down.T)]) / span
    return grads


def surface_profile(lattice: torch.Tensor, box, threshold: float, vertices: np.ndarray) -> SurfaceProfile:
    """The density across the stylized surface, as sharp as the lattice that holds d allows:

    w: the width that gives the profile the stage-1 field's median |grad sigma| at the
    surface's vertices (central differences on the lattice), sigma_in sigmoid'(c) / w =
    tau (1 - tau / sigma_in) / w, within a quarter and half a lattice step h. A NeRF trained
    on small images is softer than that (w of one to two steps at 64 px), and a profile as
    soft renders a fringe around every silhouette: a ray passing a surface of radius R at
    distance d0 collects tau sqrt(2 pi R w) exp(-d0 / w) of optical depth, which stays
    visible over several w (docs/stylization.md, sharpness).
    sigma_in: the median density of the lattice's nodes above tau, and at least 4 / w, so
    that a ray is opaque within two widths of crossing the surface (optical depth >= 4 x
    0.8) rather than semi-transparent where it cuts a thin chord near a silhouette."""
    values = lattice.cpu().numpy().astype(np.float64)
    lo, hi = extraction.box_arrays(box)
    h = (hi - lo) / (values.shape[0] - 1)
    above = values[values > threshold]
    sigma_in = max(float(np.median(above)) if len(above) else 2.0 * threshold, 1.5 * threshold)
    ijk = extraction.nearest_node(torch.from_numpy(vertices), torch.from_numpy(lo), torch.from_numpy(hi),
                                  values.shape[0]).numpy()
    grads = lattice_gradient_at(values, h, ijk)
    slope = float(np.median(np.linalg.norm(grads, axis=1)))
    step = float(h.max())
    width = float(np.clip(threshold * (1.0 - threshold / sigma_in) / max(slope, 1e-12),
                          SHARPEST_WIDTH * step, SOFTEST_WIDTH * step))
    return SurfaceProfile(max(sigma_in, OPAQUE_DEPTH / width), float(threshold), width)


# ---- the controls --------------------------------------------------------------------------

def _in_box(points: np.ndarray, box) -> np.ndarray:
    lo, hi = np.asarray(box[:3], dtype=np.float64), np.asarray(box[3:6], dtype=np.float64)
    return np.all((points >= lo) & (points <= hi), axis=1)


def vertex_lambdas(vertices: np.ndarray, cfg: GuidedConfig) -> np.ndarray:
    """(V,) lambda per vertex: cfg.lam, then each region's lambda inside its box (in order)."""
    lam = np.full(len(vertices), float(cfg.lam))
    for region in cfg.regions:
        lam[_in_box(vertices, region)] = float(region[6])
    return lam


def pinned_vertices(vertices: np.ndarray, cfg: GuidedConfig) -> np.ndarray:
    """Indices of the vertices inside any of cfg.pins' boxes."""
    pinned = np.zeros(len(vertices), dtype=bool)
    for box in cfg.pins:
        pinned |= _in_box(vertices, box)
    return np.nonzero(pinned)[0]


# ---- the method ----------------------------------------------------------------------------

@dataclass
class GuidedResult:
    field: StylizedField
    rest_mesh: trimesh.Trimesh  # the stage-1 surface that was stylized, denoised (scene coordinates)
    stylized_mesh: trimesh.Trimesh  # Liu & Jacobson's result on it
    summary: dict


LAMBDA_SETTINGS = ("lam", "regions", "max_cubify_iters", "band")  # what a PreparedSurface is made without


@dataclass
class PreparedSurface:
    """The part of a guided stylization that lambda does not change, for one stage-1 lattice
    and threshold: S (step 1), S denoised (step 2), its pinned vertices, Liu & Jacobson's
    ``cubify.CubifySystem`` on it (step 3 but lambda) and the density profile (step 5)."""

    rest: trimesh.Trimesh
    denoised: trimesh.Trimesh
    filled: int  # cavity nodes filled
    pinned: np.ndarray
    system: cubify.CubifySystem
    profile: SurfaceProfile | None  # None: made from no lattice (:func:`stylize_surface`)
    threshold: float
    settings: dict  # the GuidedConfig it was made with, but LAMBDA_SETTINGS
    seconds: dict = field(default_factory=dict)  # surface, denoise, system, profile

    def fits(self, cfg: GuidedConfig, threshold: float) -> bool:
        """Whether a stylization with ``cfg`` at ``threshold`` can start from this surface."""
        return float(threshold) == self.threshold and _lambda_free(cfg) == self.settings


def _lambda_free(cfg: GuidedConfig) -> dict:
    return {k: v for k, v in cfg.to_dict().items() if k not in LAMBDA_SETTINGS}


def denoised_surface(rest: trimesh.Trimesh, cfg: GuidedConfig, device="cpu") -> trimesh.Trimesh:
    """Step 2: S denoised by bilateral normal filtering (S itself where cfg.denoise_iters is 0),
    on a CUDA ``device`` in torch."""
    vertices, faces = np.asarray(rest.vertices, np.float64), np.asarray(rest.faces)
    if cfg.denoise_iters > 0:
        cuda = torch.device(device).type == "cuda"
        run = denoise.torch_bilateral_normal_filter if cuda else denoise.bilateral_normal_filter
        vertices = run(vertices, faces, sigma_normal=cfg.denoise_sigma, normal_iters=cfg.denoise_iters,
                       vertex_iters=cfg.denoise_iters, **({"device": device} if cuda else {}))
    return trimesh.Trimesh(vertices, faces, process=False)


def prepare_mesh(rest: trimesh.Trimesh, cfg: GuidedConfig, threshold: float = 0.0, filled: int = 0,
                 profile: SurfaceProfile | None = None, seconds=None, device="cpu") -> PreparedSurface:
    """The PreparedSurface of a rest mesh S: step 2 (on the torch ``device``) and Liu &
    Jacobson's system on it (:func:`prepare_surface` makes S from a lattice first)."""
    seconds = dict(seconds or {})
    t0 = time.perf_counter()
    denoised = denoised_surface(rest, cfg, device)
    t1 = time.perf_counter()
    vertices, faces = np.asarray(denoised.vertices), np.asarray(denoised.faces)
    pinned = pinned_vertices(vertices, cfg)
    axes = None if cfg.rotation is None else cubify.rotation_from_degrees(*cfg.rotation)
    system = cubify.CubifySystem(vertices, faces, pinned=pinned, axes_rotation=axes)
    seconds.update(denoise=t1 - t0, system=time.perf_counter() - t1)
    return PreparedSurface(rest, denoised, filled, pinned, system, profile, float(threshold),
                           _lambda_free(cfg), seconds)


def prepare_surface(lattice: torch.Tensor, box, threshold: float, cfg: GuidedConfig,
                    viewpoints=None) -> PreparedSurface:
    """Steps 1-2, Liu & Jacobson's system and the density profile from the stage-1 lattice:
    everything of a guided stylization with ``cfg`` but what depends on lambda."""
    t0 = time.perf_counter()
    rest, filled = rest_surface(lattice, box, threshold, cfg, viewpoints)
    t1 = time.perf_counter()
    profile = surface_profile(lattice, box, threshold, np.asarray(rest.vertices))
    t2 = time.perf_counter()
    return prepare_mesh(rest, cfg, threshold, filled, profile, {"surface": t1 - t0, "profile": t2 - t1},
                            lattice.device)


def cubify_prepared(prepared: PreparedSurface, cfg: GuidedConfig, progress=None,
                    device="cpu") -> tuple[trimesh.Trimesh, dict]:
    """Step 3: S' = Liu & Jacobson's stylization of the prepared S at cfg's lambda, on ``device``
    (a Warp device name), and a summary."""
    t0 = time.perf_counter()
    vertices, faces = np.asarray(prepared.denoised.vertices), np.asarray(prepared.denoised.faces)
    callback = None if progress is None else (lambda it, *_: progress(it, cfg.max_cubify_iters))
    # keep_centroid: the stylized surface stays where the field's was (with no pins, Liu &
    # Jacobson's one pinned vertex would put it wherever the first face happens to be)
    system = prepared.system
    styl = cubify.cubify(vertices, faces, vertex_lambdas(vertices, cfg), max_iters=cfg.max_cubify_iters,
                         pinned=prepared.pinned, axes_rotation=system.axes,
                         keep_centroid=True, callback=callback, device=device, system=system)
    summary = {"denoise_seconds": prepared.seconds.get("denoise", 0.0),
               "cubify_seconds": time.perf_counter() - t0, "cubify_iterations": styl.iterations,
               "pinned_vertices": int(len(prepared.pinned))}
    return trimesh.Trimesh(styl.vertices, faces, process=False), summary


def stylize_surface(rest: trimesh.Trimesh, cfg: GuidedConfig, progress=None,
                    device="cpu") -> tuple[trimesh.Trimesh, dict]:
    """Steps 2-3 on a mesh: (S denoised, S' = Liu & Jacobson's stylization of it) and a
    summary, on ``device`` (a Warp device name)."""
    prepared = prepare_mesh(rest, cfg)
    stylized, summary = cubify_prepared(prepared, cfg, progress, device)
    return prepared.denoised, stylized, summary


def guided_stylization(base, box, threshold: float, cfg: GuidedConfig = GuidedConfig(),
                       progress=None, lattice: torch.Tensor | None = None,
                       viewpoints=None, prepared: PreparedSurface | None = None) -> GuidedResult:
    """Steps 1-5 of the module docstring for the field ``base`` (``.sigma(x)``, ``base(x, d)``)
    over ``box``; ``lattice``: its cfg.res^3 density lattice, if already evaluated;
    ``viewpoints`` (N, 3): the cameras' positions (a cavity holding one is not filled);
    ``prepared``: :func:`prepare_surface` of that lattice with cfg's settings but lambda (made
    here if None), to stylize one surface at several lambdas."""
    t0 = time.perf_counter()
    device = lattice.device if lattice is not None else bridge.device_of(base.sigma)
    if prepared is None:
        if lattice is None:
            lattice = extraction.density_lattice(base.sigma, box, cfg.res)
        prepared = prepare_surface(lattice, box, threshold, cfg, viewpoints)
    elif not prepared.fits(cfg, threshold):
        raise ValueError("the prepared surface was made with other settings or another threshold")
    rest, denoised, filled, profile = prepared.rest, prepared.denoised, prepared.filled, prepared.profile
    t_cubify = time.perf_counter()
    stylized, summary = cubify_prepared(prepared, cfg, progress, bridge.warp_device(device))
    t1 = time.perf_counter()
    lo, hi = extraction.box_arrays(box)
    band = cfg.band * float(np.max(hi - lo)) / (cfg.res - 1)
    distance, displacement = closest_point_lattices(stylized.vertices, stylized.faces, box, cfg.res,
                                                    band, rest_vertices=denoised.vertices, winding=True,
                                                    device=device)
    deformation = GridDeformation(box, cfg.res, displacement)
    # (its box and lattice buffers are made where the lattices are: on the stage-1 field's device)
    styled = StylizedField(base, deformation, distance, box, profile).to(device).eval()
    moved = np.linalg.norm(np.asarray(stylized.vertices) - np.asarray(denoised.vertices), axis=1)
    areas = cubify.barycentric_areas(np.asarray(denoised.vertices), np.asarray(denoised.faces))
    summary.update({
        "threshold": float(threshold), "lambda": float(cfg.lam), "seconds": time.perf_counter() - t0,
        "prepare_seconds": t_cubify - t0, "surface_seconds": prepared.seconds.get("surface", 0.0),
        "system_seconds": prepared.seconds.get("system", 0.0),
        "field_seconds": time.perf_counter() - t1, "cavity_nodes_filled": filled,
        "mesh_vertices": int(len(denoised.vertices)),
        "profile_sigma_inside": profile.sigma_inside, "profile_width": profile.width,
        "cubeness_rest": metrics.mesh_cubeness(rest), "cubeness_denoised": metrics.mesh_cubeness(denoised),
        "cubeness_stylized_mesh": metrics.mesh_cubeness(stylized),
        "displacement_mean": float(np.average(moved, weights=areas))})
    return GuidedResult(styled, denoised, stylized, summary)


def run_guided_stage2(trained, cfg: GuidedConfig = GuidedConfig(), *, threshold: float | None = None,
                      progress=None, viewpoints=None) -> tuple[StylizedField, dict]:
    """Stylize a ``train.checkpoint.TrainedField`` (frozen) by the guided method:
    (StylizedField, summary) with the extracted meshes' cubeness and shape metrics before and
    after (both with their cavities filled, as ``extraction.extract_mesh`` makes them).
    ``progress(iteration, max_iterations)`` follows Liu & Jacobson; ``viewpoints``: the
    cameras' positions (scene coordinates)."""
    if threshold is None:
        threshold = cfg.threshold or extraction.default_threshold(trained.box, trained.config.samples)
    # the stage-1 lattice is evaluated once: for the mesh before, and for the method itself
    t0 = time.perf_counter()
    lattice = extraction.density_lattice(trained.field.sigma, trained.box, cfg.res)
    t1 = time.perf_counter()
    solid, _ = extraction.fill_cavities(lattice, threshold, viewpoints, trained.box)
    before = trimesh.Trimesh(*extraction.marching_cubes(solid, trained.box, threshold), process=False)
    del solid
    t2 = time.perf_counter()
    result = guided_stylization(trained.field, trained.box, threshold, cfg, progress, lattice, viewpoints)
    t3 = time.perf_counter()
    after = extraction.extract_mesh(result.field.sigma, trained.box, threshold, cfg.res,
                                    viewpoints=viewpoints)
    t4 = time.perf_counter()
    summary = {**result.summary, "cubeness_before": metrics.mesh_cubeness(before),
               "cubeness_after": after.mesh_cubeness,
               **metrics.shape_report(after.scene_mesh, before)}
    summary.update({"lattice_seconds": t1 - t0, "before_seconds": t2 - t1, "after_seconds": t4 - t3,
                    "metrics_seconds": time.perf_counter() - t4,
                    "stage2_seconds": time.perf_counter() - t0})
    return result.field, summary
