"""The hash-encoding kernels against a float64 torch reference of the same hash and
interpolation, gradcheck, and collisions."""

import pytest
import torch

from picawarp.warp_ops.hash_encoding import HashLevels, hash_encode, table_gradient
from reference import hash_encoding_reference


def _levels(n_levels=6, log2_size=9, min_res=2, max_res=40):
    # a small table: the coarse levels dense, the fine ones hashed with collisions
    return HashLevels.make(n_levels, log2_size, min_res, max_res)


def _reference(u, table, levels):
    return hash_encoding_reference(u, table, levels.resolutions, levels.offsets, levels.sizes,
                                   levels.dense)


def _float32_atol(levels, table):
    """How far a float32 encoding may lie from the float64 one: u and u N rounded to float32
    move a point by up to N eps of a cell, each of the three axes' weights by as much, each
    weight multiplying a difference of two table values."""
    eps = torch.finfo(torch.float32).eps
    return 3 * levels.resolutions[-1] * eps * 2 * table.abs().max().item()


def test_levels_follow_instant_ngp():
    levels = HashLevels.make(16, 19, 16, 2048)
    assert levels.resolutions[0] == 16 and levels.resolutions[-1] == 2048
    growth = (2048 / 16) ** (1 / 15)
    assert all(abs(r - 16 * growth ** i) < 1.0 + 1e-6 for i, r in enumerate(levels.resolutions))
    assert levels.dense[0] == 1 and levels.sizes[0] == 17 ** 3 + 7  # rounded up to 8
    assert levels.dense[-1] == 0 and levels.sizes[-1] == 1 << 19
    assert levels.offsets[1] == levels.sizes[0]


def test_forward_matches_reference_on_random_points_faces_and_outside():
    gen = torch.Generator().manual_seed(torch.seed() % 2 ** 31)
    levels = _levels()
    assert 0 in levels.dense and 1 in levels.dense  # both kinds of level are tested
    table = torch.randn(levels.rows, 4, dtype=torch.float64, generator=gen)
    inside = torch.rand(500, 3, dtype=torch.float64, generator=gen)
    # points on cell faces of every level (k / N_l), the cube's faces, and outside it
    faces = torch.stack([torch.randint(0, r + 1, (3,), generator=gen).double() / r
                         for r in levels.resolutions for _ in range(10)])
    outside = torch.rand(100, 3, dtype=torch.float64, generator=gen) * 3.0 - 1.0
    u = torch.cat([inside, faces, outside, torch.eye(3, dtype=torch.float64)])
    y = hash_encode(u, table, levels)
    assert y.shape == (u.shape[0], len(levels) * 4)
    torch.testing.assert_close(y, _reference(u, table, levels), rtol=1e-12, atol=1e-12)
    # float32 agrees to float32 precision
    y32 = hash_encode(u.float(), table.float(), levels)
    torch.testing.assert_close(y32.double(), y, rtol=1e-5, atol=_float32_atol(levels, table))


def test_backward_matches_reference_autograd():
    gen = torch.Generator().manual_seed(torch.seed() % 2 ** 31)
    levels = _levels()
    table = torch.randn(levels.rows, 2, dtype=torch.float64, generator=gen)
    u = torch.rand(300, 3, dtype=torch.float64, generator=gen) * 0.98 + 0.01
    weights = torch.randn(300, len(levels) * 2, dtype=torch.float64, generator=gen)
    grads = []
    for encode in (hash_encode, _reference):
        t = table.clone().requires_grad_(True)
        p = u.clone().requires_grad_(True)
        (encode(p, t, levels) * weights).sum().backward()
        grads.append((p.grad, t.grad))
    (gu, gt), (ru, rt) = grads
    torch.testing.assert_close(gt, rt, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(gu, ru, rtol=1e-10, atol=1e-10)
    assert gu.abs().max() > 0.1  # the point gradient is not trivially zero


def test_gradcheck_table_and_points():
    gen = torch.Generator().manual_seed(torch.seed() % 2 ** 31)
    levels = _levels(n_levels=3, log2_size=6, min_res=2, max_res=9)
    table = torch.randn(levels.rows, 2, dtype=torch.float64, generator=gen, requires_grad=True)
    # away from cell faces (the encoding is only piecewise smooth in u)
    u = torch.rand(12, 3, dtype=torch.float64, generator=gen) * 0.9 + 0.05
    for r in levels.resolutions:
        frac = (u * r) % 1.0
        u = torch.where((frac < 1e-3) | (frac > 1 - 1e-3), u + 3e-3, u)
    u.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p, t: hash_encode(p, t, levels), (u, table),
                                    eps=1e-6, atol=1e-6)


def test_no_gradient_outside_the_cube():
    levels = _levels()
    table = torch.randn(levels.rows, 2, dtype=torch.float64)
    u = torch.tensor([[1.5, 0.3, -0.2], [0.4, 0.5, 0.6]], dtype=torch.float64, requires_grad=True)
    hash_encode(u, table, levels).sum().backward()
    assert u.grad[0, 0] == 0 and u.grad[0, 2] == 0 and u.grad[0, 1] != 0
    assert (u.grad[1] != 0).all()


def test_colliding_points_both_receive_their_gradient():
    # a single hashed level with a 2-row table: every corner collides; the table gradient must
    # be the sum of all points' corner weights (atomic adds), which the reference gives too
    levels = HashLevels(resolutions=(7,), offsets=(0,), sizes=(2,), dense=(0,))
    gen = torch.Generator().manual_seed(torch.seed() % 2 ** 31)
    u = torch.rand(64, 3, dtype=torch.float64, generator=gen)
    table = torch.randn(2, 1, dtype=torch.float64, generator=gen, requires_grad=True)
    hash_encode(u, table, levels).sum().backward()
    # each point's 8 weights sum to 1, all land in the 2 rows: the rows' gradients sum to N
    assert table.grad.sum().item() == pytest.approx(64.0, abs=1e-9)
    t = table.detach().clone().requires_grad_(True)
    _reference(u, t, levels).sum().backward()
    torch.testing.assert_close(table.grad, t.grad, rtol=1e-12, atol=1e-12)
    assert (t.grad > 1.0).all()  # both rows are hit by many points


def test_table_gradient_skips_exactly_the_zero_rows():
    # rows of dLoss/dy that are 0 at a level add nothing there; with the skip on or off the table
    # gradient is the reference's (half the points padding at one point outside the box)
    gen = torch.Generator().manual_seed(torch.seed() % 2 ** 31)
    levels = _levels()
    u = torch.rand(600, 3, dtype=torch.float64, generator=gen) * 1.1 - 0.05
    u[300:] = torch.tensor([1.5, -0.3, 2.0], dtype=torch.float64)
    grad_out = torch.randn(600, len(levels) * 2, dtype=torch.float64, generator=gen)
    grad_out[300:] = 0.0
    grad_out[:100, 2] = 0.0  # one feature of one level 0: the other must still be added
    grad_out[100:200, 4:6] = 0.0  # both features of level 2 0
    t = torch.randn(levels.rows, 2, dtype=torch.float64, generator=gen, requires_grad=True)
    (_reference(u, t, levels) * grad_out).sum().backward()
    for skip_zero in (True, False):
        got = table_gradient(u, grad_out, levels, 2, skip_zero)
        torch.testing.assert_close(got, t.grad, rtol=1e-12, atol=1e-12)


def test_double_backward_raises():
    levels = _levels()
    table = torch.randn(levels.rows, 2, dtype=torch.float64, requires_grad=True)
    u = torch.rand(8, 3, dtype=torch.float64, requires_grad=True)
    (g,) = torch.autograd.grad(hash_encode(u, table, levels).sum(), u, create_graph=True)
    with pytest.raises(RuntimeError):
        g.sum().backward()


@pytest.mark.cuda
@pytest.mark.parametrize("n_features", [2, 4])
def test_cuda_matches_reference_forward_and_backward(n_features):
    # the same kernels compiled for CUDA: float32 tables as training uses them, against the
    # float64 reference on the CPU (atomic adds reorder on the GPU: float32 tolerances)
    gen = torch.Generator().manual_seed(torch.seed() % 2 ** 31)
    levels = HashLevels.make(8, 12, 4, 200)
    table = torch.randn(levels.rows, n_features, dtype=torch.float64, generator=gen)
    # points a float32 holds exactly, at least 1e-4 of a cell from any cell face, so that u N
    # rounded to float32 puts them in the same cells as the reference does (across a face the
    # point-gradient jumps)
    u = (torch.rand(4000, 3, dtype=torch.float64, generator=gen) * 1.2 - 0.1).float().double()
    inside = (u > 0.0) & (u < 1.0)  # outside, a coordinate is clamped onto the box's face
    near_face = torch.zeros_like(inside)
    for res in levels.resolutions:
        frac = torch.frac(u * res)
        near_face |= inside & ((frac < 1e-4) | (frac > 1.0 - 1e-4))
    u = u[~near_face.any(dim=1)]
    assert u.shape[0] > 3800
    weights = torch.randn(u.shape[0], len(levels) * n_features, dtype=torch.float64, generator=gen)
    t = table.clone().requires_grad_(True)
    p = u.clone().requires_grad_(True)
    y_ref = _reference(p, t, levels)
    (y_ref * weights).sum().backward()
    tc = table.float().cuda().requires_grad_(True)
    pc = u.float().cuda().requires_grad_(True)
    y = hash_encode(pc, tc, levels)
    (y * weights.float().cuda()).sum().backward()
    torch.testing.assert_close(y.double().cpu(), y_ref.detach(), rtol=1e-5,
                               atol=_float32_atol(levels, table))
    torch.testing.assert_close(tc.grad.double().cpu(), t.grad, rtol=1e-4, atol=1e-4)
    # the point-gradient sums N_l (t_a - t_b) terms whose weights carry the same float32 error
    # times N_l: its error scales with its largest value (float32 on the CPU: 1.5e-5 of it)
    torch.testing.assert_close(pc.grad.double().cpu(), p.grad, rtol=1e-3,
                               atol=1e-4 * p.grad.abs().max().item())
