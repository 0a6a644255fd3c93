"""The radiance field F(x, d) -> (sigma, rgb): NeRF's positional encoding and MLP.

    gamma(p) = (p, sin(2^0 pi p), cos(2^0 pi p), ..., sin(2^(L-1) pi p), cos(2^(L-1) pi p))

Position branch: ``depth`` ReLU layers of ``width`` on gamma(x) (10 frequencies), with
gamma(x) concatenated again after the first half (NeRF's skip); then sigma = act(linear) and
a feature. Colour head: feature + gamma(d) (4 frequencies) -> width/2 ReLU -> rgb (sigmoid).
sigma never depends on d; :meth:`RadianceField.sigma` evaluates the position branch alone.

Mixed precision: under :func:`compute_precision` ("bf16") the layers run in bfloat16 (on CPUs
with AMX and on tensor-core GPUs a step is 2-3x faster); the weights, the encoding and the
outputs stay in the dtype of x, so the Warp kernels always see float32. On a GPU in bfloat16 each
hidden layer relu(h W^T + b) is one cuBLASLt GEMM with a ReLU epilogue, its inputs zero-padded
to a multiple of 8 columns (16-byte rows): the same function, a pass less over each activation
(H100, 2^18 samples: training pass 6.14 -> 5.51 ms, density pass 2.44 -> 1.72 ms;
``benchmarks/mlp_step.py``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from torch import nn

from picawarp.kernels.encoding import encoded_size
from picawarp.warp_ops import ops

# Opacity of a ray across the whole scene box (its diagonal) when training starts: the field
# begins nearly transparent, whatever the box. A start much denser than the scene (a box of
# mostly empty space seen on a plain background) makes every ray's first gradient say "less
# density" at once, and Adam's equal-sized steps on all weights then drive the raw density far
# below zero within a few steps, where neither ReLU nor softplus passes a gradient back: the
# empty field, for good.
INITIAL_BOX_OPACITY = 0.2


def initial_density(box_diagonal: float, opacity: float = INITIAL_BOX_OPACITY) -> float:
    """sigma_0 = -ln(1 - opacity) / diagonal: the density at which a ray across the whole box
    (length ``box_diagonal``) is ``opacity`` opaque."""
    return -math.log1p(-opacity) / box_diagonal


@dataclass
class FieldConfig:
    width: int = 128  # hidden units per layer
    depth: int = 8  # layers of the position branch (the skip enters after depth // 2)
    pos_freqs: int = 10  # encoding frequencies of x
    dir_freqs: int = 4  # encoding frequencies of d
    density_activation: str = "relu"  # relu (NeRF) or softplus (smooth gradients)
    scene_scale: float = 1.0  # x is divided by this before the encoding (maps the box into ~[-1, 1])
    initial_sigma: float = 0.5  # the density everywhere at initialization (:func:`initial_density`)

    def to_dict(self) -> dict:
        return asdict(self)


PRECISIONS = ("fp32", "bf16")


def bf16_is_fast(device: torch.device) -> bool:
    """Whether bfloat16 matmuls have hardware support here (AMX / AVX512-BF16, or CUDA sm80+)."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    checks = ("_is_amx_tile_supported", "_is_avx512_bf16_supported")  # private, torch >= 2.3
    return any(getattr(torch.cpu, name, lambda: False)() for name in checks)


def resolve_precision(name: str, device: torch.device) -> str:
    """"auto" -> "bf16" where bfloat16 is fast on ``device``, else "fp32"."""
    if name == "auto":
        return "bf16" if bf16_is_fast(device) else "fp32"
    if name not in PRECISIONS:
        raise ValueError(f"unknown precision {name!r}")
    return name


def compute_precision(device: torch.device, precision: str):
    """Context in which field evaluations run at ``precision`` ("fp32" or "bf16", autocast).

    Without autocast's weight-cast cache: CUDA graphs (``picawarp.graphs``) can't capture it, and
    each weight is cast once per pass anyway."""
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16",
                          cache_enabled=False)


# oneDNN builds its bfloat16 CPU kernels for each batch shape: with the occupancy sampler's
# batch size changing every step that cost 40 ms a step (of 95). Batches are padded to a
# multiple of this under CPU autocast so that a few shapes recur.
CPU_AUTOCAST_ROWS = 1024


def _rows_multiple(x: torch.Tensor) -> int:
    cpu_autocast = x.device.type == "cpu" and torch.is_autocast_enabled("cpu")
    return CPU_AUTOCAST_ROWS if cpu_autocast else 1


def _pad_rows(t: torch.Tensor, multiple: int) -> torch.Tensor:
    """t (N, C) with zero rows appended up to a multiple of ``multiple``."""
    extra = -t.shape[0] % multiple
    return nn.functional.pad(t, (0, 0, 0, extra)) if extra else t


class _LinearReLU(torch.autograd.Function):
    """y = relu(x W^T + b) in one GEMM (ReLU epilogue). Backward, with g' = g [y > 0]:
    dx = g' W, dW = g'^T x, db = 1^T g' (the column sum as a GEMV: on an H100 torch's bf16
    sum kernel took 146 us over 2^18 x 128, 1.3 of a training step's 8.7 ms of device time)."""

    @staticmethod
    def forward(ctx, x, w, b):
        y = torch._addmm_activation(b, x, w.t())  # relu(b + x w^T), cuBLASLt's fused epilogue
        ctx.save_for_backward(w, y)
        # x unversioned: it may be the gamma(x) columns of the skip's input rows, whose other
        # columns a later layer fills in place (_LinearReLUInto); those columns are never
        # written again (that view is detached: _position_branch says why)
        ctx.x = x
        return y

    @staticmethod
    def backward(ctx, g):
        w, y = ctx.saved_tensors
        return _linear_relu_backward(ctx, g, ctx.x, w, y)


def _linear_relu_backward(ctx, g, x, w, y):
    """(dx, dW, db) of y = relu(x W^T + b) for the output's gradient g."""
    g = torch.ops.aten.threshold_backward(g, y, 0)
    dx = g @ w if ctx.needs_input_grad[0] else None  # not for the encoded sample points
    return dx, g.t() @ x, g.new_ones(g.shape[0]) @ g


class _LinearReLUInto(torch.autograd.Function):
    """rows[:, :n] = relu(x W^T + b) written in place into the first n columns of ``rows``
    (N, C), which is returned: the layer before NeRF's skip writes h straight into the skip's
    input rows [h, gamma(x), 0], whose gamma(x) columns were written once for the first layer,
    instead of a concatenation copying both (2^18 samples: the skip's cat took 0.24 of an H200
    step's 6.1 ms of device time). Backward: that of :class:`_LinearReLU` on the first n
    columns of the rows' gradient; the rows' other columns (gamma of points that need no
    gradient) get none."""

    @staticmethod
    def forward(ctx, x, w, b, rows):
        torch._addmm_activation(b, x, w.t(), out=rows[:, :w.shape[0]])
        ctx.mark_dirty(rows)
        ctx.save_for_backward(w, rows)
        ctx.x = x  # unversioned, as in _LinearReLU
        return rows

    @staticmethod
    def backward(ctx, g_rows):
        w, rows = ctx.saved_tensors
        n = w.shape[0]
        return *_linear_relu_backward(ctx, g_rows[:, :n], ctx.x, w, rows[:, :n]), None


def pad_columns(t: torch.Tensor, multiple: int = 8) -> torch.Tensor:
    """t (..., C) with zero columns appended up to a multiple of ``multiple``."""
    extra = -t.shape[-1] % multiple
    return nn.functional.pad(t, (0, extra)) if extra else t


def _layer_dtype(x: torch.Tensor) -> torch.dtype:
    """The dtype the layers compute in: autocast's where it is on, else x's."""
    kind = x.device.type
    return torch.get_autocast_dtype(kind) if torch.is_autocast_enabled(kind) else x.dtype


def linear_relu(layer: nn.Linear, h: torch.Tensor, fused: bool,
                into: torch.Tensor = None) -> torch.Tensor:
    """relu(layer(h)); h may have zero columns past the layer's inputs (its weight is padded to
    match). ``fused``: as one GEMM with a ReLU epilogue, at autocast's dtype if autocast is on;
    with ``into`` (fused only), written into into's first columns, and ``into`` returned."""
    w = layer.weight
    if h.shape[-1] != w.shape[1]:
        w = nn.functional.pad(w, (0, h.shape[-1] - w.shape[1]))
    if not fused:
        # in place: linear's backward needs its inputs, not its output, and on the CPU a fresh
        # activation buffer a layer costs its page faults (renders 12-22% faster; docs/benchmarks.md)
        return torch.relu_(nn.functional.linear(h, w, layer.bias))
    dtype = _layer_dtype(h)
    with torch.autocast(h.device.type, enabled=False):
        h, w, b = h.to(dtype), w.to(dtype), layer.bias.to(dtype)
        return _LinearReLU.apply(h, w, b) if into is None else _LinearReLUInto.apply(h, w, b, into)


def concat_linear_relu(layer: nn.Linear, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """relu(layer([a, b])) without forming [a, b]: relu(bias + a W_a^T + b W_b^T), the layer's
    weight split by columns (plain layers: the skip and the colour layer; CPU renders at
    400x400 9-10% faster than with the concatenation, docs/benchmarks.md)."""
    w = layer.weight
    out = torch.addmm(layer.bias, a, w[:, :a.shape[-1]].t())
    return torch.relu_(out.addmm_(b.to(out.dtype), w[:, a.shape[-1]:].t().to(out.dtype)))


def _angles(p: torch.Tensor, n_freqs: int) -> torch.Tensor:
    """2^k pi p for k < n_freqs, frequency-major: (..., n_freqs * 3)."""
    freqs = (2.0 ** torch.arange(n_freqs, device=p.device, dtype=p.dtype)) * math.pi
    return (p[..., None, :] * freqs[:, None]).flatten(-2)


def positional_encoding(p: torch.Tensor, n_freqs: int) -> torch.Tensor:
    """gamma(p) of NeRF: p itself, then sin and cos of 2^k pi p for k < n_freqs."""
    if n_freqs == 0:
        return p
    angles = _angles(p, n_freqs)
    return torch.cat([p, torch.sin(angles), torch.cos(angles)], dim=-1)


def write_encoding(out: torch.Tensor, p: torch.Tensor, n_freqs: int) -> None:
    """gamma(p) of points p (N, 3) written in place into ``out`` (N, encoded_size(n_freqs)), a
    view of any dtype: sin and cos go straight to their columns, rounded once to out's dtype.
    No autograd (``out=``), so for inputs that need no gradient: the sampled points and
    directions of a training step. It replaces a float32 concatenation of narrow columns, then a
    pad, then a cast (H100, 2^18 samples: torch's cat kernels took 1.2 of a step's 8.7 ms of
    device time)."""
    out[:, :3] = p
    if n_freqs:
        k = 3 * n_freqs
        angles = _angles(p, n_freqs)
        torch.sin(angles, out=out[:, 3:3 + k])
        torch.cos(angles, out=out[:, 3 + k:3 + 2 * k])


def padded_encoding(p: torch.Tensor, n_freqs: int, dtype: torch.dtype,
                    lead: int = 0, warp: bool = False) -> torch.Tensor:
    """[lead columns (not initialized: the caller fills them), gamma(p), 0] at ``dtype``, the
    row a multiple of 8 columns wide (the fused layers' 16-byte rows); see :func:`write_encoding`.
    ``warp``: in one Warp launch (``ops.write_positional_encoding``) instead of torch's five."""
    cols = lead + encoded_size(n_freqs)
    out = p.new_empty(p.shape[0], cols + (-cols % 8), dtype=dtype)
    if warp:
        ops.write_positional_encoding(out, p, n_freqs, first=lead)
        return out
    write_encoding(out[:, lead:cols], p, n_freqs)
    out[:, cols:].zero_()
    return out


class RadianceField(nn.Module):
    # fused GEMM + ReLU layers with padded inputs: None = on CUDA under autocast (bf16 training
    # and density passes; the float32 derivatives of stage 2 keep the plain layers)
    fused_layers: bool | None = None
    # the fused layers' input rows written by one Warp kernel (True) or by torch (False)
    warp_encoding: bool = False
    # fused, on points that need no gradient: the layer before the skip writes h into the skip's
    # input rows (True) or the skip concatenates [h, gamma(x)] (False; benchmarks' A/B)
    skip_in_place: bool = True

    def __init__(self, config: FieldConfig | None = None):
        super().__init__()
        self.config = c = config or FieldConfig()
        if c.density_activation not in ("relu", "softplus"):
            raise ValueError(f"unknown density activation {c.density_activation!r}")
        pos_dim, dir_dim = encoded_size(c.pos_freqs), encoded_size(c.dir_freqs)
        self.skip_at = c.depth // 2
        layers = []
        for i in range(c.depth):
            fan_in = pos_dim if i == 0 else c.width
            if i == self.skip_at and i > 0:
                fan_in += pos_dim
            layers.append(nn.Linear(fan_in, c.width))
        self.position_layers = nn.ModuleList(layers)
        self.sigma_head = nn.Linear(c.width, 1)
        # Start with a small positive density everywhere (c.initial_sigma, the activation's
        # inverse of it as the bias): with torch's default init the raw density is negative at
        # every point, and a ReLU there never gets a gradient.
        sigma0 = c.initial_sigma
        bias = sigma0 if c.density_activation == "relu" else math.log(math.expm1(sigma0))
        nn.init.constant_(self.sigma_head.bias, bias)
        self.feature_head = nn.Linear(c.width, c.width)
        self.color_layer = nn.Linear(c.width + dir_dim, c.width // 2)
        self.rgb_head = nn.Linear(c.width // 2, 3)

    def _fused(self, x: torch.Tensor) -> bool:
        if self.fused_layers is not None:
            return self.fused_layers
        return x.is_cuda and torch.is_autocast_enabled("cuda")

    def _position_branch(self, x: torch.Tensor, fused: bool) -> torch.Tensor:
        p, n_freqs = x / self.config.scene_scale, self.config.pos_freqs
        skip_rows = None  # the skip layer's input rows [h, gamma(x), 0], filled in place
        if fused and not x.requires_grad and self.skip_in_place:
            # [slot for h, gamma(x), 0] at the layers' dtype, gamma(x) written once: the first
            # layer reads its columns, the layer before the skip writes h into the slot
            lead = self.config.width if self.skip_at > 0 else 0
            skip_rows = padded_encoding(p, n_freqs, _layer_dtype(x), lead=lead,
                                        warp=self.warp_encoding)
            # detached (gamma(x) needs no gradient): a differentiable view would take the rows'
            # grad_fn once h is written into them, and the first layer, which keeps its input,
            # would close a reference cycle that no garbage collection frees (every pass's
            # autograd graph leaked, and tied the parameters to the stream it ran on)
            enc = skip_rows[:, lead:].detach()
        elif fused and not x.requires_grad:  # [gamma(x), 0] at the layers' dtype, written once
            enc = padded_encoding(p, n_freqs, _layer_dtype(x), warp=self.warp_encoding)
        elif fused:  # [gamma(x), 0]: the skip's [h, gamma(x), 0] is padded too
            enc = pad_columns(positional_encoding(p, n_freqs))
        else:
            enc = positional_encoding(p, n_freqs)
        h = enc
        for i, layer in enumerate(self.position_layers):
            skip = i == self.skip_at and i > 0
            if skip_rows is not None and i == self.skip_at - 1:
                h = linear_relu(layer, h, fused, into=skip_rows)
            elif skip and not fused:
                h = concat_linear_relu(layer, h, enc)
            elif skip and skip_rows is None:
                # under autocast h is bfloat16: cast gamma(x) once, or cat promotes to float32
                h = linear_relu(layer, torch.cat([h, enc.to(h.dtype)], dim=-1), fused)
            else:
                h = linear_relu(layer, h, fused)
        return h

    def _density(self, h: torch.Tensor) -> torch.Tensor:
        raw = self.sigma_head(h).squeeze(-1)
        if self.config.density_activation == "softplus":
            return nn.functional.softplus(raw)
        return torch.relu(raw)

    def sigma(self, x: torch.Tensor) -> torch.Tensor:
        """Density at points x (..., 3): the position branch only, never the colour head."""
        shape, multiple, fused = x.shape[:-1], _rows_multiple(x), self._fused(x)
        if multiple > 1:
            n, x = shape.numel(), _pad_rows(x.reshape(-1, 3), multiple)
            return self._density(self._position_branch(x, fused))[:n].to(x.dtype).reshape(shape)
        return self._density(self._position_branch(x, fused)).to(x.dtype)

    def forward(self, x: torch.Tensor, d: torch.Tensor):
        """(sigma (...,), rgb (..., 3)) at points x (..., 3) seen along unit directions d (..., 3)."""
        shape, multiple = x.shape[:-1], _rows_multiple(x)
        if multiple > 1:
            n = shape.numel()
            x, d = (_pad_rows(t.reshape(-1, 3), multiple) for t in (x, d))
            sigma, rgb = self._forward(x, d)
            return sigma[:n].reshape(shape), rgb[:n].reshape(*shape, 3)
        return self._forward(x, d)

    def _forward(self, x: torch.Tensor, d: torch.Tensor):
        fused = self._fused(x)
        h = self._position_branch(x, fused)
        feature = self.feature_head(h)
        if fused:
            color = linear_relu(self.color_layer, self._padded_color_input(feature, d), fused)
        else:
            color = concat_linear_relu(self.color_layer, feature,
                                       positional_encoding(d, self.config.dir_freqs))
        rgb = torch.sigmoid(self.rgb_head(color))
        return self._density(h).to(x.dtype), rgb.to(x.dtype)  # float32 out, even under autocast

    def _padded_color_input(self, feature: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        """[feature, gamma(d), 0] at the fused layers' dtype, 16-byte rows."""
        if not d.requires_grad:  # gamma(d) written in place
            z = padded_encoding(d, self.config.dir_freqs, feature.dtype, lead=feature.shape[-1],
                                warp=self.warp_encoding)
            z[:, :feature.shape[-1]] = feature  # differentiable: the gradient reaches feature
            return z
        gamma_d = positional_encoding(d, self.config.dir_freqs).to(feature.dtype)
        return pad_columns(torch.cat([feature, gamma_d], -1))
