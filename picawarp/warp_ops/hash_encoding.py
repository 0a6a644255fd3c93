"""The hash encoding (``kernels/hash_encoding.py``) as a torch function with autograd.

:class:`HashLevels` lays out instant-NGP's L levels in one table: resolutions
N_l = floor(N_min b^l) with b = exp((ln N_max - ln N_min) / (L - 1)), each level T_l rows,
T_l = min(2^log2_size, (N_l + 1)^3 rounded up to a multiple of 8), dense where the level's
corners fit (so a hashed level's T_l is always the power of 2 the kernels' hash assumes).
:func:`hash_encode` (points in [0, 1]^3, the table) -> (N, L F) features; its backward scatters into the table (atomic adds) and, where the points require it, gives the
gradient with respect to the points (first order: the derivative of that gradient is not
provided, so a double backward through the encoding raises).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch.autograd.function import once_differentiable

from picawarp.kernels import hash_encoding as kernels
from picawarp.warp_ops import bridge

view = bridge.launch_arg


@dataclass(frozen=True)
class HashLevels:
    resolutions: tuple  # N_l
    offsets: tuple  # first table row of level l
    sizes: tuple  # T_l
    dense: tuple  # 1 where level l stores every corner, 0 where it hashes

    def __post_init__(self):
        for size, dense in zip(self.sizes, self.dense):
            if not dense and size & (size - 1):
                raise ValueError(f"a hashed level has {size} rows: it needs a power of 2")

    @classmethod
    def make(cls, n_levels: int, log2_size: int, min_res: int, max_res: int) -> "HashLevels":
        if n_levels < 1 or min_res < 1 or max_res < min_res:
            raise ValueError("hash levels need n_levels >= 1 and 1 <= min_res <= max_res")
        growth = math.exp((math.log(max_res) - math.log(min_res)) / max(n_levels - 1, 1))
        resolutions, offsets, sizes, dense = [], [], [], []
        row = 0
        for level in range(n_levels):
            res = int(math.floor(min_res * growth ** level + 1e-9))
            corners = (res + 1) ** 3
            size = min(1 << log2_size, -(-corners // 8) * 8)
            resolutions.append(res)
            offsets.append(row)
            sizes.append(size)
            dense.append(1 if corners <= size else 0)
            row += size
        if row >= 2 ** 31:
            raise ValueError(f"a hash table of {row} rows is too large")
        return cls(tuple(resolutions), tuple(offsets), tuple(sizes), tuple(dense))

    @property
    def rows(self) -> int:
        return self.offsets[-1] + self.sizes[-1]

    def __len__(self) -> int:
        return len(self.resolutions)

    def tensors(self, device) -> tuple:
        """(resolutions, offsets, sizes, dense) as int32 tensors on ``device`` (made once per
        device)."""
        cache = self.__dict__.setdefault("_tensors", {})
        key = str(device)
        if key not in cache:
            cache[key] = tuple(torch.tensor(v, dtype=torch.int32, device=device)
                               for v in (self.resolutions, self.offsets, self.sizes, self.dense))
        return cache[key]


def _kernel(kernel, table: torch.Tensor):
    return kernel.overloads_by[(bridge.WARP_FLOATS[table.dtype], table.shape[1])]


def _rows(t: torch.Tensor, n_features: int):
    """A view of t (..., k F) as an array of (..., k) F-vectors."""
    wp_type = kernels.feature_type(bridge.WARP_FLOATS[t.dtype], n_features)
    return view(t.reshape(*t.shape[:-1], -1, n_features), dtype=wp_type)


def table_gradient(u, grad_out, levels: HashLevels, n_features: int, skip_zero: bool = True):
    """d Loss / d theta (rows, F) from d Loss / d y (N, L F) of points u (N, 3), by atomic adds;
    ``skip_zero``: points whose gradient at a level is 0 add nothing there."""
    grad_table = grad_out.new_zeros(levels.rows, n_features)
    bridge.launch(_kernel(kernels.hash_encode_table_grad, grad_table), (len(levels), u.shape[0]),
                  [view(u), *map(view, levels.tensors(u.device)), _rows(grad_out, n_features),
                   _rows(grad_table, n_features), int(skip_zero)], grad_table)
    return grad_table


class _HashEncode(torch.autograd.Function):
    @staticmethod
    def forward(ctx, u, table, levels: HashLevels):
        u, table = u.detach().contiguous(), table.detach().contiguous()
        n_features = table.shape[1]
        layout = levels.tensors(u.device)
        out = torch.empty(u.shape[0], len(levels) * n_features, dtype=table.dtype,
                          device=u.device)
        bridge.launch(_kernel(kernels.hash_encode, table), (len(levels), u.shape[0]),
                      [view(u), *map(view, layout), _rows(table, n_features),
                       _rows(out, n_features)], table)
        ctx.levels = levels
        ctx.save_for_backward(u, table)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):
        u, table = ctx.saved_tensors
        levels, n_features = ctx.levels, table.shape[1]
        layout = levels.tensors(u.device)
        grad_out = grad_out.to(table.dtype).contiguous()
        grad_u = grad_table = None
        if ctx.needs_input_grad[1]:
            grad_table = table_gradient(u, grad_out, levels, n_features)
        if ctx.needs_input_grad[0]:
            grad_u = torch.empty_like(u)
            bridge.launch(_kernel(kernels.hash_encode_point_grad, table), u.shape[0],
                          [view(u), *map(view, layout), _rows(table, n_features),
                           _rows(grad_out, n_features), view(grad_u)], table)
        return grad_u, grad_table, None


def hash_encode(u: torch.Tensor, table: torch.Tensor, levels: HashLevels) -> torch.Tensor:
    """y(u): (N, L F) features of points u (N, 3) in [0, 1]^3 (clamped onto it) from ``table``
    (rows, F), laid out by ``levels``; u and table of one float dtype (float32 or float64),
    F one of ``kernels.hash_encoding.FEATURE_COUNTS``."""
    if table.shape[0] != levels.rows:
        raise ValueError(f"the table has {table.shape[0]} rows, the levels need {levels.rows}")
    if table.shape[1] not in kernels.FEATURE_COUNTS:
        raise ValueError(f"{table.shape[1]} features per level: the encoding has "
                         f"{', '.join(map(str, kernels.FEATURE_COUNTS))}")
    if u.shape[0] == 0:
        return u.new_zeros(0, len(levels) * table.shape[1]) + table.sum() * 0
    return _HashEncode.apply(u.to(table.dtype), table, levels)
