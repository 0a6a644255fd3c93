"""Cubic stylization of a trained radiance field by a learned deformation (ARAP + L1 on normals).

The analog of Liu & Jacobson's energy for a field. The stage-1 field F0 = (sigma0, rgb0) is frozen;
what is learned is a backward map B(x) = x + D(x) (D: a small MLP on a low-frequency positional
encoding, its last layer zero, so D = 0 and B = identity at the start). The stylized field is

    sigma'(x) = sigma0(B(x)),   rgb'(x, d) = rgb0(B(x), d)        (colour carried along)

so density values are only moved, never created or removed: the field cannot vaporize.

Energy, over rest points p (points of the stage-1 field, in its coordinates):

    E = lam * sum_s a_s |R(J_s)^T g0_s / |g0_s| |_1 / sum_s a_s  +  mean_v ||J_v - R(J_v)||_F^2  +  pin |mean_s D(x_s)|^2

- surface samples p_s: uniform by area on the stage-1 level set (the extracted stage-1 mesh), so
  the surface measure a_s is the rest area (Liu & Jacobson's barycentric a_i): equal weights;
- x_s: where p_s goes, the solution of B(x) = p_s (Newton, warm-started from the last step);
- the cubeness acts on the normal turned by the local rotation R(J_s), as Liu & Jacobson's
  |R_i n_i|_1 does, not on the exact normal of sigma' (below): with J itself, an anisotropic
  stretch (J = diag(1, 1, c), c < 1) flattens every normal's z component at an ARAP cost of only
  (1 - c)^2, and the optimum inflates the shape (measured: +12-15% test-view opacity on the bunny);
- the exact normal of sigma' at x_s: by the chain rule grad sigma'(x) = J^T grad sigma0(B(x)), with
  J = dB/dx = I + dD/dx, so n'_s = normalize(J(x_s)^T g0(p_s)) with g0 the stage-1 density gradient
  (central differences at a step of ~1 extraction cell: the autograd gradient of a NeRF is noise at
  its level set), computed once: the frozen NeRF is never evaluated during the optimization;
- J_v at volume samples v (the surface samples, points jittered off the surface, and lattice points
  inside the shape), mapped by B^{-1} like the x_s; R(J) its nearest rotation (polar decomposition,
  SVD with the sign fix). By the envelope theorem d/dJ min_R ||J - R||^2 = 2 (J - R(J)), so R is
  used detached: the gradient is exact and never goes through the SVD;
- the pin term fixes the free translation (Liu & Jacobson pin one vertex).

J is the Jacobian of the map from deformed to rest space; ||J - R(J)|| = 0 exactly when the map is
locally rigid, in either direction. lam is calibrated so that an analytic sphere reaches about the
cubeness that Liu & Jacobson's lambda = 0.2 gives on a mesh sphere (1.50 -> ~1.13), see
``docs/stylization.md``.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from torch import nn

from picawarp.geometry import extraction, metrics
from picawarp.stylize.deformed import Deformation, DeformedField

# ---- Jacobians, rotations, inverse map -----------------------------------------------------------

def jacobian(fn, x: torch.Tensor, h: float) -> torch.Tensor:
    """(N, 3, 3) central-difference Jacobian J[:, i, k] = d fn_i / d x_k of fn: (N, 3) -> (N, 3)
    (differentiable with respect to fn's parameters; error h^2/6 |fn'''|)."""
    n = x.shape[0]
    eye = torch.eye(3, dtype=x.dtype, device=x.device)
    stencil = torch.cat([x[:, None, :] + h * eye, x[:, None, :] - h * eye], 1).reshape(-1, 3)
    y = fn(stencil).reshape(n, 2, 3, 3)  # [n, +/-, k, i]
    return ((y[:, 0] - y[:, 1]) / (2.0 * h)).transpose(1, 2)


def warp_jacobian(deformation: Deformation, x: torch.Tensor, h: float) -> torch.Tensor:
    """J = dB/dx = I + dD/dx at x."""
    return torch.eye(3, dtype=x.dtype, device=x.device) + jacobian(deformation, x, h)


def nearest_rotation(J: torch.Tensor) -> torch.Tensor:
    """argmin over R in SO(3) of ||J - R||_F: U diag(1, 1, det(U V^T)) V^T from J = U S V^T."""
    U, _, Vh = torch.linalg.svd(J)
    det = torch.det(U @ Vh)
    fix = torch.ones_like(U[..., 0, :])
    fix[..., 2] = torch.sign(det) + (det == 0).to(det.dtype)
    return (U * fix[..., None, :]) @ Vh


def polar_rotation(J: torch.Tensor, iters: int = 6) -> torch.Tensor:
    """The rotation factor of J = R S by Newton's iteration R <- (R + R^{-T}) / 2 from R = J:
    differentiable everywhere near rotations (the SVD's gradient is not defined at J = I, where
    the singular values coincide); quadratic convergence, exact for J already orthogonal."""
    R = J
    for _ in range(iters):
        R = 0.5 * (R + torch.linalg.inv(R).transpose(-2, -1))
    return R


def arap_energy(J: torch.Tensor) -> torch.Tensor:
    """mean ||J - R(J)||_F^2; R detached (exact gradient 2 (J - R) by the envelope theorem)."""
    R = nearest_rotation(J.detach())
    return ((J - R) ** 2).sum((-2, -1)).mean()


@torch.no_grad()
def inverse_warp(deformation: Deformation, p: torch.Tensor, x0: torch.Tensor | None = None,
                 iters: int = 2, h: float = 1e-2) -> torch.Tensor:
    """x with x + D(x) = p by Newton steps x <- x - J(x)^{-1} (x + D(x) - p), from x0 (default p)."""
    x = p.clone() if x0 is None else x0.clone()
    for _ in range(iters):
        r = x + deformation(x) - p
        J = warp_jacobian(deformation, x, h)
        x = x - torch.linalg.solve(J, r[..., None])[..., 0]
    return x


# ---- the stylization ------------------------------------------------------------------------------

@dataclass
class StylizeConfig:
    lam: float = 1.0  # weight of the surface cubeness term (the ARAP term has weight 1)
    iters: int = 400  # Adam steps
    lr: float = 3e-3
    surface_points: int = 4096  # rest surface samples per step (drawn from a fixed pool)
    volume_points: int = 4096  # ARAP samples per step
    pool: int = 40000  # size of each fixed pool of rest points
    jitter: float = 0.05  # off-surface ARAP samples: p_s + N(0, jitter^2) (scene units)
    pin: float = 10.0  # weight of |mean D|^2
    fd_step: float = 1e-2  # h of the Jacobian of D
    normal_step: float = 0.02  # h of the rest normals g0 (scene units; see smoothed_gradients)
    res: int = 128  # lattice of the stage-1 extraction (the rest surface)
    threshold: float | None = None  # level of the rest surface; None: geometry's default
    freqs: int = 3  # D's encoding frequencies
    width: int = 64
    depth: int = 3
    seed: int = 0

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class RestSamples:
    """Points of the stage-1 field the energy is summed over (scene coordinates)."""

    surface: torch.Tensor  # (S, 3) uniform by area on the stage-1 level set
    gradient: torch.Tensor  # (S, 3) grad sigma0 at those points (unit length)
    volume: torch.Tensor  # (V, 3) surface, near-surface, interior and box points for ARAP


@torch.no_grad()
def smoothed_gradients(sigma_fn, p: torch.Tensor, h: float, chunk: int = 8192) -> torch.Tensor:
    """(N, 3) central differences g_k = (sigma(p + h e_k) - sigma(p - h e_k)) / 2h: the gradient of
    the field seen at the scale h. The autograd gradient of a NeRF at its level set is dominated by
    positional-encoding wiggles (mean |n|_1 = 1.50 on the built-in scene, as isotropic as a sphere)
    while the extracted mesh, and fd at h = 0.02, give 1.43-1.44."""
    eye = torch.eye(3, dtype=p.dtype, device=p.device)
    out = torch.empty_like(p)
    for a in range(0, p.shape[0], chunk):
        q = p[a:a + chunk]
        out[a:a + chunk] = torch.stack([(sigma_fn(q + h * eye[k]) - sigma_fn(q - h * eye[k])) / (2 * h)
                                        for k in range(3)], -1)
    return out


def rest_samples(base_sigma, box, threshold: float, cfg: StylizeConfig) -> RestSamples:
    """Sample the stage-1 geometry once: surface points on its extracted mesh, their density
    gradients, and ARAP points (jittered surface points, interior lattice nodes, and uniform
    points of the box: without them D folds freely in empty space, copying floaters)."""
    ext = extraction.extract_mesh(base_sigma, box, threshold, cfg.res)
    surface = torch.as_tensor(metrics.surface_samples(ext.scene_mesh, cfg.pool, seed=cfg.seed),
                              dtype=torch.float32)
    g = smoothed_gradients(base_sigma, surface, cfg.normal_step)
    norm = g.norm(dim=1, keepdim=True)
    keep = norm[:, 0] > 1e-6
    surface, g = surface[keep], (g / norm.clamp_min(1e-12))[keep]
    gen = torch.Generator().manual_seed(cfg.seed)
    near = surface + cfg.jitter * torch.randn(surface.shape, generator=gen)
    lattice = extraction.density_lattice(base_sigma, box, 48)
    inside = extraction.lattice_points(box, 48, 0, 48 ** 3)[lattice.reshape(-1) > threshold]
    lo, hi = (torch.tensor(c, dtype=torch.float32) for c in box)
    uniform = lo + (hi - lo) * torch.rand((cfg.pool // 4, 3), generator=gen)
    volume = torch.cat([surface, near, inside, uniform])
    return RestSamples(surface, g, volume)


def surface_cubeness(J: torch.Tensor, g0: torch.Tensor) -> torch.Tensor:
    """(S,) |n'|_1 of the rotated normals n' = normalize(R(J)^T g0), Liu & Jacobson's R_i n_i (not
    the deformed field's exact normal normalize(J^T g0), which an anisotropic stretch also makes
    axis-aligned: with it the shape inflated, docs/stylization.md)."""
    n = torch.einsum("nik,ni->nk", polar_rotation(J), g0)
    return n.abs().sum(-1) / n.norm(dim=-1).clamp_min(1e-12)


@dataclass
class StylizeResult:
    field: DeformedField
    history: list = field(default_factory=list)  # [step, E, cubeness term, ARAP term]
    seconds: float = 0.0


def stylize(base: nn.Module, box, cfg: StylizeConfig = StylizeConfig(), *, threshold: float,
            samples: RestSamples | None = None, callback=None) -> StylizeResult:
    """Learn D for a frozen field ``base`` (with ``.sigma``) by Adam on E (module docstring).

    ``callback(step, deformed_field)`` runs every 50 steps and at the end (for trajectories).
    """
    t0 = time.perf_counter()
    torch.manual_seed(cfg.seed)
    scale = float(np.abs(np.asarray(box, dtype=np.float64)).max())
    deformation = Deformation(cfg.freqs, cfg.width, cfg.depth, scale)
    deformed = DeformedField(base, deformation, box)
    rest = samples or rest_samples(base.sigma, box, threshold, cfg)
    x_surface, x_volume = rest.surface.clone(), rest.volume.clone()  # B^{-1}(p), warm starts
    opt = torch.optim.Adam(deformation.parameters(), lr=cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed + 1)
    result = StylizeResult(deformed)
    for step in range(cfg.iters):
        if callback is not None and step % 50 == 0:
            callback(step, deformed)
        lr = cfg.lr * (0.1 ** (step / max(1, cfg.iters)))
        for group in opt.param_groups:
            group["lr"] = lr
        si = torch.randint(0, rest.surface.shape[0], (cfg.surface_points,), generator=gen)
        vi = torch.randint(0, rest.volume.shape[0], (cfg.volume_points,), generator=gen)
        x_surface[si] = inverse_warp(deformation, rest.surface[si], x_surface[si])
        x_volume[vi] = inverse_warp(deformation, rest.volume[vi], x_volume[vi])
        Js = warp_jacobian(deformation, x_surface[si], cfg.fd_step)
        Jv = warp_jacobian(deformation, x_volume[vi], cfg.fd_step)
        cube = surface_cubeness(Js, rest.gradient[si]).mean()
        arap = arap_energy(torch.cat([Js, Jv]))
        pin = deformation(x_surface[si]).mean(0).pow(2).sum()
        energy = cfg.lam * cube + arap + cfg.pin * pin
        opt.zero_grad(set_to_none=True)
        energy.backward()
        opt.step()
        if step % 25 == 0 or step == cfg.iters - 1:
            result.history.append([step, float(energy.detach()), float(cube.detach()), float(arap.detach())])
    if callback is not None:
        callback(cfg.iters, deformed)
    result.seconds = time.perf_counter() - t0
    return result


# ---- checkpoints ----------------------------------------------------------------------------------


# ---- stage 2 entry points ---------------------------------------------------------------------------

def run_stage2(trained, cfg: StylizeConfig = StylizeConfig(), *, threshold: float | None = None,
               callback=None) -> tuple[DeformedField, dict]:
    """Stylize a ``trainer.TrainedField`` (its field stays frozen): (DeformedField, summary) with
    the summary's cubeness and shape metrics of the extracted mesh before and after (scene
    coordinates, level set at ``threshold``, default geometry's ln 2 / delta)."""
    if threshold is None:
        threshold = extraction.default_threshold(trained.box, trained.config.samples)
    result = stylize(trained.field, trained.box, cfg, threshold=threshold, callback=callback)
    before = extraction.extract_mesh(trained.field.sigma, trained.box, threshold, cfg.res)
    after = extraction.extract_mesh(result.field.sigma, trained.box, threshold, cfg.res)
    summary = {"threshold": threshold, "seconds": result.seconds, "history": result.history,
               "cubeness_before": before.mesh_cubeness, "cubeness_after": after.mesh_cubeness,
               **metrics.shape_report(after.scene_mesh, before.scene_mesh)}
    return result.field, summary

