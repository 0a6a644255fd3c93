"""Occupancy grid and marching against brute-force torch references."""

import pytest
import torch
import warp as wp

from picawarp import ops
from picawarp.occupancy import OccupancyConfig, OccupancyGrid

LO = torch.tensor([-1.0, -0.5, -0.75])
HI = torch.tensor([1.0, 0.5, 0.75])
RES = (8, 5, 6)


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


def brute_force_march(rays, occupied, dt, u):
    """Every step t_k = near + (u + k) dt (accumulated in float32 as a marcher would) whose
    point lies in an occupied cell; x-major cell index."""
    cell = (HI - LO) / torch.tensor(RES, dtype=torch.float32)
    inv = 1.0 / cell
    out_t, out_r = [], []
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
            t = t + torch.tensor(dt, dtype=torch.float32)
    return torch.tensor(out_t), torch.tensor(out_r, dtype=torch.int32)


@pytest.mark.parametrize("jitter", [False, True])
def test_marching_emits_exactly_the_brute_force_samples(rng, jitter):
    rays = random_rays(rng, 60)
    occupied = (torch.rand(RES[0] * RES[1] * RES[2], generator=rng) < 0.4).to(torch.uint8)
    dt = 0.037
    s = ops.march_rays(rays, occupied, LO.tolist(), HI.tolist(), RES, dt, seed=7, jitter=jitter)
    if jitter:  # the offsets come from the RNG (not under test); the marching must use them
        u_wp = wp.zeros(len(rays), dtype=float, device="cpu")
        wp.launch(_ray_offsets, dim=len(rays), inputs=[7, u_wp], device="cpu")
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


def test_early_stop_keeps_samples_until_transmittance_drops(rng):
    counts = torch.tensor([5, 0, 30, 12])
    offsets = torch.zeros(5, dtype=torch.int32)
    offsets[1:] = torch.cumsum(counts, 0)
    sigma = torch.rand(int(offsets[-1]), generator=rng, dtype=torch.float64) * 40
    delta = torch.rand(int(offsets[-1]), generator=rng, dtype=torch.float64) * 0.05
    keep = ops.early_stop_mask(sigma, delta, offsets, 1e-3)
    for r in range(4):
        a, b = int(offsets[r]), int(offsets[r + 1])
        tau_before = torch.cumsum(sigma[a:b] * delta[a:b], 0) - sigma[a:b] * delta[a:b]
        expected = torch.exp(-tau_before) >= 1e-3
        assert torch.equal(keep[a:b], expected)
    assert not keep.all() and keep.any()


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


def test_cell_points_lie_in_their_cells(rng):
    grid = _grid(4)
    cells = torch.randint(0, grid.n_cells, (500,), generator=rng)
    p = grid.cell_points(cells, rng)
    ijk = ((p + 1.0) / 2.0 * 4).floor().long()
    assert torch.equal((ijk[:, 0] * 4 + ijk[:, 1]) * 4 + ijk[:, 2], cells)


def test_after_warmup_a_quarter_random_and_a_quarter_occupied_cells_are_updated(rng):
    grid = _grid(8)
    grid.occupied[:] = 0
    grid.occupied[:10] = 1
    cells = grid.cells_to_update(step=10_000, generator=rng)
    assert cells.shape[0] == 2 * (grid.n_cells // 4)
    assert torch.all(cells[grid.n_cells // 4:] < 10)
