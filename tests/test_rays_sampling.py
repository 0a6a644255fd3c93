import math

import pytest
import torch
from reference import box_interval, look_at, pinhole_dirs, random_rotation

from picawarp.warp_ops import ops

BOX = torch.tensor([[-1.0, -1.5, -0.5], [1.0, 1.5, 0.5]], dtype=torch.float64)


def _one_camera(c2w, w=40, h=30, fov_x=0.7):
    f = 0.5 * w / math.tan(0.5 * fov_x)
    return c2w[None], torch.tensor([[f, f, w / 2, h / 2]], dtype=torch.float64), f


def test_known_camera_gives_known_directions():
    """A camera at +4z looking at the origin (Blender default frame): centre ray is -z, +u is +x, +v is -y."""
    c2w = look_at((0.0, 0.0, 4.0), up=(0.0, 1.0, 0.0))
    c2w_b, K, f = _one_camera(c2w)
    pix = torch.tensor([[20.0, 15.0], [20.0 + f, 15.0], [20.0, 15.0 + f]], dtype=torch.float64)
    rays = ops.camera_rays(c2w_b, K, torch.zeros(3, dtype=torch.int32), pix, BOX)
    s = 1 / math.sqrt(2)
    expected = torch.tensor([[0, 0, -1.0], [s, 0, -s], [0, -s, -s]], dtype=torch.float64)
    torch.testing.assert_close(rays.dirs, expected)
    torch.testing.assert_close(rays.origins, torch.tensor([[0, 0, 4.0]] * 3, dtype=torch.float64))
    # the centre ray enters the box at z = 0.5 and leaves it at z = -0.5
    torch.testing.assert_close(rays.near[0], torch.tensor(3.5, dtype=torch.float64))
    torch.testing.assert_close(rays.far[0], torch.tensor(4.5, dtype=torch.float64))


def test_random_cameras_match_reference_and_box_clipping_is_exact(rng):
    n_cams, n = 3, 500
    c2w = torch.zeros(n_cams, 4, 4, dtype=torch.float64)
    for c in range(n_cams):
        eye = torch.randn(3, generator=rng, dtype=torch.float64) * 2.5
        target = torch.randn(3, generator=rng, dtype=torch.float64) * 0.5
        c2w[c] = look_at(eye, target, up=random_rotation(rng)[:, 0])
    K = torch.tensor([[50.0, 55.0, 32.0, 24.0], [80.0, 80.0, 40.0, 40.0], [30.0, 30.0, 20.0, 10.0]],
                     dtype=torch.float64)
    cam = torch.randint(0, n_cams, (n,), generator=rng, dtype=torch.int32)
    pix = torch.rand(n, 2, generator=rng, dtype=torch.float64) * 64
    rays = ops.camera_rays(c2w, K, cam, pix, BOX)
    for c in range(n_cams):
        m = cam == c
        d = pinhole_dirs(c2w[c], *K[c], pix[m, 0], pix[m, 1])
        torch.testing.assert_close(rays.dirs[m], d)
        torch.testing.assert_close(rays.origins[m], c2w[c, :3, 3].expand_as(d))
    near, far = box_interval(rays.origins, rays.dirs, BOX[0], BOX[1])
    hit = far > near
    assert torch.equal(rays.hit, hit)
    assert 0 < hit.sum() < n  # both kinds of rays were tested
    torch.testing.assert_close(rays.near[hit], near[hit])
    torch.testing.assert_close(rays.far[hit], far[hit])
    assert torch.all(rays.near[~hit] == 0) and torch.all(rays.far[~hit] == 0)
    # the clipped end points lie on the box surface, the mid point inside it
    def box_distance(tt):  # 0 on the surface, < 0 inside
        p = rays.origins[hit] + tt[hit, None] * rays.dirs[hit]
        return torch.maximum(BOX[0] - p, p - BOX[1]).max(-1).values

    starts_outside = rays.near[hit] > 0
    assert torch.all(box_distance(rays.near)[starts_outside].abs() < 1e-9)
    assert torch.all(box_distance(rays.far).abs() < 1e-9)
    assert torch.all(box_distance(0.5 * (rays.near + rays.far)) < 0)


def _rays(gen, n, dtype=torch.float64):
    o = torch.randn(n, 3, generator=gen, dtype=dtype)
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=gen, dtype=dtype), dim=-1)
    near = torch.rand(n, generator=gen, dtype=dtype)
    far = near + 0.1 + torch.rand(n, generator=gen, dtype=dtype) * 3
    return ops.Rays(o, d, near, far, torch.ones(n, dtype=torch.bool))


@pytest.mark.parametrize("n_samples", [1, 16, 33])
def test_every_sample_in_its_bin_and_bins_cover_the_interval(rng, n_samples):
    rays = _rays(rng, 200)
    s = ops.stratified_samples(rays, n_samples, seed=5)
    t = s.t.reshape(200, n_samples)
    L = (rays.far - rays.near)[:, None]
    i = torch.arange(n_samples, dtype=torch.float64)[None]
    lo = rays.near[:, None] + i * L / n_samples
    hi = rays.near[:, None] + (i + 1) * L / n_samples
    assert torch.all(t >= lo - 1e-12) and torch.all(t <= hi + 1e-12)
    delta = s.delta.reshape(200, n_samples)
    torch.testing.assert_close(t[:, 1:] - t[:, :-1], delta[:, :-1])
    torch.testing.assert_close(t[:, 0] + delta.sum(1), rays.far)  # deltas tile [t_0, far]
    torch.testing.assert_close(s.positions, rays.origins.repeat_interleave(n_samples, 0)
                               + s.t[:, None] * rays.dirs.repeat_interleave(n_samples, 0))
    torch.testing.assert_close(s.directions, rays.dirs.repeat_interleave(n_samples, 0))
    # within-bin position is roughly uniform: mean of u near 1/2
    u = ((t - lo) / (hi - lo)).flatten()
    assert abs(u.mean().item() - 0.5) < 0.05 and u.min() < 0.1 and u.max() > 0.9


def test_same_seed_same_samples_other_seed_other_samples(rng):
    rays = _rays(rng, 64, torch.float32)
    a = ops.stratified_samples(rays, 32, seed=11).t
    b = ops.stratified_samples(rays, 32, seed=11).t
    c = ops.stratified_samples(rays, 32, seed=12).t
    assert torch.equal(a, b)
    assert not torch.allclose(a, c)


def test_no_jitter_gives_bin_centres(rng):
    rays = _rays(rng, 10)
    s = ops.stratified_samples(rays, 8, jitter=False)
    i = torch.arange(8, dtype=torch.float64)[None]
    expected = rays.near[:, None] + (i + 0.5) * (rays.far - rays.near)[:, None] / 8
    torch.testing.assert_close(s.t.reshape(10, 8), expected)
