"""Radiance fields and how they are rendered: the MLP field, samplers, the occupancy grid, volume rendering."""
