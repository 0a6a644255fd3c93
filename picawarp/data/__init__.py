"""Datasets in and out (NeRF-synthetic), the built-in scene and mesh renders, pictures and cameras."""
