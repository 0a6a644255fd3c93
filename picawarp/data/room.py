"""A capture without masks, made in code: an object on a table inside a room, seen from inside.

The object (the built-in scene by default, ``scenes.builtin_scene_mesh``) stands on a table
in a closed room (walls, floor and ceiling, each face tiled in two colours of its own), all
rendered by the mesh renderer (``scenes.MeshRenderer``: Warp ray casting, Lambert shading).
The images have no alpha: every pixel shows something, as a photo does. Cameras stand inside
the room around the object, above the table, at distances between ``distance`` x 0.85 and
x 1.15 from its centre, looking at it; each split's cameras lie on their own spiral.

The dataset is NeRF-synthetic (``transforms_{train,val,test}.json``, RGB PNGs) in the scene's
own coordinates (no normalization), with ``picawarp_box`` the object's bounds grown by
``margin``, its floor just above the table top (the table stays outside the box), and
``scene_mesh.ply`` the object alone (what an extracted surface is compared with).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from picawarp.data import scenes
from picawarp.data.cameras import look_at
from picawarp.data.images import to_uint8
from picawarp.data.nerf_synthetic import BOX_KEY, SPLITS, write_split
from picawarp.files import atomic_path

ROOM_HALF = 6.0  # the room spans [-6, 6] in x and y
FLOOR, CEILING = -2.0, 3.5
TABLE_HALF = 1.8  # the table top spans [-1.8, 1.8] in x and y
TABLE_THICKNESS, LEG = 0.1, 0.12
TABLE_GAP = 0.02  # between the object's lowest point and the table top
BOX_GAP = 0.01  # between the table top and the scene box's floor

# (colour a, colour b) of each face's tiles, RGB 0-255: every face distinct
FACE_COLORS = {
    "floor": ((125, 125, 135), (70, 75, 88)),
    "ceiling": ((235, 235, 225), (200, 205, 215)),
    "wall_x0": ((70, 110, 170), (160, 190, 225)),
    "wall_x1": ((180, 80, 70), (235, 180, 150)),
    "wall_y0": ((90, 150, 90), (190, 225, 170)),
    "wall_y1": ((200, 170, 60), (120, 95, 160)),
    "table": ((170, 130, 95), (140, 100, 70)),
    "legs": ((80, 60, 45), (80, 60, 45)),
}


def tiled_rectangle(corner, u, v, nu: int, nv: int, colors) -> "trimesh.Trimesh":
    """The rectangle corner + [0, 1] u + [0, 1] v as nu x nv tiles (two triangles each), the
    tiles in two colours as a checkerboard (face colours)."""
    import trimesh

    corner, u, v = (np.asarray(a, np.float64) for a in (corner, u, v))
    i, j = np.meshgrid(np.arange(nu + 1), np.arange(nv + 1), indexing="ij")
    vertices = corner + (i[..., None] / nu) * u + (j[..., None] / nv) * v
    vertices = vertices.reshape(-1, 3)
    faces, face_colors = [], []
    for a in range(nu):
        for b in range(nv):
            p = a * (nv + 1) + b
            q = p + nv + 1
            faces += [[p, q, q + 1], [p, q + 1, p + 1]]
            c = colors[(a + b) % 2]
            face_colors += [(*c, 255), (*c, 255)]
    mesh = trimesh.Trimesh(vertices, np.asarray(faces), process=False)
    mesh.visual.face_colors = np.asarray(face_colors, np.uint8)
    return mesh


def cuboid(lo, hi, colors, tiles: int = 1) -> list:
    """The six faces of the box [lo, hi], each ``tiles`` x ``tiles`` tiles."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    size = hi - lo
    ex, ey, ez = np.diag(size)
    faces = []
    for axis, (u, v) in enumerate(((ey, ez), (ex, ez), (ex, ey))):
        for side in (lo, hi):
            corner = lo.copy()
            corner[axis] = side[axis]
            faces.append(tiled_rectangle(corner, u, v, tiles, tiles, colors))
    return faces


def room_scene_mesh(obj=None, tiles: float = 1.0):
    """(the whole scene, the object) as meshes: ``obj`` (default: the built-in scene) resting
    TABLE_GAP above a table top centred under it, in a room of tiled walls, floor and ceiling
    (``tiles``: the tile counts scaled, 0 for plain faces, each its own first colour)."""
    import trimesh

    def n(count):
        return max(1, round(count * tiles))

    obj = scenes.builtin_scene_mesh() if obj is None else obj
    lo, hi = obj.bounds
    cx, cy = 0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1])
    top = float(lo[2]) - TABLE_GAP
    c = FACE_COLORS
    w, h, f = ROOM_HALF, CEILING - FLOOR, FLOOR
    parts = [
        tiled_rectangle((-w, -w, f), (2 * w, 0, 0), (0, 2 * w, 0), n(10), n(10), c["floor"]),
        tiled_rectangle((-w, -w, CEILING), (2 * w, 0, 0), (0, 2 * w, 0), n(4), n(4), c["ceiling"]),
        tiled_rectangle((-w, -w, f), (0, 2 * w, 0), (0, 0, h), n(8), n(4), c["wall_x0"]),
        tiled_rectangle((w, -w, f), (0, 2 * w, 0), (0, 0, h), n(6), n(3), c["wall_x1"]),
        tiled_rectangle((-w, -w, f), (2 * w, 0, 0), (0, 0, h), n(5), n(5), c["wall_y0"]),
        tiled_rectangle((-w, w, f), (2 * w, 0, 0), (0, 0, h), n(7), n(2), c["wall_y1"]),
    ]
    t = TABLE_HALF
    parts += cuboid((cx - t, cy - t, top - TABLE_THICKNESS), (cx + t, cy + t, top), c["table"],
                    tiles=n(6))
    for sx in (-1, 1):
        for sy in (-1, 1):
            x, y = cx + sx * (t - 2 * LEG), cy + sy * (t - 2 * LEG)
            parts += cuboid((x - LEG / 2, y - LEG / 2, FLOOR), (x + LEG / 2, y + LEG / 2,
                                                                 top - TABLE_THICKNESS), c["legs"])
    room = trimesh.util.concatenate(parts + [obj])
    return room, obj


def object_box(obj, margin: float = 0.25) -> np.ndarray:
    """(2, 3) the scene box: the object's bounds grown by ``margin``, its floor BOX_GAP above the
    table top (TABLE_GAP under the object), so that no part of the table is inside it."""
    lo, hi = obj.bounds
    box = np.stack([lo - margin, hi + margin]).astype(np.float64)
    box[0, 2] = float(lo[2]) - TABLE_GAP + BOX_GAP
    return box


def room_cameras(n: int, centre, distance: float, seed: int = 0, min_elevation: float = 12.0,
                 max_elevation: float = 55.0) -> np.ndarray:
    """(n, 4, 4) cameras on a spiral about ``centre``: azimuths by the golden angle (turned by a
    seeded phase), elevations from ``min_elevation`` to ``max_elevation`` degrees above the
    horizontal, distances within 0.85..1.15 ``distance``, all looking at ``centre``."""
    rng = np.random.default_rng(seed)
    phase = float(rng.uniform(0.0, 2.0 * math.pi))
    centre = np.asarray(centre, np.float64)
    out = []
    for i in range(n):
        az = i * scenes.GOLDEN_ANGLE + phase
        el = math.radians(min_elevation + (max_elevation - min_elevation) * (i + 0.5) / n)
        r = distance * (0.85 + 0.3 * ((i * 0.618034 + 0.5 * (seed % 2)) % 1.0))
        eye = centre + r * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az),
                                     math.sin(el)])
        out.append(look_at(eye, centre))
    return np.array(out)


def room_dataset(out_dir, res: int = 64, n_train: int = 100, n_val: int = 10, n_test: int = 20,
                 fov: float = 55.0, distance: float = 3.6, obj=None, seed: int = 0,
                 supersample: int = 2, tiles: float = 1.0, object_only: bool = False,
                 overwrite: bool = False, device=None) -> dict:
    """Render the room scene (:func:`room_scene_mesh`, ``tiles``) into a NeRF-synthetic dataset
    of RGB images (no alpha) at ``res`` x ``res``, ``fov`` degrees across; returns a summary
    (paths, box, seconds). ``object_only``: the object alone from the same cameras, RGBA (the
    masked capture of the same scene: its alpha is the object's)."""
    import time

    start = time.perf_counter()
    room, obj = room_scene_mesh(obj, tiles)
    out = scenes._prepare_dataset_dir(out_dir, overwrite)
    box = object_box(obj)
    centre = 0.5 * (box[0] + box[1])
    fov_x = math.radians(fov)
    K = scenes.pinhole_intrinsics(res, res, fov_x)
    renderer = scenes.MeshRenderer(obj if object_only else room, device)
    rendered = {}
    counts = dict(zip(SPLITS, (n_train, n_val, n_test)))
    for index, (split, n) in enumerate(counts.items()):
        c2w = room_cameras(n, centre, distance, seed=seed * 3 + index)
        images = np.empty((n, res, res, 4 if object_only else 3), np.uint8)
        for i in range(n):
            rgba, _ = renderer.render(c2w[i], K, res, res, supersample,
                                      seed=(seed * 3 + index) * 1000003 + i)
            images[i] = to_uint8(rgba if object_only else rgba[..., :3])
        rendered[split] = (images, c2w)
    obj.export(Path(out) / scenes.SCENE_MESH_FILE)
    paths = {}
    for split in reversed(SPLITS):  # transforms_train.json last: it marks a complete dataset
        if counts[split]:
            write = write_split if object_only else write_rgb_split
            paths[split] = write(out, split, *rendered[split], fov_x, {BOX_KEY: box.tolist()})
    return dict(out_dir=out, transforms=paths, box=box, seconds=time.perf_counter() - start)


def write_rgb_split(root, split: str, images, c2w, camera_angle_x: float, extra: dict) -> Path:
    """``root/split/r_{i}.png`` (RGB, no alpha: (N, H, W, 3) uint8) and
    ``root/transforms_{split}.json`` the NeRF-synthetic way (as ``nerf_synthetic.write_split``
    writes RGBA ones), each written atomically; returns the json's path."""
    import json

    import imageio.v3 as iio

    root = Path(root)
    frames = []
    for i, (image, matrix) in enumerate(zip(np.asarray(images, np.uint8), np.asarray(c2w))):
        name = f"{split}/r_{i}"
        with atomic_path(root / f"{name}.png") as tmp:
            iio.imwrite(tmp, image, extension=".png")
        frames.append({"file_path": f"./{name}", "transform_matrix": matrix.tolist()})
    meta = {"camera_angle_x": float(camera_angle_x), **extra, "frames": frames}
    path = root / f"transforms_{split}.json"
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(meta, indent=4) + "\n", encoding="utf-8")
    return path
