"""The up axis of a mesh, and the rotation that turns it to +Z (the scene's up, Blender's).

Mesh files disagree on up: glTF/GLB are Y-up by specification and OBJ by convention, STL and
3MF (3D printing) are Z-up, PLY and OFF have no convention, and many files break their
format's. ``up`` is one of ``+x -x +y -y +z -z``, the mesh's axis that points up, or ``auto``:

1. the format's convention: +y for OBJ, glTF and GLB files, +z for every other file and for a
   mesh given in memory;
2. kept if the mesh *stands* that way up. It stands on a ground plane, under its lowest
   vertex, if the vertices within ``BASE_DEPTH`` (2%) of its height above the plane span a
   support polygon (their convex hull in the plane) of at least ``BASE_SHARE`` (10%) of its
   bounding box's footprint, with its centroid (of area) strictly inside: a flat base, feet,
   legs or wheels do, a rounded side or top does not;
3. otherwise the axis (of the six) with the largest support polygon it stands on;
4. where it stands along no axis (a head, a ball, or a mesh turned a few degrees off the
   axes), the format's convention. A ground plane allowed to lean (the convex hull's facet
   under the centroid) would find a turned mesh's base, but it stands heads on their backs
   too.

The rotation R is the proper rotation (det +1, a signed permutation of the axes) that takes
the up axis to +Z: for +y it is the one Blender's OBJ and glTF importers apply,
(x, y, z) -> (x, -z, y), so that a model's front (+Z in Y-up files) faces -Y, the way Blender's
front view looks.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from picawarp.checks import UserError

UP_AXES = {"+x": (1, 0, 0), "-x": (-1, 0, 0), "+y": (0, 1, 0), "-y": (0, -1, 0),
           "+z": (0, 0, 1), "-z": (0, 0, -1)}
UP_CHOICES = ("auto", *UP_AXES)
Y_UP_SUFFIXES = (".obj", ".gltf", ".glb")
BASE_DEPTH = 0.02  # of the height: how far above the ground plane a vertex still touches it
BASE_SHARE = 0.10  # of the bounding box's footprint: the smallest support polygon that stands

# R for each up axis, by rows: x_rotated = R x
ROTATIONS = {
    "+z": ((1, 0, 0), (0, 1, 0), (0, 0, 1)),
    "-z": ((1, 0, 0), (0, -1, 0), (0, 0, -1)),  # half a turn about X
    "+y": ((1, 0, 0), (0, 0, -1), (0, 1, 0)),  # a quarter turn about X: (x, y, z) -> (x, -z, y)
    "-y": ((1, 0, 0), (0, 0, 1), (0, -1, 0)),  # (x, y, z) -> (x, z, -y)
    "+x": ((0, 0, -1), (0, 1, 0), (1, 0, 0)),  # a quarter turn about Y: (x, y, z) -> (-z, y, x)
    "-x": ((0, 0, 1), (0, 1, 0), (-1, 0, 0)),  # (x, y, z) -> (z, y, -x)
}


def check_up(up: str) -> str:
    """``up`` if it is one of :data:`UP_CHOICES`; UserError otherwise."""
    if up not in UP_CHOICES:
        raise UserError(f"--up {up!r}: not one of {' '.join(UP_CHOICES)}")
    return up


def rotation_to_z(up: str) -> np.ndarray:
    """(3, 3) float64 proper rotation R taking the axis ``up`` (``+y``, ...) to +Z."""
    check_up(up)
    if up == "auto":
        raise ValueError("rotation_to_z takes an axis; resolve 'auto' with choose_up first")
    return np.array(ROTATIONS[up], dtype=np.float64)


def format_up(path=None) -> str:
    """The up axis of a mesh file's format by convention (+y for OBJ, glTF, GLB; else +z)."""
    return "+y" if path is not None and Path(path).suffix.lower() in Y_UP_SUFFIXES else "+z"


def support(vertices, centroid, down, footprint: float) -> tuple[float, float]:
    """How the mesh stands on a ground plane of outward normal ``down`` (a unit vector) through
    its lowest vertex: (the support polygon's area over ``footprint``, the centroid's distance
    inside the polygon over the footprint's square root, negative outside). The support
    polygon is the convex hull, in the ground plane, of the vertices within BASE_DEPTH of the
    mesh's height above it."""
    from scipy.spatial import ConvexHull, QhullError

    v = np.asarray(vertices, np.float64)
    a = np.eye(3)[int(np.argmin(np.abs(down)))]
    a = a - a.dot(down) * down
    a /= np.linalg.norm(a)
    plane = np.stack([a, np.cross(down, a)], axis=1)  # (3, 2) axes of the ground plane
    height = (v @ down).max() - v @ down
    ground = v[height <= BASE_DEPTH * height.max()] @ plane
    if not footprint > 0 or len(ground) < 3:
        return 0.0, -1.0
    try:
        hull = ConvexHull(ground)
    except (QhullError, ValueError):  # the ground points on a line: no polygon
        return 0.0, -1.0
    inside = -float(np.max(hull.equations[:, :2] @ (np.asarray(centroid) @ plane) + hull.equations[:, 2]))
    return float(hull.volume) / footprint, inside / math.sqrt(footprint)


def stands(share: float, inside: float) -> bool:
    return share >= BASE_SHARE and inside > 0


def _standing(measured: dict, convention: str) -> str | None:
    """The convention's axis if the mesh stands that way, else the axis of the largest support
    polygon it stands on, else None."""
    if stands(*measured[convention]):
        return convention
    standing = [axis for axis in UP_AXES if stands(*measured[axis])]
    return max(standing, key=lambda axis: measured[axis][0]) if standing else None


def choose_up(mesh, up: str = "auto", path=None) -> tuple[str, str]:
    """(the mesh's up axis, how it was chosen): ``up`` itself, or for ``auto`` the rule of the
    module docstring (``path``: the file it was read from, for its format's convention)."""
    check_up(up)
    if up != "auto":
        return up, "given"
    convention = format_up(path)
    if path is not None:
        convention_text = (f"{Path(path).suffix.lower().lstrip('.').upper() or 'mesh'} files are "
                           f"{convention} up by convention")
    else:
        convention_text = f"a mesh given in memory is taken as {convention} up"
    v = np.asarray(mesh.vertices, np.float64)
    centroid = np.asarray(mesh.triangles_center).T @ np.asarray(mesh.area_faces) / float(mesh.area)
    extent = v.max(0) - v.min(0)
    footprints = {axis: float(np.prod(np.delete(extent, np.flatnonzero(d)[0]))) for axis, d in UP_AXES.items()}
    downs = {axis: -np.asarray(d, np.float64) for axis, d in UP_AXES.items()}
    measured = {axis: support(v, centroid, downs[axis], footprints[axis]) for axis in UP_AXES}
    best = _standing(measured, convention)
    if best is None:
        return convention, f"auto: {convention_text} (the mesh stands on a base along no axis)"
    if best == convention:
        return convention, f"auto: {convention_text}, and the mesh stands on a base that way"
    return best, f"auto: the mesh stands on a base with {best} up ({convention_text}, but it has no base that way)"
