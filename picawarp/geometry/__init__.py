"""Geometry of a trained field: mesh extraction, and the metrics of meshes and images."""
