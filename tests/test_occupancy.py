"""Occupancy grid and marching against brute-force torch references."""

import dataclasses
import math
import subprocess
import sys

import pytest
import torch
import warp as wp

from picawarp.nerf.occupancy import OccupancyConfig, OccupancyGrid
from picawarp.warp_ops import ops

needs_cuda = pytest.mark.cuda
DEVICES = ["cpu", pytest.param("cuda", marks=needs_cuda)]

LO = torch.tensor([-1.0, -0.5, -0.75])
HI = torch.tensor([1.0, 0.5, 0.75])
RES = (8, 5, 6)


def on(device, packed):
    """Rays or Samples with every tensor moved to ``device``."""
    return dataclasses.replace(packed, **{f.name: getattr(packed, f.name).to(device)
                                          for f in dataclasses.fields(packed)
                                          if isinstance(getattr(packed, f.name), torch.Tensor)})


def random_rays(gen, n):
    o = torch.randn(n, 3, generator=gen) * 0.3 + torch.tensor([0.0, 0.0, 2.5])
    target = (torch.rand(n, 3, generator=gen) - 0.5) * 2 * HI
    d = torch.nn.functional.normalize(target - o, dim=-1)
    t0 = (LO - o) / d
    t1 = (HI - o) / d
    near = torch.minimum(t0, t1).amax(-1).clamp(min=0)
    far = torch.maximum(t0, t1).amin(-1)
    hit = far > near
    return ops.Rays(o, d, torch.where(hit, near, 0), torch.where(hit, far, 0), hit)


@wp.kernel
def _ray_offsets(seed: int, u: wp.array(dtype=float)):
    """The per-ray offset u the marcher draws: Warp's counter RNG at (seed, ray)."""
    r = wp.tid()
    u[r] = wp.randf(wp.rand_init(seed, r))


def brute_force_march(rays, occupied, dt, u, with_cells=False):
    """Every step t_k = near + (u + k) dt (accumulated in float32 as a marcher would) whose
    point lies in an occupied cell; x-major cell index (and, ``with_cells``, each one's cell)."""
    cell = (HI - LO) / torch.tensor(RES, dtype=torch.float32)
    inv = 1.0 / cell
    out_t, out_r, out_c = [], [], []
    for r in range(len(rays)):
        t = torch.tensor(rays.near[r].item() + u[r] * dt, dtype=torch.float32)
        while t < rays.far[r]:
            p = rays.origins[r] + t * rays.dirs[r]
            f = (p - LO) * inv
            if torch.all(f >= 0):
                i, j, k = (int(v) for v in f)
                if i < RES[0] and j < RES[1] and k < RES[2] and occupied[(i * RES[1] + j) * RES[2] + k]:
                    out_t.append(t.item())
                    out_r.append(r)
                    out_c.append((i * RES[1] + j) * RES[2] + k)
            t = t + torch.tensor(dt, dtype=torch.float32)
    t, r = torch.tensor(out_t), torch.tensor(out_r, dtype=torch.int32)
    return (t, r, torch.tensor(out_c)) if with_cells else (t, r)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("jitter", [False, True])
def test_marching_emits_exactly_the_brute_force_samples(rng, jitter, device):
    rays = random_rays(rng, 60)
    occupied = (torch.rand(RES[0] * RES[1] * RES[2], generator=rng) < 0.4).to(torch.uint8)
    dt = 0.037
    s = ops.march_rays(on(device, rays), occupied.to(device), LO.tolist(), HI.tolist(), RES, dt,
                       seed=7, jitter=jitter)
    s = on("cpu", s)
    if jitter:  # the offsets come from the RNG (not under test); the marching must use them
        u_wp = wp.zeros(len(rays), dtype=float, device=device)
        wp.launch(_ray_offsets, dim=len(rays), inputs=[7, u_wp], device=device)
        u = torch.from_numpy(u_wp.numpy())
        assert torch.all((u >= 0) & (u < 1)) and u.std() > 0.1
    else:
        u = torch.full((len(rays),), 0.5)
    t_ref, r_ref = brute_force_march(rays, occupied, dt, u.tolist())
    assert s.t.shape[0] > 50  # a real test: many samples, some rays empty
    assert torch.equal(s.ray_ids, r_ref)
    torch.testing.assert_close(s.t, t_ref, atol=2e-5, rtol=0)
    assert torch.all(s.delta == torch.tensor(dt))
    counts = torch.bincount(r_ref.long(), minlength=len(rays))
    assert torch.equal(s.offsets[1:] - s.offsets[:-1], counts.to(torch.int32))
    torch.testing.assert_close(s.positions, rays.origins[r_ref.long()] + s.t[:, None] * rays.dirs[r_ref.long()])


def brute_force_grid_stop(ray_ids, cells, opacity, thr, margin):
    """Mask of the marched samples a grid stop keeps: ray by ray, the first K whose optical depth
    in front, sum_{j<k} opacity[cell_j] (float64), is at most -ln thr, and ``margin`` more."""
    keep = torch.zeros(ray_ids.shape[0], dtype=torch.bool)
    for r in ray_ids.unique():
        idx = (ray_ids == r).nonzero().flatten()
        tau = opacity.double()[cells[idx]]
        in_front = torch.cumsum(tau, 0) - tau
        k = int((in_front <= -math.log(thr)).sum())
        keep[idx[:k + margin]] = True
    return keep


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("margin", [0, 3])
def test_marching_with_a_grid_stop_keeps_exactly_the_brute_force_prefix(rng, margin, device):
    """Early termination by the grid's own opacity while marching: each ray's samples up to where
    sum opacity passes -ln(threshold), and ``margin`` more; the other rays are untouched."""
    rays = random_rays(rng, 80)
    occupied = (torch.rand(RES[0] * RES[1] * RES[2], generator=rng) < 0.6).to(torch.uint8)
    opacity = torch.rand(occupied.shape[0], generator=rng) ** 4 * 1.5  # many thin cells, some opaque
    dt, thr = 0.031, 0.05
    t_all, r_all, c_all = brute_force_march(rays, occupied, dt, [0.5] * len(rays), with_cells=True)
    keep = brute_force_grid_stop(r_all, c_all, opacity, thr, margin)
    s = on("cpu", ops.march_rays(on(device, rays), occupied.to(device), LO.tolist(), HI.tolist(), RES,
                                 dt, jitter=False, opacity=opacity.to(device),
                                 min_transmittance=thr, margin=margin))
    assert 0.2 * keep.numel() < int((~keep).sum()) < 0.8 * keep.numel()  # a real test: many cut
    assert torch.equal(s.ray_ids, r_all[keep])
    torch.testing.assert_close(s.t, t_all[keep], atol=2e-5, rtol=0)
    counts = torch.bincount(r_all[keep].long(), minlength=len(rays))
    assert torch.equal(s.offsets.diff(), counts.to(torch.int32))
    plain = ops.march_rays(rays, occupied, LO.tolist(), HI.tolist(), RES, dt, jitter=False,
                           opacity=opacity, min_transmittance=0.0, margin=margin)  # no stop
    assert torch.equal(plain.ray_ids, r_all)


def packed_samples(gen, counts, dtype=torch.float64):
    offsets = ops.offsets_from_counts(torch.tensor(counts, dtype=torch.int32))
    n = int(offsets[-1])
    t = torch.rand(n, generator=gen, dtype=dtype)
    delta = torch.rand(n, generator=gen, dtype=dtype) * 0.05
    positions, directions = torch.randn(n, 3, generator=gen, dtype=dtype), torch.randn(n, 3, generator=gen, dtype=dtype)
    ray_ids = torch.repeat_interleave(torch.arange(len(counts), dtype=torch.int32), torch.tensor(counts))
    return ops.Samples(t, delta, positions, directions, offsets, ray_ids)


def brute_force_early_stop(samples, sigma, thr):
    """Boolean mask: T_i = exp(-sum_{j<i} sigma_j delta_j) >= thr, ray by ray."""
    keep = torch.zeros(sigma.shape[0], dtype=torch.bool)
    for r in range(samples.offsets.shape[0] - 1):
        a, b = int(samples.offsets[r]), int(samples.offsets[r + 1])
        tau = sigma[a:b] * samples.delta[a:b]
        keep[a:b] = torch.exp(-(torch.cumsum(tau, 0) - tau)) >= thr
    return keep


def test_early_stop_keeps_samples_until_transmittance_drops(rng):
    counts = [5, 0, 30, 12, 1, 40]
    s = packed_samples(rng, counts)
    sigma = torch.rand(s.t.shape[0], generator=rng, dtype=torch.float64) * 40
    keep = brute_force_early_stop(s, sigma, 1e-3)
    assert not keep.all() and keep.any()  # a real test: some rays stop, some samples stay
    out = ops.early_stop(s, sigma, 1e-3)
    for name in ("t", "delta", "positions", "directions", "ray_ids"):
        assert torch.equal(getattr(out, name), getattr(s, name)[keep]), name
    kept = torch.bincount(s.ray_ids[keep].long(), minlength=len(counts)).to(torch.int32)
    assert torch.equal(out.offsets, ops.offsets_from_counts(kept))
    assert out.complete.all() and int(out.count) == int(keep.sum())


def test_early_stop_into_a_fixed_buffer_keeps_the_rays_that_fit(rng):
    counts = [5, 0, 30, 12, 1, 40]
    s = packed_samples(rng, counts)
    sigma = torch.rand(s.t.shape[0], generator=rng, dtype=torch.float64) * 40
    exact = ops.early_stop(s, sigma, 1e-3)
    capacity = int(exact.offsets[3]) + 2  # rays 0..2 fit, ray 3 is cut, the rest are dropped
    out = ops.early_stop(s, sigma, 1e-3, capacity=capacity)
    assert out.t.shape[0] == capacity
    assert torch.equal(out.offsets, exact.offsets.clamp(max=capacity))
    assert torch.equal(out.complete, exact.offsets[1:] <= capacity)
    n = int(out.count)
    assert torch.equal(out.t[:n], exact.t[:n]) and torch.equal(out.ray_ids[:n], exact.ray_ids[:n])


def test_early_stop_after_a_cut_march_completes_only_rays_that_stopped(rng):
    """A ray whose march was cut off is complete only if it stopped before the cut."""
    s = packed_samples(rng, [20, 20])
    s.offsets = torch.tensor([0, 20, 30], dtype=torch.int32)  # ray 1 lost its last 10 samples
    s.complete = torch.tensor([True, False])
    for density, expected in ((1000.0, True), (0.0, False)):  # ray 1 stops at once / never
        sigma = torch.full((40,), density, dtype=torch.float64)
        out = ops.early_stop(s, sigma, 1e-3)
        assert out.complete.tolist() == [True, expected]


def brute_force_kept_from_prefixes(samples, sigma, thr, first):
    """Kept samples a ray when sigma is known on its first ``first[r]`` samples only: the exact
    count if T falls below thr within them (or they are all it has), else all of its samples."""
    kept = []
    limit = -torch.log(torch.tensor(thr, dtype=torch.float64))
    for r in range(samples.offsets.shape[0] - 1):
        a, b = int(samples.offsets[r]), int(samples.offsets[r + 1])
        k = min(int(first[r]), b - a)
        tau = (sigma[a:b] * samples.delta[a:b]).double()
        depth_before = torch.cumsum(tau, 0) - tau  # optical depth in front of each sample
        exact = int((depth_before <= limit).sum())
        stops_within = k == b - a or float(tau[:k].sum()) > limit
        kept.append(exact if stops_within else b - a)
    return torch.tensor(kept, dtype=torch.int32)


@pytest.mark.parametrize("prefix", [1, 4, 9])
def test_early_stop_from_each_rays_first_samples_never_drops_a_visible_one(rng, prefix):
    """The density pass may see only each ray's first samples (pack_prefixes): a ray that stops
    within them keeps exactly what full early termination keeps, one that does not keeps all."""
    counts = [5, 0, 30, 12, 1, 40, 9, 25]
    s = packed_samples(rng, counts)
    sigma = torch.rand(s.t.shape[0], generator=rng, dtype=torch.float64) * 60
    sigma[s.ray_ids == 2] = 0.0  # a ray that never stops
    sigma[s.ray_ids == 3] = 1000.0  # one that stops after its first sample
    s.delta[(s.ray_ids == 3) | (s.ray_ids == 5)] = 0.05
    ray5 = (s.ray_ids == 5).nonzero().flatten()
    sigma[ray5[:20]], sigma[ray5[20:]] = 0.0, 1000.0  # one that stops after its 21st of 40
    first = torch.tensor(counts, dtype=torch.int32).clamp(max=prefix)
    evaluated = ops.pack_prefixes(s, first)
    keep = torch.cat([torch.arange(int(s.offsets[r]), int(s.offsets[r]) + int(first[r]))
                      for r in range(len(counts))])  # each ray's first samples, by hand
    for name in ("t", "delta", "positions", "ray_ids"):
        assert torch.equal(getattr(evaluated, name), getattr(s, name)[keep]), name
    out = ops.early_stop(s, sigma[keep], 1e-3, evaluated=evaluated)
    expected = brute_force_kept_from_prefixes(s, sigma, 1e-3, first)
    assert torch.equal(out.offsets.diff(), expected)
    exact = ops.early_stop(s, sigma, 1e-3).offsets.diff()
    assert torch.all(expected >= exact) and torch.any(expected > exact) and torch.any(expected < torch.tensor(counts))
    n = int(out.count)  # the kept samples are each ray's first: the marched ones, in order
    firsts = torch.cat([torch.arange(int(s.offsets[r]), int(s.offsets[r]) + int(expected[r]))
                        for r in range(len(counts))])
    assert torch.equal(out.t[:n], s.t[firsts]) and torch.equal(out.ray_ids[:n], s.ray_ids[firsts])
    assert out.complete.all()


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("first_round", [1, 4, 9])
def test_early_stop_in_rounds_keeps_what_one_pass_keeps_and_reads_less(rng, first_round, device):
    """The renders' density pass: the first samples of every ray, then the next ones (the window
    doubling) of the rays still going. It keeps exactly what one pass over all samples keeps,
    and reads each sample at most once and only in the windows a ray reached before stopping."""
    from picawarp.nerf.render import early_stop_in_rounds

    counts = [5, 0, 30, 12, 1, 40, 9, 25, 16, 70]
    s = packed_samples(rng, counts)
    n = s.t.shape[0]
    s.positions[:, 0] = torch.arange(n, dtype=s.positions.dtype)  # sigma_fn reads the index
    table = torch.rand(n, generator=rng, dtype=torch.float64) * 60
    table[s.ray_ids == 2] = 0.0  # never stops
    table[s.ray_ids == 3] = 1000.0  # stops after its first sample
    s.delta[(s.ray_ids == 3) | (s.ray_ids == 5) | (s.ray_ids == 9)] = 0.05
    for r, stop in ((5, 20), (9, 45)):  # stop after their 21st of 40 and 46th of 70 samples
        ids = (s.ray_ids == r).nonzero().flatten()
        table[ids[:stop]], table[ids[stop:]] = 0.0, 1000.0
    read = []
    table_there = table.to(device)

    def sigma_fn(x):
        read.append(x[:, 0].long().cpu())
        return table_there[x[:, 0].long()]

    out = on("cpu", early_stop_in_rounds(on(device, s), sigma_fn, 1e-3, first_round=first_round))
    exact = ops.early_stop(s, table, 1e-3)
    for name in ("offsets", "t", "delta", "ray_ids"):
        assert torch.equal(getattr(out, name), getattr(exact, name)), name
    read = torch.cat(read)
    assert read.unique().numel() == read.numel()  # no sample twice
    expected = []  # by hand: the windows [0, K), [K, 2K), [2K, 4K), ... a ray reaches
    for r, c in enumerate(counts):
        seen, window, start = 0, first_round, int(s.offsets[r])
        while True:
            expected.append(torch.arange(start + seen, start + min(seen + window, c)))
            seen += window
            window = seen
            prefix = torch.zeros(len(counts), dtype=torch.int32) + seen
            stopped = int(brute_force_kept_from_prefixes(s, table, 1e-3, prefix)[r]) < c
            if seen >= c or stopped:
                break
    expected = torch.cat(expected)
    assert torch.equal(read.sort().values, expected.sort().values)
    assert read.numel() < n


def test_a_density_pass_buffer_too_small_only_keeps_more(rng):
    """Rays cut off the density pass's buffer are not known to stop: they keep every sample."""
    counts = [10, 10, 10, 10]
    s = packed_samples(rng, counts)
    s.delta[:] = 0.1
    first = torch.full((4,), 4, dtype=torch.int32)
    evaluated = ops.pack_prefixes(s, first, capacity=10)  # rays 0, 1 fit, ray 2 half, ray 3 not
    assert evaluated.complete.tolist() == [True, True, False, False] and evaluated.t.shape[0] == 10
    sigma = torch.full((10,), 500.0, dtype=torch.float64)  # every ray stops after its first sample
    out = ops.early_stop(s, sigma, 1e-3, evaluated=evaluated)
    assert out.offsets.diff().tolist() == [1, 1, 1, 10]  # ray 2 saw 2 samples: enough to stop
    assert out.complete.all()


def test_marching_into_a_fixed_buffer_writes_its_prefix(rng):
    rays = random_rays(rng, 40)
    occupied = (torch.rand(RES[0] * RES[1] * RES[2], generator=rng) < 0.5).to(torch.uint8)
    args = (rays, occupied, LO.tolist(), HI.tolist(), RES, 0.03)
    exact = ops.march_rays(*args, seed=3)
    capacity = int(exact.count) // 2
    cut = ops.march_rays(*args, seed=3, capacity=capacity)
    assert cut.t.shape[0] == capacity and exact.complete.all()
    assert torch.equal(cut.offsets, exact.offsets.clamp(max=capacity))
    assert torch.equal(cut.complete, exact.offsets[1:] <= capacity)
    assert not cut.complete.all() and cut.complete.any()
    assert torch.equal(cut.t, exact.t[:capacity]) and torch.equal(cut.ray_ids, exact.ray_ids[:capacity])
    roomy = ops.march_rays(*args, seed=3, capacity=int(exact.count) + 100)  # padding: zero, unused
    assert torch.equal(roomy.t[:int(exact.count)], exact.t) and torch.all(roomy.delta[int(exact.count):] == 0)
    assert roomy.complete.all()


def _grid(res=8):
    return OccupancyGrid(((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0)), OccupancyConfig(resolution=res), 0.05, "cpu")


def test_grid_update_marks_exactly_the_dense_cells(rng):
    grid = _grid()
    dense = torch.rand(grid.n_cells, generator=rng) < 0.2

    def sigma_fn(x):  # constant inside each cell: jitter can't change the answer
        ijk = ((x + 1.0) / 2.0 * 8).long().clamp(0, 7)
        return 100.0 * dense[(ijk[:, 0] * 8 + ijk[:, 1]) * 8 + ijk[:, 2]].float()

    grid.update(sigma_fn, step=0, generator=torch.Generator().manual_seed(1))
    assert torch.equal(grid.occupied.bool(), dense)
    # a later update that sees nothing decays the occupancy (0.95 x) but keeps the cells
    grid.update(lambda x: torch.zeros(x.shape[0]), step=0)
    assert torch.equal(grid.occupied.bool(), dense)
    torch.testing.assert_close(grid.occupancy[dense], torch.full((int(dense.sum()),), 0.95 * 5.0))


def test_a_cell_drawn_twice_keeps_the_larger_of_its_draws(rng):
    """After the warm-up the cells updated repeat (a random quarter and a quarter of the
    occupied ones): each keeps max(decay occ, sigma dt of every draw of it), whatever the
    order the draws are written in (threads, devices)."""
    grid = _grid(8)
    grid.occupancy = torch.rand(grid.n_cells, generator=rng)
    old = grid.occupancy.clone()
    seen = []

    def sigma_fn(x):
        sigma = torch.rand(x.shape[0], generator=rng) * 30.0
        seen.append((x.clone(), sigma))
        return sigma

    grid.update(sigma_fn, step=10_000, generator=rng)
    x = torch.cat([p for p, _ in seen])
    opacity = torch.cat([s for _, s in seen]) * grid.step_size
    ijk = ((x + 1.0) / 2.0 * 8).floor().long()
    cells = (ijk[:, 0] * 8 + ijk[:, 1]) * 8 + ijk[:, 2]
    assert cells.unique().numel() < cells.numel()  # some cells were drawn more than once
    expected = old.clone()
    for c in cells.unique().tolist():
        expected[c] = max(0.95 * float(old[c]), float(opacity[cells == c].max()))
    torch.testing.assert_close(grid.occupancy, expected, rtol=1e-6, atol=0)


def test_cell_points_lie_in_their_cells(rng):
    # 2^20 draws in a fine grid: float32 rounding put about 10 of them on the face of the
    # next cell before draws were kept off the faces
    grid = _grid(128)
    cells = torch.randint(0, grid.n_cells, (1 << 20,), generator=rng)
    p = grid.cell_points(cells, rng)
    ijk = ((p + 1.0) / 2.0 * 128).floor().long()
    assert torch.equal((ijk[:, 0] * 128 + ijk[:, 1]) * 128 + ijk[:, 2], cells)


def test_after_warmup_a_quarter_random_and_a_quarter_occupied_cells_are_updated(rng):
    grid = _grid(8)
    grid.occupied[:] = 0
    grid.occupied[:10] = 1
    cells = grid.cells_to_update(step=10_000, generator=rng)
    assert cells.shape[0] == 2 * (grid.n_cells // 4)
    assert torch.all(cells[grid.n_cells // 4:] < 10)


def test_the_occupied_quarter_is_drawn_uniformly_from_the_occupied_cells(rng):
    """Every occupied cell, scattered anywhere in the grid, is drawn about equally often; never
    an empty one; with no occupied cell the draw falls back to the uniform quarter."""
    grid = _grid(16)
    grid.occupied[:] = 0
    occupied = torch.randperm(grid.n_cells, generator=rng)[:37]
    grid.occupied[occupied] = 1
    n = 200_000
    fallback = torch.zeros(n, dtype=torch.long)
    picked = grid._random_occupied(n, fallback, rng)
    assert set(picked.unique().tolist()) == set(occupied.tolist())
    counts = torch.bincount(picked, minlength=grid.n_cells)[occupied].double()
    expected = n / 37
    chi2 = float(((counts - expected) ** 2 / expected).sum())
    assert chi2 < 80, chi2  # 36 degrees of freedom: p < 1e-4 for a fair draw
    grid.occupied[:] = 0
    assert torch.equal(grid._random_occupied(n, fallback, rng), fallback)


def _ball_field(x, d=None):
    """Density 30 inside a ball of radius 0.4, colour from the position (an analytic field)."""
    sigma = 30.0 * (x.norm(dim=-1) < 0.4).to(x.dtype)
    return sigma if d is None else (sigma, torch.sigmoid(x + 0.3 * d))


def _render_batch(field_fn, rays, sampler, background, seed, budget):
    """(RenderOutput, counts) of a training batch as the trainer's step renders it."""
    from picawarp.nerf.render import composite

    samples, counts = sampler.batch(rays, seed, budget)
    sigma, rgb = field_fn(samples.positions, samples.directions)
    return composite(sigma, rgb, samples, rays, background, seed=seed), counts


def test_a_fixed_sample_budget_renders_the_rays_that_fit_exactly(rng):
    """Training's fixed buffers change nothing for the rays they hold; the others are flagged."""
    from picawarp.nerf.render import OccupancySampler, SampleBudget, render_rays

    grid = OccupancyGrid(((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0)), OccupancyConfig(resolution=8), 0.02, "cpu")
    grid.update(_ball_field, step=0, generator=rng)
    sampler = OccupancySampler(grid, _ball_field, 1e-3)
    o = torch.randn(300, 3, generator=rng) * 0.1 + torch.tensor([0.0, 0.0, 3.0])
    d = torch.nn.functional.normalize(torch.randn(300, 3, generator=rng) * 0.4 - o, dim=-1)
    rays = ops.Rays(o, d, torch.full((300,), 1.5), torch.full((300,), 4.5), torch.ones(300, dtype=torch.bool))
    bg = torch.ones(3)
    exact = render_rays(_ball_field, rays, sampler, bg, seed=5)
    assert exact.complete.all() and 0.2 < exact.opacity.gt(0.5).float().mean() < 0.9
    budget = SampleBudget(marched=int(exact.n_samples) * 4, kept=int(exact.n_samples) * 2 // 3)
    cut, batch_counts = _render_batch(_ball_field, rays, sampler, bg, 5, budget)
    ok = cut.complete
    assert 0.3 < ok.float().mean() < 0.95  # some rays fit, some did not
    torch.testing.assert_close(cut.color[ok], exact.color[ok], rtol=0, atol=0)
    rays_ok, hit, marched, kept, evaluated, cut_short = batch_counts.tolist()
    assert rays_ok == ok.sum() and 0 < kept <= int(cut.n_samples) < marched and evaluated == marched and cut_short == 0
    assert 0 < hit < rays_ok  # some rays miss the ball's cells
    assert marched > kept > 0


def test_a_budget_without_early_stop_trains_on_every_marched_sample(rng):
    """early_stop=False: no density pass at all, and the batch is exactly what marching gave."""
    from picawarp.nerf.render import OccupancySampler, SampleBudget

    grid = OccupancyGrid(((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0)), OccupancyConfig(resolution=8), 0.02, "cpu")
    grid.update(_ball_field, step=0, generator=rng)
    calls = []
    sampler = OccupancySampler(grid, lambda x: calls.append(x) or _ball_field(x), 1e-3)
    o = torch.randn(200, 3, generator=rng) * 0.1 + torch.tensor([0.0, 0.0, 3.0])
    d = torch.nn.functional.normalize(torch.randn(200, 3, generator=rng) * 0.4 - o, dim=-1)
    rays = ops.Rays(o, d, torch.full((200,), 1.5), torch.full((200,), 4.5), torch.ones(200, dtype=torch.bool))
    marched = grid.march(rays, seed=3)
    out, batch_counts = sampler.batch(rays, 3, SampleBudget(marched=1, kept=int(marched.count) + 100,
                                                            early_stop=False))
    assert not calls and out.complete.all()
    torch.testing.assert_close(out.t[:int(out.count)], marched.t, rtol=0, atol=0)
    torch.testing.assert_close(out.offsets, marched.offsets, rtol=0, atol=0)
    rays_ok, _, n_marched, n_kept, n_evaluated, _ = batch_counts.tolist()
    assert rays_ok == 200 and n_marched == n_kept == int(marched.count) and n_evaluated == 0
    with_stop, _ = sampler.batch(rays, 3, SampleBudget(marched=int(marched.count) + 100,
                                                       kept=int(marched.count)))
    assert len(calls) == 1 and int(with_stop.count) < int(marched.count)  # the ball stops rays


def counts(rays, marched, kept, evaluated=None, hit=None, cut=0.0):
    """A batch's COUNTS (render.py): by default every ray marched samples, all of them in the density pass."""
    return torch.tensor([rays, rays if hit is None else hit, marched, kept,
                         marched if evaluated is None else evaluated, cut], dtype=torch.float32)


def test_a_density_pass_over_each_rays_first_samples_renders_the_same_colours(rng):
    """A budget's prefix: the density pass sees far fewer samples, and what is kept differs
    only behind the point where T fell below the threshold (a remainder under it)."""
    from picawarp.nerf.render import OccupancySampler, SampleBudget

    grid = OccupancyGrid(((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0)), OccupancyConfig(resolution=8), 0.02, "cpu")
    grid.update(_ball_field, step=0, generator=rng)
    seen = []
    sampler = OccupancySampler(grid, lambda x: seen.append(x.shape[0]) or _ball_field(x), 1e-3)
    o = torch.randn(300, 3, generator=rng) * 0.1 + torch.tensor([0.0, 0.0, 3.0])
    d = torch.nn.functional.normalize(torch.randn(300, 3, generator=rng) * 0.4 - o, dim=-1)
    rays = ops.Rays(o, d, torch.full((300,), 1.5), torch.full((300,), 4.5), torch.ones(300, dtype=torch.bool))
    bg = torch.ones(3)
    marched = int(grid.march(rays, seed=5).count)
    roomy = SampleBudget(marched=marched + 1000, kept=marched + 1000)
    exact, exact_counts = _render_batch(_ball_field, rays, sampler, bg, 5, roomy)
    _, _, _, kept_exact, evaluated_exact, short_exact = exact_counts.tolist()
    roomy.prefix, roomy.density_buffer = 16, marched
    cut, cut_counts = _render_batch(_ball_field, rays, sampler, bg, 5, roomy)
    _, _, _, kept, evaluated, cut_short = cut_counts.tolist()
    assert exact.complete.all() and cut.complete.all()
    assert evaluated_exact == marched and evaluated < 0.8 * marched  # a cheaper pass
    assert seen == [marched + 1000, marched]  # the buffers it ran on, padding included
    assert kept_exact <= kept < marched  # rays that did not stop within 16 samples keep more
    assert short_exact == 0 and (kept == kept_exact or cut_short > 0)  # those rays are counted
    torch.testing.assert_close(cut.color, exact.color, rtol=0, atol=1e-3)
    assert 0.2 < exact.opacity.gt(0.5).float().mean() < 0.9


def test_a_grid_stop_trains_without_a_density_pass_and_renders_stay_exact(rng):
    """A sampler that stops by the grid: a step never calls the field for early termination
    (whatever the budget asks) and keeps what marching with the grid's stop gives; the ball's opaque cells stop rays with a colour
    within the threshold of the field's own stop. A render (no budget) still stops by the field."""
    from picawarp.nerf.render import OccupancySampler, SampleBudget, render_rays

    grid = OccupancyGrid(((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0)), OccupancyConfig(resolution=16), 0.02, "cpu")
    grid.update(_ball_field, step=0, generator=rng)
    calls = []
    field_stop = OccupancySampler(grid, _ball_field, 1e-3)
    grid_stop = OccupancySampler(grid, lambda x: calls.append(x) or _ball_field(x), 1e-3, stop_by="grid")
    assert field_stop.density_pass and not grid_stop.density_pass
    o = torch.randn(300, 3, generator=rng) * 0.1 + torch.tensor([0.0, 0.0, 3.0])
    # aimed within 0.2 of the ball's centre, so that most rays meet it (at 0.4 about 40% did,
    # and the share of marched samples the stop removes drifted to the bound below)
    d = torch.nn.functional.normalize(torch.randn(300, 3, generator=rng) * 0.2 - o, dim=-1)
    rays = ops.Rays(o, d, torch.full((300,), 1.5), torch.full((300,), 4.5), torch.ones(300, dtype=torch.bool))
    bg = torch.ones(3)
    marched = grid.march(rays, seed=5)
    stopped = grid.march(rays, seed=5, min_transmittance=1e-3)
    assert grid.stop_margin == 11  # a cell's diagonal, 0.2165, over steps of 0.02
    assert int(stopped.count) < 0.8 * int(marched.count)  # the ball's cells stop rays
    budget = SampleBudget(marched=int(marched.count) + 100, kept=int(marched.count) + 100)
    out, batch_counts = grid_stop.batch(rays, 5, budget)
    assert not calls and out.complete.all()
    n = int(out.count)
    torch.testing.assert_close(out.t[:n], stopped.t, rtol=0, atol=0)
    torch.testing.assert_close(out.offsets, stopped.offsets, rtol=0, atol=0)
    rays_ok, _, n_marched, n_kept, n_evaluated, _ = batch_counts.tolist()
    assert rays_ok == 300 and n_marched == n_kept == n and n_evaluated == 0
    by_grid, _ = _render_batch(_ball_field, rays, grid_stop, bg, 5, budget)
    by_field, _ = _render_batch(_ball_field, rays, field_stop, bg, 5, budget)
    assert by_grid.complete.all() and by_field.complete.all()
    torch.testing.assert_close(by_grid.color, by_field.color, rtol=0, atol=2e-3)
    render = render_rays(_ball_field, rays, grid_stop, bg, seed=5)  # no budget: the field stops it
    assert len(calls) > 0
    torch.testing.assert_close(render.color, render_rays(_ball_field, rays, field_stop, bg, seed=5).color,
                               rtol=0, atol=0)


def test_a_planner_without_a_density_pass_never_runs_one():
    from picawarp.nerf.planner import BatchPlanner

    p = BatchPlanner(target=10_000, max_per_ray=101, n_rays=200, multiple=1000, every=1,
                     probe_every=1, density_pass=False)
    for kept in (40, 10, 10, 10):  # of 40 marched a ray: early termination would pay
        assert p.budget().early_stop is False and p.budget().prefix is None
        p.record(counts(100.0, 100.0 * kept, 100.0 * kept, evaluated=0.0))
    assert p.n_rays == int(0.94 * 10_000 / 10)  # the marched samples (stopped by the grid) are the batch


def test_the_planner_runs_early_stop_only_while_it_drops_enough_samples():
    from picawarp.nerf.planner import BatchPlanner

    p = BatchPlanner(target=10_000, max_per_ray=101, n_rays=200, multiple=1000, every=1,
                     early_stop_below=0.7, probe_every=3)
    seen = []
    for kept in (40, 10, 10, 10, 20, 30):  # of 40 marched a ray
        seen.append(p.budget().early_stop)
        p.record(counts(100.0, 100 * 40.0, 100.0 * kept))
        if len(seen) == 5:
            assert p.n_rays == int(0.94 * 10_000 / 20)  # early termination on: 20 kept a ray
    # on, keeps all -> off for 3 windows (what they keep says nothing) -> a probe keeps half ->
    # on, keeps 3/4 -> off
    assert seen == [True, False, False, False, True, True]
    assert p.budget().early_stop is False
    assert p.n_rays == int(0.94 * 10_000 / 40)  # a batch of marched samples now: 40 a ray


def test_the_planner_lets_the_density_pass_see_twice_the_samples_a_hit_ray_keeps():
    from picawarp.nerf.planner import MIN_PREFIX, BatchPlanner

    p = BatchPlanner(target=10_000, max_per_ray=101, n_rays=200, multiple=1000, every=1,
                     early_stop_below=0.7, prefix_factor=2.0)
    assert p.budget().prefix is None and p.budget().density_buffer is None  # first: all marched samples
    p.record(counts(100.0, 100 * 40.0, 100 * 5.0, hit=50.0))  # 10 kept a ray that hit anything
    budget = p.budget()
    assert budget.prefix == 24  # 2 x 10, rounded up to a multiple of 8
    n_rays = int(0.94 * 10_000 / 5)
    assert p.n_rays == n_rays and budget.density_buffer == min(budget.marched, 1000 * -(-int(1.15 * n_rays * 40) // 1000))
    # measured with that prefix: 12 in the density pass a ray; a shorter prefix sizes its buffer as measured
    p.record(counts(100.0, 100 * 40.0, 100 * 3.0, evaluated=100 * 12.0, hit=100.0))
    assert p.budget().prefix == MIN_PREFIX  # 2 x 3 = 6, but never under 16
    assert p.budget().density_buffer == 1000 * -(-int(1.15 * p.n_rays * 12) // 1000)
    # a longer one: the buffer grows with it (here 24 -> 56, x 56 / 16)
    p.record(counts(100.0, 100 * 40.0, 100 * 27.0, evaluated=100 * 10.0, hit=100.0))
    assert p.budget().prefix == 56
    assert p.budget().density_buffer == min(p.budget().marched, 1000 * -(-int(1.15 * p.n_rays * 10 * 56 / 16) // 1000))
    # and past what a ray can march: the density pass sees every sample again
    p.record(counts(100.0, 100 * 80.0, 100 * 55.0, evaluated=100 * 30.0, hit=100.0))
    assert p.budget().prefix is None and p.budget().density_buffer is None


def test_the_prefix_doubles_while_too_many_rays_do_not_stop_within_it():
    from picawarp.nerf.planner import MAX_CUT_SHORT, BatchPlanner

    p = BatchPlanner(target=10_000, max_per_ray=401, n_rays=200, multiple=1000, every=1,
                     early_stop_below=2.0, prefix_factor=2.0)
    p.record(counts(100.0, 100 * 40.0, 100 * 10.0))  # 10 kept a ray -> K = 24
    assert p.budget().prefix == 24
    few, many = (MAX_CUT_SHORT * 0.5 * 100, MAX_CUT_SHORT * 2 * 100)
    p.record(counts(100.0, 100 * 40.0, 100 * 10.0, evaluated=100 * 20.0, cut=few))
    assert p.budget().prefix == 24  # a few cut short: the kept samples decide
    p.record(counts(100.0, 100 * 40.0, 100 * 10.0, evaluated=100 * 20.0, cut=many))
    assert p.budget().prefix == 48  # too many: twice as long
    p.record(counts(100.0, 100 * 40.0, 100 * 10.0, evaluated=100 * 30.0, cut=many))
    assert p.budget().prefix == 96


def test_a_cheaper_density_pass_pays_for_early_stop_sooner():
    """kept / marched 0.8 is too much for a pass over every marched sample (0.7), not for one
    over 30% of them: 0.8 + 0.25 x (0.3 - 1) = 0.625."""
    from picawarp.nerf.planner import BatchPlanner

    for evaluated, expected in ((40.0, False), (12.0, True)):
        p = BatchPlanner(target=10_000, max_per_ray=101, n_rays=200, multiple=1000, every=1,
                         early_stop_below=0.7)
        p.record(counts(100.0, 100 * 40.0, 100 * 32.0, evaluated=100 * evaluated))
        assert p.budget().early_stop is expected


def test_the_batch_planner_sizes_rays_and_buffers_from_what_it_saw():
    from picawarp.nerf.planner import BatchPlanner

    p = BatchPlanner(target=10_000, max_per_ray=101, n_rays=200, multiple=1000, every=16,
                     early_stop_below=2.0)  # early termination always on (see the next test)
    assert p.budget().marched == 21_000 and p.budget().kept == 10_000  # every ray fits at first
    p.record(counts(100.0, 100 * 40.0, 100 * 10.0))  # step 1: adapts at once
    assert p.n_rays == int(0.94 * 10_000 / 10) and p.budget().marched == 1000 * -(-int(940 * 1.15 * 40) // 1000)
    for _ in range(3):  # steps 2..4 adapt (powers of two), then only every 16th
        p.record(counts(100.0, 100 * 20.0, 100 * 5.0))
    assert p.n_rays == 1880
    for _ in range(3):  # steps 5..7: not yet
        p.record(counts(100.0, 100 * 100.0, 100 * 100.0))
    assert p.n_rays == 1880
    p.record(counts(100.0, 100 * 100.0, 100 * 20.0))  # step 8: the mean of steps 5..8
    assert p.n_rays == int(0.94 * 10_000 / 80) and p.budget().marched == 12_000  # 117 rays x 101, the most a ray marches
    for _ in range(8):  # steps 9..16 adapt at 16; after it, only every 16th (32, 48, ...)
        p.record(counts(100.0, 100 * 50.0, 100 * 50.0))
    assert p.n_rays == 188
    for _ in range(15):
        p.record(counts(100.0, 100 * 10.0, 100 * 10.0))
    assert p.n_rays == 188


def test_planner_buckets_give_few_distinct_buffer_sizes():
    from picawarp.nerf.planner import BatchPlanner

    p = BatchPlanner(target=65536, max_per_ray=801, n_rays=512, multiple=8192, buckets_per_octave=4)
    assert [p._round(n) for n in (1, 8192, 8193, 300_000, 410_112)] == [8192, 8192, 16384, 327_680, 458_752]
    sizes = {p._round(n) for n in range(8192, 1 << 22, 997)}
    assert len(sizes) <= 4 * 10 and all(p._round(n) >= n for n in range(1, 1 << 20, 1009))


def test_marching_a_ray_with_an_infinite_interval_ends():
    """A degenerate camera's ray (interval -inf..inf, or one at 1e30 where t + dt == t) once
    marched forever; every ray now stops after the box diagonal's steps. In a subprocess with a
    timeout, so that the old endless loop fails the test instead of hanging the suite."""
    code = """
import math, torch
from picawarp.warp_ops import ops
inf = float("inf")
rays = ops.Rays(origins=torch.zeros(3, 3), dirs=torch.tensor([[1.0, 0, 0]] * 3),
                near=torch.tensor([-inf, 1e30, 0.0]), far=torch.tensor([inf, inf, 2.0]),
                hit=torch.ones(3, dtype=torch.bool))
s = ops.march_rays(rays, torch.ones(8, dtype=torch.uint8), (-1.0,) * 3, (1.0,) * 3, (2, 2, 2), 0.1)
counts = s.offsets.diff()
assert int(counts.max()) <= math.ceil(math.sqrt(12) / 0.1) + 2, counts
print("ok", counts.tolist())
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "ok" in r.stdout, r.stderr
