"""Helpers to declare one Warp kernel source for float32 (training) and float64 (tests)."""

import warp as wp

FLOAT_TYPES = (wp.float32, wp.float64)


def overload_floats(kernel, signature):
    """Declare ``kernel`` for float32 and float64.

    ``signature(T)`` returns the argument-name -> Warp type mapping for scalar type ``T``.
    All overloads are declared at import, before any launch, so a module compiles once.
    """
    for T in FLOAT_TYPES:
        wp.overload(kernel, signature(T))
    return kernel
