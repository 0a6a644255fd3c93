"""Helpers to declare one Warp kernel source for float32 (training) and float64 (tests)."""

import inspect
from typing import Any

import warp as wp

FLOAT_TYPES = (wp.float32, wp.float64)
_ARRAY = type(wp.array(dtype=float))


def float_signature(kernel, T, dtypes=None) -> dict:
    """The kernel's own annotations with scalar type ``T`` for ``Any``: an ``Any`` argument
    becomes ``T``, an array of ``Any`` an array of ``T`` with the same dimensions, everything
    else stays. ``dtypes(T)`` names the arrays of ``Any`` whose elements are not the scalar but
    a vector or matrix of ``T``, and gives that element type."""
    special = dtypes(T) if dtypes else {}
    signature = {}
    for name, parameter in inspect.signature(kernel.func).parameters.items():
        a = parameter.annotation
        if a is Any:
            a = T
        elif isinstance(a, _ARRAY) and a.dtype is Any:
            a = wp.array(dtype=special.get(name, T), ndim=a.ndim)
        signature[name] = a
    return signature


def overload_floats(kernel, dtypes=None):
    """Declare ``kernel`` for float32 and float64, its signature from its own annotations
    (:func:`float_signature`).

    All overloads are declared at import, before any launch, so a module compiles once.
    They are kept as ``kernel.float_overloads[T]``: launching one directly skips Warp's type
    inference from the arguments (which bare ctype arguments can't give).
    """
    kernel.float_overloads = {T: wp.overload(kernel, float_signature(kernel, T, dtypes))
                              for T in FLOAT_TYPES}
    return kernel
