"""Where torch tensors become Warp arrays: initialization, devices, streams, dtypes.

Every torch <-> Warp hand-over goes through :func:`warp_view` (zero-copy ``wp.from_torch``
of a detached, contiguous tensor, so that Warp never allocates or aliases ``.grad``) or, for a
kernel argument, :func:`launch_arg` (the same view as a bare ctype: 4x cheaper on the host,
which matters on a GPU, where a training step is bound by launch overhead), and every launch
goes through :func:`launch`, which runs on torch's current CUDA stream, so that a training step
has no host round trip and no device-wide sync.
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile

import torch
import warp as wp

wp.config.log_level = wp.LOG_WARNING  # set before Warp initializes: its banner is noise in a CLI
_initialized = False


_NO_DRIVER_WARNING = b"Could not find or load the NVIDIA CUDA driver"


def init_warp() -> None:
    """Initialize Warp once, quietly.

    Its banner, and the native warning it prints on every machine without an NVIDIA driver
    (all CPU-only machines), are noise in a CLI whose errors are one line; anything else Warp
    writes to stderr while starting is passed on.
    """
    global _initialized
    if _initialized:
        return
    cache = os.environ.get("PICAWARP_KERNEL_CACHE")
    if cache:
        wp.config.kernel_cache_dir = cache
    with tempfile.TemporaryFile() as captured:
        sys.stderr.flush()
        saved = os.dup(2)
        os.dup2(captured.fileno(), 2)
        try:
            wp.init()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        captured.seek(0)
        for line in captured.read().splitlines(keepends=True):
            if _NO_DRIVER_WARNING not in line:
                sys.stderr.buffer.write(line)
        sys.stderr.flush()
    _initialized = True


def cuda_available() -> bool:
    """True where both torch and Warp see a CUDA device."""
    init_warp()
    return torch.cuda.is_available() and wp.is_cuda_available()


def best_device() -> str:
    return "cuda" if cuda_available() else "cpu"


def device_of(obj) -> torch.device:
    """The torch device ``obj`` lives on: a tensor's; a module's (its first parameter or
    buffer); a module's bound method's (``field.sigma``). Anything else (a plain function: an
    analytic field) computes wherever its inputs are: the CPU."""
    if isinstance(obj, torch.Tensor):
        return obj.device
    module = obj if isinstance(obj, torch.nn.Module) else getattr(obj, "__self__", None)
    if isinstance(module, torch.nn.Module):
        for tensor in (*module.parameters(), *module.buffers()):
            return tensor.device
    return torch.device("cpu")


def warp_device(where) -> str:
    """The Warp device name of a tensor's torch device, or of a torch device."""
    device = where.device if isinstance(where, torch.Tensor) else torch.device(where)
    if device.type == "cuda":
        return f"cuda:{device.index if device.index is not None else torch.cuda.current_device()}"
    return "cpu"


def warp_view(tensor: torch.Tensor, dtype=None) -> wp.array:
    """A zero-copy Warp view of ``tensor``, never tracking grads.

    By default scalar-typed with the tensor's shape; ``dtype=wp.vec3`` views (N, 3) as (N,) vec3.
    """
    init_warp()
    return wp.from_torch(tensor.detach().contiguous(), dtype=dtype, requires_grad=False)


def launch_arg(tensor: torch.Tensor, dtype=None):
    """Zero-copy view of ``tensor`` that only :func:`launch` may take (``return_ctype``)."""
    return wp.from_torch(tensor.detach().contiguous(), dtype=dtype, requires_grad=False,
                         return_ctype=True)


_streams = {}  # (device index, torch stream pointer) -> wp.Stream


def _warp_stream(tensor: torch.Tensor):
    """Warp's handle of torch's current stream on ``tensor``'s device (made once per stream)."""
    torch_stream_now = torch.cuda.current_stream(tensor.device)
    key = (torch_stream_now.device.index, torch_stream_now.cuda_stream)
    stream = _streams.get(key)
    if stream is None:
        stream = _streams[key] = wp.stream_from_torch(torch_stream_now)
    return stream


@contextlib.contextmanager
def torch_stream(tensor: torch.Tensor):
    """Run the enclosed Warp launches on torch's current stream of ``tensor``'s device."""
    if tensor.device.type == "cuda":
        with wp.ScopedStream(_warp_stream(tensor)):
            yield
    else:
        yield


WARP_FLOATS = {torch.float32: wp.float32, torch.float64: wp.float64}  # torch dtype -> Warp's


def launch(kernel, dim, inputs, like: torch.Tensor) -> None:
    """Launch ``kernel`` over ``dim`` threads on the device (and stream) of ``like``; a kernel
    declared for float32 and float64 (``kernels._generic``) runs in the float type of ``like``."""
    if dim == 0:
        return
    overloads = getattr(kernel, "float_overloads", None)
    if overloads is not None:
        kernel = overloads[WARP_FLOATS[like.dtype]]
    if like.device.type == "cuda":
        stream = _warp_stream(like)
        wp.launch(kernel, dim=dim, inputs=inputs, device=stream.device, stream=stream)
    else:
        wp.launch(kernel, dim=dim, inputs=inputs, device="cpu")
