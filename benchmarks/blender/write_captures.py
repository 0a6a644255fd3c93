"""Write the renders of ``room_capture.py`` as three captures: nerfstudio, instant-NGP, COLMAP.

    python benchmarks/blender/write_captures.py DIR [--aabb-scale 32]

DIR is ``room_capture.py``'s folder (``renders.json``, ``images/``, ``object_mesh.ply``,
``object.json``, ``scene_points.ply``); ``room_capture.py`` runs this at its end. Needs numpy,
Pillow, trimesh and pycolmap (``pip install pycolmap``: COLMAP's own writer). It writes, all
of the same photos and none with masks:

* **nerfstudio** ``DIR/transforms.json``, as ``ns-process-data`` lays a capture out: camera
  model OPENCV (its coefficients 0: the renders are pinhole), ``fl_x fl_y cx cy w h`` at the
  top, per frame ``file_path`` (``images/frame_NNNNN.jpg``), ``transform_matrix`` (OpenGL
  camera-to-world) and ``colmap_im_id``, ``applied_transform`` (the identity: the poses are in
  Blender's world frame) and ``ply_file_path`` (``sparse_pc.ply``, the scene's points).
* **COLMAP** ``DIR/sparse/0/``: ``cameras.bin``, ``images.bin``, ``points3D.bin`` (and COLMAP
  4's ``rigs.bin``, ``frames.bin``) written by pycolmap's ``Reconstruction.write_binary``: one
  OPENCV camera (coefficients 0), each photo's world-to-camera pose (COLMAP's camera axes:
  +Y down, looking down +Z), the scene's points with empty tracks; the photos in ``DIR/images``.
* **instant-NGP** ``DIR/instant-ngp/transforms.json`` as ``colmap2nerf.py`` (instant-NGP's
  script) writes it from that COLMAP model: ``camera_angle_x/y``, ``fl_x fl_y cx cy w h``,
  ``k1 k2 k3 k4 p1 p2`` (0), ``is_fisheye`` false, ``aabb_scale``, and per frame ``file_path``
  (``./images/...``), ``sharpness`` (colmap2nerf's: the variance of the Laplacian of the
  photo's grey levels, OpenCV's 3x3 kernel [0 1 0; 1 -4 1; 0 1 0] with reflected borders, grey
  = (4899 R + 9617 G + 1868 B + 8192) >> 14 as OpenCV's BGR2GRAY) and ``transform_matrix``,
  the poses moved as colmap2nerf moves them: its axis flips, the cameras' mean up vector
  turned to +Z, the point nearest all optical axes to the origin, and the scale that puts the
  cameras 4 units from it on average. Its photos are hard links to ``DIR/images`` (copies
  where the file system has none) in ``DIR/instant-ngp/images``.

And ``DIR/captures.json``: for each capture its ``--data`` path (relative to DIR), the
similarity from Blender's world to its frame (4x4), the object's bounding box in its frame
(the axis-aligned box around the world box's corners moved there: ``--capture-box``), the table
top (a point and the up direction) in its frame, and the object's mesh in its frame
(``object_mesh.ply``; ``instant-ngp/object_mesh.ply``), for the Chamfer distance; and the
motion-blurred and defocused frames with every frame's sharpness.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

import numpy as np
from PIL import Image

CV_TO_GL = np.diag([1.0, -1.0, -1.0])  # camera axes: OpenCV/COLMAP (+Y down, +Z ahead) <-> OpenGL


# ---- sharpness -----------------------------------------------------------------------------

def grey_levels(rgb: np.ndarray) -> np.ndarray:
    """OpenCV's cvtColor(BGR2GRAY) of 8-bit RGB: (4899 R + 9617 G + 1868 B + 8192) >> 14."""
    r, g, b = (rgb[..., k].astype(np.int64) for k in range(3))
    return ((4899 * r + 9617 * g + 1868 * b + 8192) >> 14).astype(np.float64)


def variance_of_laplacian(grey: np.ndarray) -> float:
    """cv2.Laplacian(grey, cv2.CV_64F).var(): the 3x3 kernel [0 1 0; 1 -4 1; 0 1 0], borders
    reflected without repeating the edge (BORDER_REFLECT_101)."""
    p = np.pad(grey, 1, mode="reflect")
    laplacian = p[:-2, 1:-1] + p[2:, 1:-1] + p[1:-1, :-2] + p[1:-1, 2:] - 4.0 * p[1:-1, 1:-1]
    return float(laplacian.var())


def sharpness(path: Path) -> float:
    """colmap2nerf.py's sharpness of a photo."""
    with Image.open(path) as image:
        return variance_of_laplacian(grey_levels(np.asarray(image.convert("RGB"))))


# ---- colmap2nerf's placement ---------------------------------------------------------------

def rotmat(a, b) -> np.ndarray:
    """colmap2nerf.py's rotation taking direction a to direction b."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    if c < -1 + 1e-10:  # opposite: colmap2nerf perturbs a at random; here by a fixed amount
        return rotmat(a + np.array([1e-2, -0.7e-2, 0.3e-2]), b)
    s = np.linalg.norm(v)
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k * ((1 - c) / (s ** 2 + 1e-10))


def closest_point_2_lines(oa, da, ob, db):
    """colmap2nerf.py's point nearest two camera axes o + t d (t <= 0) and its weight (the
    squared sine of their angle)."""
    da = da / np.linalg.norm(da)
    db = db / np.linalg.norm(db)
    c = np.cross(da, db)
    denom = np.linalg.norm(c) ** 2
    t = ob - oa
    ta = min(np.linalg.det([t, db, c]) / (denom + 1e-10), 0.0)
    tb = min(np.linalg.det([t, da, c]) / (denom + 1e-10), 0.0)
    return (oa + ta * da + ob + tb * db) * 0.5, denom


def colmap2nerf_similarity(c2w_world: np.ndarray) -> np.ndarray:
    """The 4x4 similarity T (x_ngp = T x_world) by which colmap2nerf.py moves a COLMAP model
    whose world is Blender's: its flips (c2w rows y, x, -z: P), the mean camera up vector turned
    to +Z (R), the point nearest all optical axes to the origin, the mean camera distance from
    it scaled to 4."""
    P = np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]])
    c2w = np.einsum("ij,njk->nik", P, c2w_world[:, :3, :4])  # rotation and centre
    up = c2w[:, :, 1].sum(0)
    R = rotmat(up / np.linalg.norm(up), np.array([0.0, 0.0, 1.0]))
    c2w = np.einsum("ij,njk->nik", R, c2w)
    total_p, total_w = np.zeros(3), 0.0
    for f in c2w:
        for g in c2w:
            p, w = closest_point_2_lines(f[:, 3], f[:, 2], g[:, 3], g[:, 2])
            if w > 0.00001:
                total_p += p * w
                total_w += w
    centre = total_p / total_w if total_w > 0 else np.zeros(3)
    scale = 4.0 / np.mean(np.linalg.norm(c2w[:, :, 3] - centre, axis=1))
    T = np.eye(4)
    T[:3, :3] = scale * R @ P
    T[:3, 3] = -scale * centre
    return T


def moved_c2w(T: np.ndarray, c2w: np.ndarray) -> np.ndarray:
    """A camera-to-world matrix in the frame x' = T x (T a similarity: the rotation part of the
    result stays orthonormal)."""
    scale = np.cbrt(np.linalg.det(T[:3, :3]))
    out = np.eye(4)
    out[:3, :3] = T[:3, :3] @ c2w[:3, :3] / scale
    out[:3, 3] = T[:3, :3] @ c2w[:3, 3] + T[:3, 3]
    return out


def moved_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ T[:3, :3].T + T[:3, 3]


# ---- the captures --------------------------------------------------------------------------

def write_nerfstudio(out: Path, record: dict, points_file: str) -> str:
    cam = record["camera"]
    frames = [{"file_path": f["file_path"], "transform_matrix": f["c2w"], "colmap_im_id": i + 1}
              for i, f in enumerate(record["frames"])]
    shutil.copyfile(out / points_file, out / "sparse_pc.ply")
    meta = {"w": cam["w"], "h": cam["h"], "fl_x": cam["fl_x"], "fl_y": cam["fl_y"],
            "cx": cam["cx"], "cy": cam["cy"], "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
            "camera_model": "OPENCV", "frames": frames,
            "applied_transform": np.eye(4)[:3].tolist(), "ply_file_path": "sparse_pc.ply"}
    (out / "transforms.json").write_text(json.dumps(meta, indent=2) + "\n")
    return "transforms.json"


def write_colmap(out: Path, record: dict, points: np.ndarray) -> str:
    try:
        import pycolmap
    except ImportError:
        raise SystemExit("error: write_captures.py needs pycolmap for the COLMAP model "
                         "(pip install pycolmap)") from None
    cam = record["camera"]
    reconstruction = pycolmap.Reconstruction()
    camera = pycolmap.Camera(model="OPENCV", width=cam["w"], height=cam["h"],
                             params=[cam["fl_x"], cam["fl_y"], cam["cx"], cam["cy"], 0, 0, 0, 0],
                             camera_id=1)
    reconstruction.add_camera_with_trivial_rig(camera)
    for i, frame in enumerate(record["frames"]):
        c2w = np.asarray(frame["c2w"], np.float64)
        rotation_cv = c2w[:3, :3] @ CV_TO_GL  # camera-to-world in COLMAP's camera axes
        w2c = rotation_cv.T
        quaternion = pycolmap.Rotation3d(w2c)
        pose = pycolmap.Rigid3d(quaternion, -w2c @ c2w[:3, 3])
        image = pycolmap.Image(name=Path(frame["file_path"]).name, camera_id=1, image_id=i + 1)
        reconstruction.add_image_with_trivial_frame(image, pose)
    grey = np.full(3, 128, np.uint8)
    for p in points:
        reconstruction.add_point3D(np.asarray(p, np.float64), pycolmap.Track(), grey)
    model = out / "sparse" / "0"
    model.mkdir(parents=True, exist_ok=True)
    reconstruction.write_binary(str(model))
    return "sparse/0"


def link_or_copy(source: Path, target: Path) -> None:
    target.unlink(missing_ok=True)
    try:
        os.link(source, target)
    except OSError:
        shutil.copy2(source, target)


def write_instant_ngp(out: Path, record: dict, T: np.ndarray, sharp: list, aabb_scale: int) -> str:
    cam = record["camera"]
    folder = out / "instant-ngp"
    (folder / "images").mkdir(parents=True, exist_ok=True)
    frames = []
    for frame, value in zip(record["frames"], sharp):
        name = Path(frame["file_path"]).name
        link_or_copy(out / frame["file_path"], folder / "images" / name)
        frames.append({"file_path": f"./images/{name}", "sharpness": value,
                       "transform_matrix": moved_c2w(T, np.asarray(frame["c2w"])).tolist()})
    angle_x = 2 * np.arctan(cam["w"] / (2 * cam["fl_x"]))
    angle_y = 2 * np.arctan(cam["h"] / (2 * cam["fl_y"]))
    meta = {"camera_angle_x": float(angle_x), "camera_angle_y": float(angle_y),
            "fl_x": cam["fl_x"], "fl_y": cam["fl_y"], "k1": 0.0, "k2": 0.0, "k3": 0.0, "k4": 0.0,
            "p1": 0.0, "p2": 0.0, "is_fisheye": False, "cx": cam["cx"], "cy": cam["cy"],
            "w": cam["w"], "h": cam["h"], "aabb_scale": aabb_scale, "frames": frames}
    (folder / "transforms.json").write_text(json.dumps(meta, indent=2) + "\n")
    return "instant-ngp/transforms.json"


def read_ply_points(path: Path) -> np.ndarray:
    import trimesh

    return np.asarray(trimesh.load(path, process=False).vertices, np.float64).reshape(-1, 3)


def frame_entry(data: str, T: np.ndarray, obj: dict, mesh_file: str) -> dict:
    """A capture's entry of captures.json: its data path, the similarity, the object's box and
    the table top in its frame."""
    lo, hi = np.asarray(obj["bbox_min"]), np.asarray(obj["bbox_max"])
    corners = np.array([[(lo, hi)[i][0], (lo, hi)[j][1], (lo, hi)[k][2]]
                        for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    moved = moved_points(T, corners)
    top = moved_points(T, np.array([[0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), obj["table_top"]]]))[0]
    up = T[:3, :3] @ np.array([0.0, 0.0, 1.0])
    return {"data": data, "world_to_capture": T.tolist(),
            "object_box": [moved.min(0).tolist(), moved.max(0).tolist()],
            "table_top": {"point": top.tolist(), "up": (up / np.linalg.norm(up)).tolist()},
            "object_mesh": mesh_file}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("dir", type=Path, help="room_capture.py's output folder")
    p.add_argument("--aabb-scale", type=int, default=32, help="instant-NGP's aabb_scale "
                   "(colmap2nerf.py's default: 32)")
    args = p.parse_args(argv)
    out = args.dir
    record = json.loads((out / "renders.json").read_text())
    obj = record["object"]
    points = read_ply_points(out / record["points"])
    sharp = [sharpness(out / f["file_path"]) for f in record["frames"]]
    c2w = np.array([f["c2w"] for f in record["frames"]], np.float64)
    T = colmap2nerf_similarity(c2w)

    import trimesh

    mesh = trimesh.load(out / obj["mesh"], process=False)
    ngp_mesh = mesh.copy()
    ngp_mesh.apply_transform(T)
    entries = {
        "nerfstudio": frame_entry(write_nerfstudio(out, record, record["points"]), np.eye(4), obj,
                                  obj["mesh"]),
        "colmap": frame_entry(write_colmap(out, record, points), np.eye(4), obj, obj["mesh"]),
        "instant-ngp": frame_entry(write_instant_ngp(out, record, T, sharp, args.aabb_scale), T, obj,
                                   "instant-ngp/object_mesh.ply"),
    }
    ngp_mesh.export(out / "instant-ngp" / "object_mesh.ply")
    blurred = {f["file_path"]: f["blur"] for f in record["frames"] if f["blur"]}
    summary = {"captures": entries, "blurred": blurred,
               "sharpness": {f["file_path"]: s for f, s in zip(record["frames"], sharp)}}
    (out / "captures.json").write_text(json.dumps(summary, indent=2) + "\n")
    median = float(np.median(sharp))
    for name, kind in blurred.items():
        print(f"{name}: {kind}, sharpness {summary['sharpness'][name]:.1f} (median {median:.1f})")
    print(f"wrote {', '.join(e['data'] for e in entries.values())} in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
