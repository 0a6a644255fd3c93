"""The PicaNeRF grid pass: jitter, fd and autograd density gradients, the cubeness kernel, chunking.

References are written from the formulas in float64 torch, independent of the kernels.
"""

import argparse
import math

import pytest
import torch

from picawarp.checks import UserError
from picawarp.nerf.field import FieldConfig, RadianceField
from picawarp.stylize import pica
from picawarp.train import config


class Gaussians:
    """sigma(x) = sum_k a_k exp(-|x - c_k|^2 / (2 s_k^2)), with its analytic gradient."""

    def __init__(self, centers, scales, amps):
        self.centers, self.scales, self.amps = centers, scales, amps

    def parameters(self):
        return [self.centers, self.scales, self.amps]

    def _bumps(self, x):
        d = x[:, None, :] - self.centers[None]  # (N, K, 3)
        return d, self.amps * torch.exp(-(d * d).sum(-1) / (2 * self.scales**2))  # (N, K)

    def sigma(self, x):
        return self._bumps(x)[1].sum(-1)

    def grad(self, x):
        d, e = self._bumps(x)
        return (-(e / self.scales**2)[..., None] * d).sum(1)


def random_gaussians(gen, k=3, requires_grad=False):
    c = torch.rand(k, 3, generator=gen, dtype=torch.float64) * 1.2 - 0.6
    s = torch.rand(k, generator=gen, dtype=torch.float64) * 0.3 + 0.3
    a = torch.rand(k, generator=gen, dtype=torch.float64) * 4 + 1
    return Gaussians(*(t.requires_grad_(requires_grad) for t in (c, s, a)))


def cubeness_reference(g, s, volume):
    """v |g|_1 / |g| where |g| > s, else 0; NaN-free in autograd too (double where)."""
    active = torch.linalg.vector_norm(g.detach(), dim=1) > s
    safe = torch.where(active[:, None], g, torch.ones_like(g))
    l = volume * safe.abs().sum(1) / torch.linalg.vector_norm(safe, dim=1)
    return torch.where(active, l, torch.zeros_like(l))


def small_field(dtype, seed=0):
    torch.manual_seed(seed)
    return RadianceField(FieldConfig(width=32, depth=4, pos_freqs=4, density_activation="softplus")).to(dtype)


@pytest.fixture(autouse=True)
def one_thread():
    """Tiny batches: a second torch thread only spins against the other processes of a busy box."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def cell_index(p, cfg):
    return torch.floor((p.double() + cfg.width / 2) / cfg.cell_size).long()


# ---- jitter --------------------------------------------------------------------------------

def test_one_sample_inside_each_cell_independent_of_chunking():
    cfg = pica.CubenessConfig(grid=7, width=2.5, seed=11)
    p = pica.cell_samples(cfg, 0, cfg.cells, step=3, dtype=torch.float64)
    c = torch.arange(cfg.cells)
    ijk = torch.stack([c // 49, (c // 7) % 7, c % 7], 1)
    assert torch.equal(cell_index(p, cfg), ijk)  # cell c's sample lies in cell c: one per cell
    lo = -cfg.width / 2 + ijk * cfg.cell_size
    assert torch.all(p > lo) and torch.all(p < lo + cfg.cell_size)
    parts = [pica.cell_samples(cfg, s, min(40, cfg.cells - s), step=3, dtype=torch.float64)
             for s in range(0, cfg.cells, 40)]
    assert torch.equal(torch.cat(parts), p)
    # float32 samples are the same draws, rounded
    p32 = pica.cell_samples(cfg, 0, cfg.cells, step=3, dtype=torch.float32)
    torch.testing.assert_close(p32.double(), p, atol=1e-6, rtol=0)


def test_jitter_is_reproducible_uniform_and_changes_with_seed_and_step():
    cfg = pica.CubenessConfig(grid=10, width=2.0, seed=5)
    p = pica.cell_samples(cfg, 0, cfg.cells, step=1, dtype=torch.float64)
    assert torch.equal(p, pica.cell_samples(cfg, 0, cfg.cells, step=1, dtype=torch.float64))
    other_seed = pica.CubenessConfig(grid=10, width=2.0, seed=6)
    for q in (pica.cell_samples(other_seed, 0, cfg.cells, step=1, dtype=torch.float64),
              pica.cell_samples(cfg, 0, cfg.cells, step=2, dtype=torch.float64)):
        assert torch.equal(cell_index(q, cfg), cell_index(p, cfg))
        assert (q != p).float().mean() > 0.99
    u = ((p + cfg.width / 2) / cfg.cell_size).frac()  # position inside the cell, U[0, 1)^3
    assert abs(float(u.mean()) - 0.5) < 0.02 and abs(float(u.var()) - 1 / 12) < 0.01
    assert abs(float(torch.corrcoef(u.T)[0, 1])) < 0.1  # the three axes are not correlated


def test_stencil_layout():
    p = torch.tensor([[0.1, -0.2, 0.3], [1.0, 2.0, 3.0]], dtype=torch.float64)
    q = pica.stencil_points(p, 0.25).reshape(2, 3, 2, 3)  # cell, axis, +/-, coordinate
    eye = torch.eye(3, dtype=torch.float64)
    torch.testing.assert_close(q[:, :, 0], p[:, None] + 0.25 * eye, rtol=0, atol=1e-15)
    torch.testing.assert_close(q[:, :, 1], p[:, None] - 0.25 * eye, rtol=0, atol=1e-15)


# ---- density gradients ---------------------------------------------------------------------

def test_autograd_and_fd_gradients_match_the_analytic_gradient(rng):
    field = random_gaussians(rng)
    p = torch.rand(300, 3, generator=rng, dtype=torch.float64) * 2 - 1
    exact = field.grad(p)
    g = pica.density_gradients(field, p, pica.CubenessConfig(mode="autograd"))
    torch.testing.assert_close(g, exact, rtol=1e-12, atol=1e-12)
    cfg = pica.CubenessConfig(mode="fd", fd_step=1e-4)  # truncation h^2/6 |sigma_xxx| ~ 3e-7
    torch.testing.assert_close(pica.density_gradients(field, p, cfg), exact, rtol=0, atol=1e-6)
    cfg = pica.CubenessConfig(mode="fd", fd_step=3e-3)  # float32: truncation ~ 3e-4, rounding ~ 1e-7 sigma / h
    g32 = pica.density_gradients(Gaussians(*(t.float() for t in field.parameters())), p.float(), cfg)
    torch.testing.assert_close(g32.double(), exact, rtol=0, atol=2e-3)


def test_fd_error_falls_like_h_squared(rng):
    field = random_gaussians(rng)
    p = torch.rand(300, 3, generator=rng, dtype=torch.float64) * 2 - 1
    exact = field.grad(p)

    def error(h):
        g = pica.density_gradients(field, p, pica.CubenessConfig(mode="fd", fd_step=h))
        return float((g - exact).norm())

    errors = [error(h) for h in (0.08, 0.04, 0.02)]
    ratios = [errors[0] / errors[1], errors[1] / errors[2]]
    print("fd errors", errors, "ratios", ratios)
    assert all(3.6 < r < 4.4 for r in ratios)


def test_default_fd_step_is_half_a_cell():
    cfg = pica.CubenessConfig(grid=32, width=3.0)
    assert cfg.step_h == pytest.approx(0.5 * 3.0 / 32)
    assert pica.CubenessConfig(grid=32, width=3.0, fd_step=0.01).step_h == 0.01


# ---- the threshold/normalize/L1 kernel -----------------------------------------------------

def away_from(g, s):
    """Random rows pushed off |g| = s by 1e-4 relative, so float32 rounding can't flip them."""
    near = (torch.linalg.vector_norm(g, dim=1) / s - 1).abs() < 1e-4
    return torch.where(near[:, None], 1.01 * g, g)


def special_gradients(s):
    """Rows at the threshold exactly (|g| = s is representable), zeros, tiny and huge ones."""
    a, b = 0.6 * s, 0.8 * s  # |(a, b, 0)| = s exactly for s = 5 * 2^k
    rows = [(s, 0, 0), (0, -s, 0), (0, 0, s), (a, b, 0), (-b, 0, a), (0, a, -b),
            (0, 0, 0), (0, 0, 0), (1e-30, 0, 0), (0, -1e-30, 1e-30), (1e30, -2e30, 3e30),
            (s * 1.001, 0, 0), (a, b, 1e-3 * s), (s, s, s)]
    return torch.tensor(rows, dtype=torch.float64)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_cubeness_kernel_matches_reference_incl_zero_and_threshold_rows(rng, dtype):
    s, volume = 0.625, 0.037
    g = torch.cat([torch.randn(500, 3, generator=rng, dtype=torch.float64), special_gradients(s)])
    g[:500] *= torch.rand(500, 1, generator=rng, dtype=torch.float64) * 2  # norms on both sides of s
    g[:500] = away_from(g[:500], s)
    w = torch.randn(g.shape[0], generator=rng, dtype=torch.float64)  # dL/dl_c
    ours = g.to(dtype).requires_grad_()
    ref = g.to(dtype).double().requires_grad_()
    l = pica.cubeness_terms(ours, s, volume)
    l_ref = cubeness_reference(ref, s, volume)
    (l * w.to(dtype)).sum().backward()
    (l_ref * w).sum().backward()
    assert torch.isfinite(l).all() and torch.isfinite(ours.grad).all()
    tol = dict(rtol=1e-12, atol=1e-14) if dtype == torch.float64 else dict(rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(l.double(), l_ref, **tol)
    torch.testing.assert_close(ours.grad.double(), ref.grad, **tol)
    special = l[500:]
    assert torch.all(special[:8] == 0)  # at the threshold exactly, and zero gradients: no normal
    assert torch.all(ours.grad[500:508] == 0)
    assert torch.all(special[8:10] == 0)  # below the threshold (and below eps)
    torch.testing.assert_close(special[10].double(), torch.tensor(volume * 6 / math.sqrt(14), dtype=torch.float64),
                               **tol)  # huge gradients: no overflow
    assert float(special[11].detach()) == pytest.approx(volume)  # axis-aligned: |n|_1 = 1


def test_cubeness_kernel_below_eps_with_zero_threshold_is_finite():
    for dtype, tiny in ((torch.float32, 1e-25), (torch.float64, 1e-200)):
        g = torch.tensor([[tiny, 0, 0], [0, 0, 0], [tiny, -tiny, tiny], [1.0, 1.0, 0.0]], dtype=dtype,
                         requires_grad=True)
        l = pica.cubeness_terms(g, 0.0, 1.0)
        l.sum().backward()
        assert torch.isfinite(l).all() and torch.isfinite(g.grad).all()
        assert torch.all(l[:3] == 0) and float(l[3].detach()) == pytest.approx(math.sqrt(2))


def test_gradcheck_bridged_functions(rng):
    g = torch.randn(40, 3, generator=rng, dtype=torch.float64)
    g = away_from(g, 0.3)
    g[::7] = 0.0
    g.requires_grad_()
    assert torch.autograd.gradcheck(lambda x: pica.cubeness_terms(x, 0.3, 0.5), (g,), eps=1e-6, atol=1e-7)
    sigma = torch.randn(6 * 10, generator=rng, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: pica.fd_gradient(x, 0.1), (sigma,), eps=1e-6, atol=1e-7)


@pytest.mark.parametrize("mode", ["fd", "autograd"])
def test_gradcheck_whole_loss_wrt_density_parameters(rng, mode):
    field = random_gaussians(rng, k=2, requires_grad=True)
    cfg = pica.CubenessConfig(grid=3, width=2.0, mode=mode, threshold="mean", chunk=5, seed=3)

    def loss(c, s, a):
        return pica.cubeness_loss(Gaussians(c, s, a), cfg, step=7)

    assert torch.autograd.gradcheck(loss, tuple(field.parameters()), eps=1e-6, atol=1e-6)


# ---- the loss over the grid ----------------------------------------------------------------

def test_loss_and_mean_threshold_match_an_analytic_reference(rng):
    field = random_gaussians(rng)
    cfg = pica.CubenessConfig(grid=9, width=2.4, mode="autograd", threshold="mean", chunk=100, seed=2)
    p = pica.cell_samples(cfg, 0, cfg.cells, step=4, dtype=torch.float64)
    exact = field.grad(p)
    s = exact.norm(dim=1).mean()  # per cell, not the listing's norm of the whole matrix
    torch.testing.assert_close(pica.grid_threshold(field, cfg, step=4), s.reshape(1), rtol=1e-12, atol=0)
    expected = cubeness_reference(exact, s, (2.4 / 9) ** 3).sum()
    torch.testing.assert_close(pica.cubeness_loss(field, cfg, step=4), expected, rtol=1e-12, atol=0)
    fixed = pica.CubenessConfig(grid=9, width=2.4, mode="autograd", threshold=1.5, seed=2)
    torch.testing.assert_close(pica.cubeness_loss(field, fixed, step=4),
                               cubeness_reference(exact, 1.5, (2.4 / 9) ** 3).sum(), rtol=1e-12, atol=0)
    fd = pica.CubenessConfig(grid=9, width=2.4, mode="fd", fd_step=1e-4, threshold=1.5, seed=2)
    torch.testing.assert_close(pica.cubeness_loss(field, fd, step=4),
                               cubeness_reference(exact, 1.5, (2.4 / 9) ** 3).sum(), rtol=1e-6, atol=0)


def _grads(field):
    return [None if q.grad is None else q.grad.clone() for q in field.parameters()]


# Chunking changes only the batch sizes the MLP sees, hence only the rounding. autograd and
# float64 agree to rounding. fd in float32 amplifies it: sigma(p + h) - sigma(p - h) cancels
# ~|sigma| / (h |g|) digits and l's backward weighs cells by 1 / |g|; measured <= 1.5e-3 of the
# largest entry on this field, hence the looser bound there.
@pytest.mark.parametrize("mode,dtype,tol", [("autograd", torch.float32, 2e-5), ("fd", torch.float32, 1e-2),
                                            ("autograd", torch.float64, 1e-12), ("fd", torch.float64, 1e-8)])
def test_chunked_equals_unchunked(mode, dtype, tol):
    field = small_field(dtype)
    cfg = pica.CubenessConfig(grid=7, width=2.0, mode=mode, threshold="mean", chunk=50, seed=1)
    whole = pica.cubeness_loss(field, cfg, step=5)
    whole.backward()
    expected = _grads(field)
    field.zero_grad(set_to_none=True)
    chunked = pica.cubeness_loss_backward(field, cfg, step=5, weight=1.0)
    assert not chunked.requires_grad and chunked.dtype == dtype
    torch.testing.assert_close(chunked, whole.detach(), rtol=1e-5 if dtype == torch.float32 else 1e-12, atol=0)
    # scale: the largest entry of any gradient (L_n is invariant to scaling g, so the sigma head's
    # bias has a gradient of 0 up to rounding: a per-tensor scale would compare noise)
    scale = max(float(g.abs().max()) for g in expected if g is not None)
    for ours, ref in zip(_grads(field), expected):
        assert (ours is None) == (ref is None)  # the colour head gets no gradient: sigma only
        if ref is not None:
            assert torch.isfinite(ours).all()
            torch.testing.assert_close(ours, ref, rtol=0, atol=tol * scale)


def test_backward_accumulates_weighted_gradients():
    field = small_field(torch.float64)
    cfg = pica.CubenessConfig(grid=4, width=2.0, mode="fd", threshold=0.0, chunk=9)
    pica.cubeness_loss(field, cfg, step=0).backward()
    unit = _grads(field)
    for q in field.parameters():
        q.grad = torch.ones_like(q)
    loss = pica.cubeness_loss_backward(field, cfg, step=0, weight=0.25)
    for q, g in zip(field.parameters(), unit):
        expected = torch.ones_like(q) if g is None else 1 + 0.25 * g
        torch.testing.assert_close(q.grad, expected, rtol=1e-10, atol=1e-12)
    assert float(loss) > 0


def test_a_few_steps_on_the_loss_make_the_field_cubier():
    field = small_field(torch.float32, seed=3)
    params = [q for name, q in field.named_parameters() if name.startswith(("position", "sigma_head"))]
    opt = torch.optim.Adam(params, lr=3e-3)
    cfg = pica.CubenessConfig(grid=6, width=2.0, mode="fd", threshold="mean", chunk=64)
    losses = []
    for step in range(25):
        opt.zero_grad(set_to_none=True)
        losses.append(float(pica.cubeness_loss_backward(field, cfg, step=step)))
        opt.step()
    print("L_n", losses[0], "->", losses[-1])
    assert sum(losses[-5:]) / 5 < 0.9 * sum(losses[:5]) / 5


# ---- empty space: only the cells near occupied ones ----------------------------------------

class Bumps:
    """sigma(x) = sum_k a_k relu(1 - |x - c_k|^2 / r_k^2)^2: zero outside the balls |x - c_k| < r_k."""

    def __init__(self, centers, radii, amps):
        self.centers, self.radii, self.amps = centers, radii, amps

    def parameters(self):
        return [self.centers, self.radii, self.amps]

    def sigma(self, x):
        q = ((x[:, None, :] - self.centers[None]) ** 2).sum(-1) / self.radii**2
        return (self.amps * torch.relu(1 - q) ** 2).sum(-1)


def occupancy_of(box, res, occupied_cells):
    from picawarp.nerf.occupancy import OccupancyConfig, OccupancyGrid

    grid = OccupancyGrid(box, OccupancyConfig(resolution=res), 0.01, "cpu")
    grid.occupied = occupied_cells.reshape(-1).to(torch.uint8)
    return grid


def near_occupied_reference(cfg, box, occupied, margin):
    """float64 brute force: cubeness cell c counts where [cell - margin, cell + margin] overlaps
    an occupied occupancy cell; also how close each cell is to flipping (the least overlap)."""
    res = occupied.shape[0]
    lo, hi = (torch.tensor(v, dtype=torch.float64) for v in box)
    size = (hi - lo) / res
    c = torch.arange(cfg.cells)
    ijk = torch.stack([c // cfg.grid**2, (c // cfg.grid) % cfg.grid, c % cfg.grid], 1).double()
    x0 = -cfg.width / 2 + ijk * cfg.cell_size - margin  # (C, 3)
    x1 = x0 + cfg.cell_size + 2 * margin
    occ = torch.nonzero(occupied).double()  # (M, 3) occupied ijk
    o0, o1 = lo + occ * size, lo + (occ + 1) * size
    overlap = torch.minimum(x1[:, None], o1[None]) - torch.maximum(x0[:, None], o0[None])  # (C, M, 3)
    least = overlap.amin(-1)  # > 0: the boxes overlap
    return (least > 0).any(1), least.abs().amin(1)


def test_cells_near_occupied_match_a_brute_force_reference(rng):
    for trial in range(4):
        res = int(torch.randint(6, 13, (1,), generator=rng))
        lo = torch.rand(3, generator=rng, dtype=torch.float64) * -1.0 - 0.3
        hi = torch.rand(3, generator=rng, dtype=torch.float64) * 1.0 + 0.3
        box = (tuple(lo.tolist()), tuple(hi.tolist()))
        occupied = torch.rand(res, res, res, generator=rng) < 0.01
        occupied[tuple(torch.randint(0, res, (3,), generator=rng))] = True
        cfg = pica.CubenessConfig(grid=int(torch.randint(8, 15, (1,), generator=rng)), width=2.2,
                                  mode=("fd", "autograd")[trial % 2], fd_step=0.02 * (trial + 1))
        grid = occupancy_of(box, res, occupied)
        margin = pica.occupancy_margin(cfg, grid)
        assert margin == pytest.approx((cfg.step_h if cfg.mode == "fd" else 0) + float(((hi - lo) / res).max()), rel=1e-6)
        expected, least = near_occupied_reference(cfg, box, occupied, margin)
        got = torch.cat([pica.cells_near_occupied(cfg, grid, s, min(50, cfg.cells - s))
                         for s in range(0, cfg.cells, 50)]).bool()
        clear = least > 1e-5  # float32 in the kernel: leave out near-ties
        assert torch.equal(got[clear], expected[clear])
        assert 0 < int(expected.sum()) < cfg.cells  # the test has both kinds of cells


@pytest.mark.parametrize("mode,threshold", [("fd", "mean"), ("autograd", "mean"), ("fd", 0.05)])
def test_skipping_empty_cells_changes_nothing_where_the_density_is_zero(rng, mode, threshold):
    c = (torch.rand(2, 3, generator=rng, dtype=torch.float64) - 0.5) * 0.8
    r = torch.rand(2, generator=rng, dtype=torch.float64) * 0.1 + 0.15
    a = torch.rand(2, generator=rng, dtype=torch.float64) * 3 + 1
    field = Bumps(*(t.requires_grad_(True) for t in (c, r, a)))
    box, res = ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0)), 24
    centres = -1 + (torch.stack(torch.meshgrid(*[torch.arange(res)] * 3, indexing="ij"), -1).double() + 0.5) * 2 / res
    half_diagonal = math.sqrt(3) / res
    dist = torch.linalg.vector_norm(centres[..., None, :] - c.detach(), dim=-1)  # (res, res, res, 2)
    grid = occupancy_of(box, res, (dist < r.detach() + half_diagonal).any(-1))  # every cell a ball meets
    cfg = pica.CubenessConfig(grid=16, width=2.0, mode=mode, threshold=threshold, chunk=97, seed=4)
    full = pica.cubeness_loss_backward(field, cfg, step=3)
    expected = [q.grad.clone() for q in field.parameters()]
    for q in field.parameters():
        q.grad = None
    skipped = pica.cubeness_loss_backward(field, cfg, step=3, occupancy=grid)
    assert float(full) > 0
    torch.testing.assert_close(skipped, full, rtol=1e-12, atol=0)
    for q, g in zip(field.parameters(), expected):
        torch.testing.assert_close(q.grad, g, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(pica.cubeness_loss(field, cfg, step=3, occupancy=grid), full, rtol=1e-12, atol=0)
    assert int(pica.cells_near_occupied(cfg, grid, 0, cfg.cells).sum()) < 0.5 * cfg.cells  # and most of the grid was skipped


def test_skipping_drops_the_terms_of_density_the_grid_calls_empty(rng):
    """A wrong mask shows: with one ball left out of the occupancy grid, its cells' terms go."""
    c = torch.tensor([[-0.65, 0.0, 0.0], [0.65, 0.0, 0.0]], dtype=torch.float64)
    field = Bumps(c, torch.tensor([0.25, 0.25], dtype=torch.float64), torch.tensor([2.0, 2.0], dtype=torch.float64))
    box, res = ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0)), 8
    occupied = torch.zeros(res, res, res, dtype=torch.bool)
    occupied[: res // 2] = True  # x < 0: the first ball only
    cfg = pica.CubenessConfig(grid=16, width=2.0, mode="fd", threshold=0.0, seed=1)
    full = float(pica.cubeness_loss_backward(field, cfg, weight=0.0))
    half = float(pica.cubeness_loss_backward(field, cfg, weight=0.0, occupancy=occupancy_of(box, res, occupied)))
    assert half == pytest.approx(full / 2, rel=0.05)  # the balls are mirror images


# ---- bad input -----------------------------------------------------------------------------

@pytest.mark.parametrize("kwargs", [
    dict(grid=0), dict(grid=-4), dict(grid=2.5), dict(grid=True), dict(grid=5000),
    dict(width=0.0), dict(width=-1.0), dict(width=math.nan), dict(width=math.inf),
    dict(threshold=-0.1), dict(threshold="median"), dict(threshold=math.nan),
    dict(mode="finite"), dict(fd_step=0.0), dict(fd_step=-0.01),
    dict(chunk=0), dict(chunk=-8), dict(seed=1.5),
])
def test_bad_config_raises_user_error(kwargs):
    with pytest.raises(UserError):
        pica.CubenessConfig(**kwargs)


def test_bad_weight_and_mutated_config_raise_user_error():
    field = small_field(torch.float32)
    cfg = pica.CubenessConfig(grid=2)
    for weight in (-1.0, math.nan):
        with pytest.raises(UserError, match="lambda"):
            pica.cubeness_loss_backward(field, cfg, weight=weight)
    cfg.chunk = 0
    with pytest.raises(UserError, match="chunk"):
        pica.cubeness_loss(field, cfg)


def test_threshold_argument_type():
    assert config.threshold_arg("mean") == "mean" and config.threshold_arg("0.5") == 0.5
    for bad in ("-1", "nan", "median"):
        with pytest.raises(argparse.ArgumentTypeError):
            config.threshold_arg(bad)
