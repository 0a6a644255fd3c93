"""The training pixels' samplers: the error map's draw probabilities and importance weights
against a float64 reference, its unbiasedness, and its running update."""

import pytest
import torch

from picawarp.pixels import ErrorMapPixels, UniformPixels


def reference_pixel_probabilities(hit, height, width, tiles, error, uniform):
    """p(pixel) of each hit pixel in float64, from the formula, one pixel at a time."""
    ty, tx = min(tiles, height), min(tiles, width)
    tile_of = []
    for f in hit.tolist():
        image, rest = divmod(f, height * width)
        row, col = divmod(rest, width)
        tile_of.append((image * ty + row * ty // height) * tx + col * tx // width)
    tile_of = torch.tensor(tile_of)
    count = torch.bincount(tile_of, minlength=error.numel()).double()
    e = error.double()
    mass = (count * e.sqrt()).sum()
    n = len(hit)
    return uniform / n + (1 - uniform) * e[tile_of].sqrt() / mass, tile_of


def random_hit_pixels(rng, images=3, height=10, width=14, keep=0.6):
    flat = torch.arange(images * height * width)
    return flat[torch.rand(flat.numel(), generator=rng) < keep]


def test_error_map_draws_with_the_formulas_probabilities_and_weights(rng):
    height, width, tiles = 10, 14, 4
    hit = random_hit_pixels(rng, height=height, width=width)
    sampler = ErrorMapPixels(hit, height, width, tiles=tiles, uniform=0.3)
    sampler.error = torch.rand(sampler.error.shape, generator=rng) ** 3  # uneven errors
    p_ref, _ = reference_pixel_probabilities(hit, height, width, tiles, sampler.error, 0.3)
    assert abs(float(p_ref.sum()) - 1) < 1e-12
    n = 400_000
    pixels, weights = sampler.draw(n, torch.Generator().manual_seed(1))
    assert set(pixels.tolist()) <= set(hit.tolist())
    # each pixel's weight is 1 / (N p) of its own probability
    lookup = {f: i for i, f in enumerate(hit.tolist())}
    index = torch.tensor([lookup[f] for f in pixels.tolist()])
    torch.testing.assert_close(weights.double(), 1 / (len(hit) * p_ref[index]), rtol=1e-5, atol=0)
    # and pixels come as often as p says: within 5 standard deviations for every pixel
    freq = torch.bincount(index, minlength=len(hit)).double() / n
    sd = (p_ref * (1 - p_ref) / n).sqrt()
    assert ((freq - p_ref).abs() <= 5 * sd + 1e-9).all()
    assert weights.max() <= 1 / 0.3 + 1e-5


def test_error_map_weighted_mean_estimates_the_mean_over_all_pixels(rng):
    """sum w e / sum w over importance draws -> the plain mean of e over the hit pixels, while
    the unweighted mean of the same draws is biased toward the high errors."""
    height, width = 16, 16
    hit = random_hit_pixels(rng, images=2, height=height, width=width, keep=0.8)
    per_pixel = torch.rand(len(hit), generator=rng, dtype=torch.float64) ** 4
    sampler = ErrorMapPixels(hit, height, width, tiles=8, uniform=0.5)
    sampler.error = torch.rand(sampler.error.shape, generator=rng)
    pixels, weights = sampler.draw(300_000, torch.Generator().manual_seed(2))
    lookup = {f: i for i, f in enumerate(hit.tolist())}
    e = per_pixel[torch.tensor([lookup[f] for f in pixels.tolist()])]
    weighted = float((weights.double() * e).sum() / weights.double().sum())
    truth = float(per_pixel.mean())
    assert abs(weighted - truth) < 0.01 * truth + 2e-4
    assert abs(float(e.mean()) - truth) > 3 * abs(weighted - truth)  # the weights matter


def test_error_map_record_replaces_then_blends_each_visited_tiles_mean():
    height = width = 4
    hit = torch.arange(2 * height * width)  # two images, 2x2 tiles of 2x2 pixels each
    sampler = ErrorMapPixels(hit, height, width, tiles=2, uniform=0.5, rate=0.25)
    assert sampler.error.shape == (8,) and torch.equal(sampler.count, torch.full((8,), 4.0))
    sampler._last_tiles = torch.tensor([0, 0, 3, 5, 5])
    sampler.record(torch.tensor([0.2, 0.4, 0.9, 0.1, 0.7]),
                   valid=torch.tensor([True, True, True, True, False]))
    expected = torch.ones(8)
    expected[0], expected[3], expected[5] = 0.3, 0.9, 0.1  # first visits: the means replace 1
    torch.testing.assert_close(sampler.error, expected)
    sampler._last_tiles = torch.tensor([0, 7])
    sampler.record(torch.tensor([0.7, 0.05]))
    expected[0] = 0.75 * 0.3 + 0.25 * 0.7  # blended
    expected[7] = 0.05
    torch.testing.assert_close(sampler.error, expected)
    assert sampler.seen.tolist() == [True, False, False, True, False, True, False, True]
    sampler.record(torch.tensor([1.0]))  # no draw since the last record: nothing to do
    torch.testing.assert_close(sampler.error, expected)


def test_error_map_tiles_follow_rows_and_columns():
    """In 8x8 images split into 4x4 tiles (2x2 pixels), pixel (image 1, row 5, col 2) is in tile
    16 + 2 * 4 + 1 = 25; a draw from a map where only that tile has an error mostly picks it."""
    height = width = 8
    hit = torch.arange(2 * height * width)
    sampler = ErrorMapPixels(hit, height, width, tiles=4, uniform=0.01)
    assert sampler.error.shape == (2 * 4 * 4,)
    sampler.error = torch.zeros_like(sampler.error)
    sampler.error[25] = 1.0
    pixels, _ = sampler.draw(2000, torch.Generator().manual_seed(0))
    rows, cols = (pixels % (height * width)) // width, pixels % width
    in_tile = (pixels // (height * width) == 1) & (rows // 2 == 2) & (cols // 2 == 1)
    assert in_tile.float().mean() > 0.95
    assert len(set(pixels[in_tile].tolist())) == 4  # all four of its pixels


def test_uniform_pixels_draw_hit_pixels_with_weight_one(rng):
    hit = random_hit_pixels(rng)
    pixels, weights = UniformPixels(hit).draw(5000, torch.Generator().manual_seed(0))
    assert weights is None and set(pixels.tolist()) <= set(hit.tolist())
    assert len(set(pixels.tolist())) > 0.9 * len(hit)


def test_error_map_rejects_a_uniform_share_outside_0_1():
    with pytest.raises(ValueError, match="uniform share"):
        ErrorMapPixels(torch.arange(10), 2, 5, uniform=0.0)
