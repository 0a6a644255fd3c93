"""Helpers to declare one Warp kernel source for float32 (training) and float64 (tests)."""

import warp as wp

FLOAT_TYPES = (wp.float32, wp.float64)


def overload_floats(kernel, signature):
    """Declare ``kernel`` for float32 and float64.

    ``signature(T)`` returns the argument-name -> Warp type mapping for scalar type ``T``.
    All overloads are declared at import, before any launch, so a module compiles once.
    They are kept as ``kernel.float_overloads[T]``: launching one directly skips Warp's type
    inference from the arguments (which bare ctype arguments can't give).
    """
    kernel.float_overloads = {T: wp.overload(kernel, signature(T)) for T in FLOAT_TYPES}
    return kernel
