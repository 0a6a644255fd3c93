"""Warp kernels of picawarp: Warp only, no torch. One module per formula, its formula in the
module's opening comment; ``picawarp.warp_ops`` launches them."""
