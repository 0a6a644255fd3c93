"""Warp kernels of picawarp: Warp only, no torch. One module per formula.

Installed as ``picawarp.kernels`` (see pyproject's package-dir); the folder stays at the
top of the repository so that the kernels are easy to find.
"""
