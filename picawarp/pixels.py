"""Which training pixels a batch draws: uniformly, or by importance from an error map.

Uniform (the NeRF default): every pixel whose ray meets the scene box equally often.

Error map (after instant-ngp's, made unbiased): each training image is split into a grid of
tiles, each tile keeps a running mean e_t of the squared error of the rays drawn from it, and a
pixel of tile t is drawn with probability

    p(pixel) = alpha / N + (1 - alpha) sqrt(e_t) / sum_t' n_t' sqrt(e_t')

(N hit pixels in all, n_t in tile t): half uniform, half in proportion to the residual
|r| ~ sqrt(e), the size of a pixel's gradient, which is the variance-minimizing choice for the
mean of the squared errors. Each ray then carries the weight w = 1 / (N p) <= 1 / alpha, so that
sum w e / sum w estimates the same mean squared error over all pixels as uniform draws do, with
less variance where the errors are uneven (silhouettes, fine texture). No host sync: tiles are
drawn by inverse CDF (cumsum + searchsorted) and the map is updated by index_add.
"""

from __future__ import annotations

import torch

PIXEL_SAMPLING = ("uniform", "error")
ERROR_MAP_TILES = 64  # tiles per image side (at most: one pixel a tile in smaller images)
ERROR_MAP_UNIFORM = 0.5  # alpha: the uniform share of the draws
ERROR_MAP_RATE = 0.3  # the running mean's weight of a tile's newest rays


class UniformPixels:
    """Hit pixels drawn uniformly; every ray weighs 1."""

    def __init__(self, hit_pixels: torch.Tensor):
        self.hit_pixels = hit_pixels  # flat indices (image, row, col) of the usable pixels

    def draw(self, n: int, generator: torch.Generator):
        """(flat pixel indices (n,), weights (n,) or None for all ones)."""
        pick = torch.randint(0, self.hit_pixels.shape[0], (n,), device=self.hit_pixels.device,
                             generator=generator)
        return self.hit_pixels[pick], None

    def record(self, error: torch.Tensor, valid: torch.Tensor = None) -> None:
        """The squared error of each ray of the last draw (unused)."""


class ErrorMapPixels:
    """Hit pixels drawn by importance from a per-tile running error (module docstring)."""

    def __init__(self, hit_pixels: torch.Tensor, height: int, width: int,
                 tiles: int = ERROR_MAP_TILES, uniform: float = ERROR_MAP_UNIFORM,
                 rate: float = ERROR_MAP_RATE):
        if not 0.0 < uniform <= 1.0:
            raise ValueError(f"uniform share must be in (0, 1], got {uniform}")
        self.uniform, self.rate = float(uniform), float(rate)
        ty, tx = min(tiles, height), min(tiles, width)
        image = hit_pixels // (height * width)
        rest = hit_pixels % (height * width)
        tile = (image * ty + (rest // width) * ty // height) * tx + (rest % width) * tx // width
        order = torch.argsort(tile)
        self.pixels = hit_pixels[order]  # hit pixels sorted by tile
        self.pixel_tile = tile[order]
        n_tiles = int(tile.max()) + 1 if tile.numel() else 1
        self.count = torch.bincount(self.pixel_tile, minlength=n_tiles).to(torch.float32)
        self.first = torch.cumsum(self.count, 0) - self.count  # each tile's first sorted pixel
        # a tile not yet seen weighs as the largest error (1: colours are in [0, 1]), so that
        # every tile is visited early on; its first rays' error replaces it
        self.error = torch.ones_like(self.count)
        self.seen = torch.zeros_like(self.count, dtype=torch.bool)
        self._last_tiles = None

    @property
    def n_pixels(self) -> int:
        return self.pixels.shape[0]

    def tile_probabilities(self) -> torch.Tensor:
        """P(tile) = alpha n_t / N + (1 - alpha) n_t sqrt(e_t) / sum n sqrt(e)."""
        mass = self.count * self.error.clamp(min=0).sqrt()
        uniform = self.count / self.count.sum()
        return self.uniform * uniform + (1 - self.uniform) * mass / mass.sum().clamp(min=1e-30)

    def draw(self, n: int, generator: torch.Generator):
        """(flat pixel indices (n,), importance weights 1 / (N p) (n,))."""
        prob = self.tile_probabilities()
        cdf = torch.cumsum(prob, 0)
        u = torch.rand(n, device=cdf.device, generator=generator) * cdf[-1]
        tiles = torch.searchsorted(cdf, u).clamp_(max=prob.shape[0] - 1)
        within = torch.rand(n, device=cdf.device, generator=generator) * self.count[tiles]
        index = (self.first[tiles] + within.long().minimum(self.count[tiles].long() - 1)).long()
        self._last_tiles = tiles
        pixel_prob = prob[tiles] / self.count[tiles]
        return self.pixels[index], 1.0 / (self.n_pixels * pixel_prob)

    @torch.no_grad()
    def record(self, error: torch.Tensor, valid: torch.Tensor = None) -> None:
        """Blend the mean squared error of each tile's rays of the last draw (those ``valid``,
        e.g. complete, where given) into its e_t."""
        tiles, self._last_tiles = self._last_tiles, None
        if tiles is None:
            return
        valid = torch.ones_like(error) if valid is None else valid.to(error.dtype)
        total = torch.zeros_like(self.error).index_add_(0, tiles, (error * valid).float())
        hits = torch.zeros_like(self.error).index_add_(0, tiles, valid.float())
        mean = total / hits.clamp(min=1.0)
        blended = torch.where(self.seen, (1 - self.rate) * self.error + self.rate * mean, mean)
        visited = hits > 0
        self.error = torch.where(visited, blended, self.error)
        self.seen |= visited


def make_pixel_sampler(name: str, hit_pixels: torch.Tensor, height: int, width: int):
    if name == "uniform":
        return UniformPixels(hit_pixels)
    if name == "error":
        return ErrorMapPixels(hit_pixels, height, width)
    raise ValueError(f"unknown pixel sampling {name!r}")
