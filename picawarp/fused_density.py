"""The field's density, sigma(x), as one fused Warp kernel (``kernels/mlp.py``).

A no-grad density pass (early termination, occupancy-grid updates) evaluates the position branch
on up to a million points a step. Through torch each layer is a GEMM that writes its activations
to global memory and reads them back; the fused kernel keeps each block's activations in shared
memory from the encoding to sigma. Same function, same rounding points as autocast's bfloat16
layers (operands rounded to bfloat16, float32 accumulation, bias and ReLU before the rounding).

:func:`fused_sigma` packs the field's weights for the kernel on every call (a few small copies,
so that a CUDA graph that captured the call reads the current weights on every replay).
"""

from __future__ import annotations

import torch
import warp as wp

from . import bridge
from .kernels import mlp as mlp_kernels

_WARP_DTYPES = {torch.float64: wp.float64, torch.float32: wp.float32, torch.bfloat16: wp.bfloat16}


def packed_weights(field, dtype: torch.dtype) -> dict:
    """The field's position branch and sigma head as the kernel takes them (see kernels/mlp.py)."""
    layers, width = field.position_layers, field.config.width
    enc = mlp_kernels.encoded_rows(field.config.pos_freqs)
    acc = torch.float64 if dtype == torch.float64 else torch.float32

    def padded(w, cols):  # (width, k) -> (width, cols), zero columns appended
        return torch.nn.functional.pad(w, (0, cols - w.shape[1]))

    hidden = [layer.weight[:, :width] for layer in layers[1:]]  # the skip layer's part on h
    skip = layers[field.skip_at].weight[:, width:]  # and its part on gamma(x)
    head = torch.zeros(mlp_kernels.HEAD_ROWS, width, dtype=dtype, device=field.sigma_head.weight.device)
    head[:1] = field.sigma_head.weight
    head_bias = torch.zeros(mlp_kernels.HEAD_ROWS, 1, dtype=acc, device=head.device)
    head_bias[:1, 0] = field.sigma_head.bias
    return {"w_first": padded(layers[0].weight, enc).to(dtype).contiguous(),
            "w_hidden": torch.stack(hidden).to(dtype).contiguous(),
            "w_skip": padded(skip, enc).to(dtype).contiguous(),
            "biases": torch.stack([layer.bias for layer in layers]).to(acc).unsqueeze(-1).contiguous(),
            "w_head": head, "b_head": head_bias}


@torch.no_grad()
def raw_density(field, x: torch.Tensor, dtype: torch.dtype = torch.bfloat16,
                points: int = mlp_kernels.POINTS, threads: int = mlp_kernels.THREADS) -> torch.Tensor:
    """The pre-activation of sigma at points x (N, 3), with the kernel's operands in ``dtype``
    (bfloat16; float32 or float64 with x of that type, for tests), blocks of ``threads``
    threads taking ``points`` points each. Returns (N,), x's dtype."""
    c = field.config
    n = x.shape[0]
    padded_n = max(points, -(-n // points) * points)
    enc_rows = mlp_kernels.encoded_rows(c.pos_freqs)
    acc = torch.float64 if dtype == torch.float64 else torch.float32
    encode, mlp = mlp_kernels.density_mlp(_WARP_DTYPES[dtype], c.width, enc_rows, c.depth,
                                           field.skip_at, points)
    enc = torch.zeros(enc_rows, padded_n, dtype=dtype, device=x.device)
    raw = torch.empty(mlp_kernels.HEAD_ROWS, padded_n, dtype=acc, device=x.device)
    w = packed_weights(field, dtype)
    view = bridge.launch_arg
    bridge.launch(encode, n, [view(x.to(acc), dtype=wp.types.vector(3, _WARP_DTYPES[acc])),
                              1.0 / c.scene_scale, c.pos_freqs, view(enc)], like=x)
    bridge.launch_tiled(mlp, padded_n // points, threads,
                        [view(enc), view(w["w_first"]), view(w["w_hidden"]), view(w["w_skip"]),
                         view(w["biases"]), view(w["w_head"]), view(w["b_head"]), c.depth, view(raw)],
                        like=x)
    return raw[0, :n].to(x.dtype)


# blocks of the kernel in training: (points, threads) a block (benchmarks/mlp_step.py sweeps them)
BLOCK = (mlp_kernels.POINTS, mlp_kernels.THREADS)


def fused_sigma(field, x: torch.Tensor) -> torch.Tensor:
    """sigma(x) of ``field`` at points x (..., 3) float32, in bfloat16 in one kernel (no grad)."""
    raw = raw_density(field, x.reshape(-1, 3), torch.bfloat16, *BLOCK)
    return field.activate_density(raw).reshape(x.shape[:-1])
