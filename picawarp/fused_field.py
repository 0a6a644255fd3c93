"""The field's MLP as fused Warp tile kernels (``kernels/mlp.py``), bridged to torch.

Through torch each layer of the MLP is a GEMM that writes its activations to global memory and
reads them back, and its backward is three more passes over them. The fused kernels keep each
block's activations in shared memory from the encoding to the heads; same function, same
rounding points as autocast's bfloat16 layers (operands rounded to bfloat16, float32
accumulation, bias and activation before the rounding).

- :func:`fused_sigma`: a no-grad density pass (early termination, grid updates): one kernel.
- :func:`fused_forward`: (sigma, rgb) for training, a ``torch.autograd.Function``: the forward
  kernels (position branch, colour head) store each layer's output; the backward kernels walk
  the layers back to the gradient at each layer's pre-activation, and each weight's gradient is
  then one GEMM of that gradient with the layer's input over all points (batched over the
  hidden layers).

The weights are packed for the kernels on every call (a few small copies), so that a CUDA graph
that captured a call reads the current weights on every replay. The points and directions get
no gradient (training never asks for one; stage 2's derivatives of sigma keep torch's layers).
"""

from __future__ import annotations

import torch
import warp as wp

from . import bridge
from .kernels import mlp as mlp_kernels

_WARP_DTYPES = {torch.float64: wp.float64, torch.float32: wp.float32, torch.bfloat16: wp.bfloat16}
HEAD_ROWS = mlp_kernels.HEAD_ROWS

# blocks of the kernels for 2-byte (bf16) operands: (points, threads) a block
# (benchmarks/mlp_step.py sweeps them)
BLOCK = (mlp_kernels.POINTS, mlp_kernels.THREADS)


def block_for(dtype: torch.dtype) -> tuple:
    """The block for operands of ``dtype``: BLOCK for bf16; half its points for 4- and 8-byte
    operands, whose tiles are twice as large (at 64 points the float32 colour kernel needs
    249 KB of shared memory on an H100, over the 227 KB a block may have)."""
    points, threads = BLOCK
    return (points, threads) if dtype.itemsize <= 2 else (max(points // 2, 16), threads)


def accumulator(dtype: torch.dtype) -> torch.dtype:
    return torch.float64 if dtype == torch.float64 else torch.float32


def mlp_shape(field) -> mlp_kernels.MLPShape:
    c = field.config
    return mlp_kernels.MLPShape(width=c.width, enc=mlp_kernels.encoded_rows(c.pos_freqs),
                                enc_dir=mlp_kernels.encoded_rows(c.dir_freqs), depth=c.depth,
                                skip_at=field.skip_at, color_width=field.color_layer.out_features)


def _padded(w: torch.Tensor, rows: int = None, cols: int = None) -> torch.Tensor:
    """w (r, k) with zero rows and columns appended up to (rows, cols)."""
    return torch.nn.functional.pad(w, (0, (cols or w.shape[1]) - w.shape[1],
                                       0, (rows or w.shape[0]) - w.shape[0]))


def packed_weights(field, dtype: torch.dtype) -> dict:
    """The field's weights as the kernels take them (see ``kernels.mlp.mlp_kernels``)."""
    shape, layers = mlp_shape(field), field.position_layers
    width, acc = shape.width, accumulator(dtype)

    def weight(w, rows=None, cols=None):
        return _padded(w, rows, cols).to(dtype).contiguous()

    def bias(b, rows=None):
        return _padded(b.reshape(-1, 1), rows).to(acc).contiguous()

    color_w = field.color_layer.weight
    return {
        "w_first": weight(layers[0].weight, cols=shape.enc),
        "w_hidden": torch.stack([layer.weight[:, :width] for layer in layers[1:]]).to(dtype).contiguous(),
        "w_skip": weight(layers[field.skip_at].weight[:, width:], cols=shape.enc),
        "biases": torch.stack([layer.bias for layer in layers]).to(acc).unsqueeze(-1).contiguous(),
        "w_head": weight(field.sigma_head.weight, rows=HEAD_ROWS),
        "b_head": bias(field.sigma_head.bias, rows=HEAD_ROWS),
        "w_feature": weight(field.feature_head.weight), "b_feature": bias(field.feature_head.bias),
        "w_color": weight(color_w[:, :width]),
        "w_color_dir": weight(color_w[:, width:], cols=shape.enc_dir),
        "b_color": bias(field.color_layer.bias),
        "w_rgb": weight(field.rgb_head.weight, rows=HEAD_ROWS),
        "b_rgb": bias(field.rgb_head.bias, rows=HEAD_ROWS),
    }


POSITION_WEIGHTS = ("w_first", "w_hidden", "w_skip", "biases", "w_head", "b_head")
COLOR_WEIGHTS = ("w_feature", "b_feature", "w_color", "w_color_dir", "b_color", "w_rgb", "b_rgb")
COLOR_BACKWARD_WEIGHTS = ("w_head", "w_feature", "w_color", "w_rgb")


def kernels_for(field, dtype: torch.dtype, points: int = None):
    """The kernels (``kernels.mlp.mlp_kernels``) of this field's shape, operands in ``dtype``."""
    return mlp_kernels.mlp_kernels(_WARP_DTYPES[dtype], mlp_shape(field), points or BLOCK[0])


def padded_count(n: int, points: int) -> int:
    return max(points, -(-n // points) * points)


def encode(kernels, p: torch.Tensor, scale: float, n_freqs: int, rows: int, columns: int,
           dtype: torch.dtype, n_valid: torch.Tensor) -> torch.Tensor:
    """gamma(p / scale) of the first n_valid[0] points p (N, 3): (rows, columns) feature-major,
    zero-padded."""
    acc = accumulator(dtype)
    out = torch.zeros(rows, columns, dtype=dtype, device=p.device)
    bridge.launch(kernels.encode, p.shape[0],
                  [bridge.launch_arg(p.to(acc), dtype=wp.types.vector(3, _WARP_DTYPES[acc])),
                   scale, n_freqs, bridge.launch_arg(n_valid), bridge.launch_arg(out)], like=p)
    return out


def valid_count(n_valid, n: int, device) -> torch.Tensor:
    """(1,) int32 on the device: ``n_valid`` (a device tensor of one element) or n."""
    if n_valid is None:
        return torch.full((1,), n, dtype=torch.int32, device=device)
    return n_valid.reshape(1).to(torch.int32)


def _unused(ndim: int, dtype, device) -> torch.Tensor:
    """A placeholder for an output array the launch does not write."""
    return torch.empty((1,) * ndim, dtype=dtype, device=device)


@torch.no_grad()
def raw_density(field, x: torch.Tensor, dtype: torch.dtype = torch.bfloat16,
                points: int = mlp_kernels.POINTS, threads: int = mlp_kernels.THREADS,
                n_valid: torch.Tensor = None) -> torch.Tensor:
    """The pre-activation of sigma at points x (N, 3), with the kernel's operands in ``dtype``
    (bfloat16; float32 or float64 with x of that type, for tests), blocks of ``threads``
    threads taking ``points`` points each. Returns (N,), x's dtype.

    ``n_valid``: a device tensor holding how many of the points are in use (a sample buffer's
    count): whole blocks past it are skipped (their rows are 0), and the rows past it in the
    last block mean nothing."""
    shape, c = mlp_shape(field), field.config
    kernels = kernels_for(field, dtype, points)
    n, acc = x.shape[0], accumulator(dtype)
    columns = padded_count(n, points)
    count = valid_count(n_valid, n, x.device)
    enc = encode(kernels, x, c.scene_scale, c.pos_freqs, shape.enc, columns, dtype, count)
    raw = torch.zeros(HEAD_ROWS, columns, dtype=acc, device=x.device)
    w = packed_weights(field, dtype)
    view = bridge.launch_arg
    bridge.launch_tiled(kernels.position_forward, columns // points, threads,
                        [view(enc)] + [view(w[k]) for k in POSITION_WEIGHTS]
                        + [c.depth, 0, view(count), view(raw), view(_unused(3, dtype, x.device))],
                        like=x)
    return raw[0, :n].to(x.dtype)


def operand_dtype(x: torch.Tensor) -> torch.dtype:
    """The kernels' operand type for points x: autocast's (bfloat16) where it is on, else x's."""
    kind = x.device.type
    return torch.get_autocast_dtype(kind) if torch.is_autocast_enabled(kind) else x.dtype


def fused_sigma(field, x: torch.Tensor, n_valid: torch.Tensor = None) -> torch.Tensor:
    """sigma(x) of ``field`` at points x (..., 3) in one kernel (no grad), operands in
    :func:`operand_dtype`; ``n_valid`` as in :func:`raw_density`."""
    raw = raw_density(field, x.reshape(-1, 3), operand_dtype(x),
                       *block_for(operand_dtype(x)), n_valid=n_valid)
    return field.activate_density(raw).reshape(x.shape[:-1])


def _activation_grad(field, raw: torch.Tensor) -> torch.Tensor:
    """d sigma / d raw of the field's density activation."""
    if field.config.density_activation == "softplus":
        return torch.sigmoid(raw)
    return (raw > 0).to(raw.dtype)


def _sum(g: torch.Tensor, dim: int) -> torch.Tensor:
    return torch.sum(g, dim, dtype=torch.float32 if g.dtype == torch.bfloat16 else g.dtype)


class _FusedMLP(torch.autograd.Function):
    """(sigma, rgb) of the field at x, d through the fused kernels; gradients for its parameters."""

    @staticmethod
    def forward(ctx, field, dtype, block, x, d, *params):
        shape, c = mlp_shape(field), field.config
        points, threads = block
        kernels = kernels_for(field, dtype, points)
        n, acc, dev = x.shape[0], accumulator(dtype), x.device
        columns = padded_count(n, points)
        count = valid_count(None, n, dev)
        enc = encode(kernels, x, c.scene_scale, c.pos_freqs, shape.enc, columns, dtype, count)
        enc_dir = encode(kernels, d, 1.0, c.dir_freqs, shape.enc_dir, columns, dtype, count)
        w = packed_weights(field, dtype)
        raw = torch.empty(HEAD_ROWS, columns, dtype=acc, device=dev)
        rgb = torch.empty(HEAD_ROWS, columns, dtype=acc, device=dev)
        acts = torch.empty(shape.depth, shape.width, columns, dtype=dtype, device=dev)
        feature = torch.empty(shape.width, columns, dtype=dtype, device=dev)
        color = torch.empty(shape.color_width, columns, dtype=dtype, device=dev)
        view = bridge.launch_arg
        blocks = columns // points
        bridge.launch_tiled(kernels.position_forward, blocks, threads,
                            [view(enc)] + [view(w[k]) for k in POSITION_WEIGHTS]
                            + [c.depth, 1, view(count), view(raw), view(acts)], like=x)
        bridge.launch_tiled(kernels.color_forward, blocks, threads,
                            [view(acts), view(enc_dir)] + [view(w[k]) for k in COLOR_WEIGHTS]
                            + [c.depth, view(rgb), view(feature), view(color)], like=x)
        ctx.save_for_backward(enc, enc_dir, acts, feature, color, raw, rgb, w["w_hidden"],
                              *[w[k] for k in COLOR_BACKWARD_WEIGHTS])
        ctx.field, ctx.dtype, ctx.block, ctx.n, ctx.kernels = field, dtype, block, n, kernels
        sigma = field.activate_density(raw[0, :n])
        return sigma.to(x.dtype), rgb[:3, :n].t().to(x.dtype).contiguous()

    @staticmethod
    def backward(ctx, g_sigma, g_rgb):
        enc, enc_dir, acts, feature, color, raw, rgb, w_hidden, *color_weights = ctx.saved_tensors
        field, dtype, n, (points, threads) = ctx.field, ctx.dtype, ctx.n, ctx.block
        shape, columns, dev = mlp_shape(field), acts.shape[-1], acts.device
        # gradients at the heads' pre-activations (zero in the padding columns)
        g_head = torch.zeros(HEAD_ROWS, columns, dtype=dtype, device=dev)
        g_head[0, :n] = g_sigma.to(raw.dtype) * _activation_grad(field, raw[0, :n])
        s = rgb[:3, :n]
        g_rgb_pre = torch.zeros(HEAD_ROWS, columns, dtype=dtype, device=dev)
        g_rgb_pre[:3, :n] = g_rgb.t().to(s.dtype) * s * (1 - s)
        g_acts = torch.empty_like(acts)
        g_feature, g_top = torch.empty_like(feature), torch.empty_like(feature)
        g_color = torch.empty_like(color)
        view = bridge.launch_arg
        blocks = columns // points
        bridge.launch_tiled(ctx.kernels.color_backward, blocks, threads,
                            [view(g_head), view(g_rgb_pre), view(color)]
                            + [view(w) for w in color_weights]
                            + [view(g_color), view(g_feature), view(g_top)], like=acts)
        bridge.launch_tiled(ctx.kernels.position_backward, blocks, threads,
                            [view(g_top), view(acts), view(w_hidden), shape.depth, view(g_acts)],
                            like=acts)
        grads = _weight_grads(field, shape, enc, enc_dir, acts, feature, color, g_head, g_rgb_pre,
                              g_acts, g_feature, g_color)
        params = [grads[name].to(p.dtype) for name, p in field.named_parameters()]
        return (None, None, None, None, None, *params)


def _weight_grads(field, shape, enc, enc_dir, acts, feature, color, g_head, g_rgb, g_acts,
                  g_feature, g_color) -> dict:
    """dL/dW = g x^T and dL/db = sum g over all points, each layer's g its pre-activation's
    gradient and x its input (feature-major, so both are one GEMM over the point axis)."""
    skip, c = field.skip_at, field.config
    enc_true, dir_true = 3 * (1 + 2 * c.pos_freqs), 3 * (1 + 2 * c.dir_freqs)
    h_last = acts[-1]
    hidden = torch.bmm(g_acts[1:], acts[:-1].transpose(1, 2))  # layers 1 .. depth-1, on h
    biases = _sum(g_acts, 2)  # (depth, width)
    grads = {}
    for layer in range(shape.depth):
        if layer == 0:
            w = (g_acts[0] @ enc.t())[:, :enc_true]
        elif layer == skip:
            w = torch.cat([hidden[layer - 1], (g_acts[layer] @ enc.t())[:, :enc_true]], 1)
        else:
            w = hidden[layer - 1]
        grads[f"position_layers.{layer}.weight"] = w
        grads[f"position_layers.{layer}.bias"] = biases[layer]
    grads["sigma_head.weight"] = g_head[:1] @ h_last.t()
    grads["sigma_head.bias"] = _sum(g_head[:1], 1)
    grads["feature_head.weight"] = g_feature @ h_last.t()
    grads["feature_head.bias"] = _sum(g_feature, 1)
    grads["color_layer.weight"] = torch.cat([g_color @ feature.t(),
                                             (g_color @ enc_dir.t())[:, :dir_true]], 1)
    grads["color_layer.bias"] = _sum(g_color, 1)
    grads["rgb_head.weight"] = g_rgb[:3] @ color.t()
    grads["rgb_head.bias"] = _sum(g_rgb[:3], 1)
    return grads


def fused_forward(field, x: torch.Tensor, d: torch.Tensor, dtype: torch.dtype = None,
                  block=None):
    """(sigma (N,), rgb (N, 3)) of ``field`` at points x (N, 3) seen along d (N, 3), through the
    fused kernels with operands in ``dtype`` (default :func:`operand_dtype`); differentiable in
    the field's parameters."""
    dtype = dtype or operand_dtype(x)
    return _FusedMLP.apply(field, dtype, tuple(block or block_for(dtype)), x.detach(),
                           d.detach(), *field.parameters())
