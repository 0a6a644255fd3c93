"""COLMAP sparse models (``cameras``, ``images``, ``points3D``; ``.txt`` or ``.bin``): reading.

The formats are COLMAP's documented ones (https://colmap.github.io/format.html):

* ``cameras.txt``: ``CAMERA_ID MODEL WIDTH HEIGHT PARAMS...``; ``cameras.bin``: uint64 count,
  then per camera int32 id, int32 model id, uint64 width, uint64 height, float64 params.
* ``images.txt``: two lines an image, ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`` and its
  2-D points (``X Y POINT3D_ID`` ..., possibly empty); ``images.bin``: uint64 count, then per
  image int32 id, float64 qvec[4], float64 tvec[3], int32 camera id, the name (NUL-terminated),
  uint64 n, n x (float64 x, float64 y, int64 point id).
* ``points3D.txt``: ``POINT3D_ID X Y Z R G B ERROR TRACK...``; ``points3D.bin``: uint64 count,
  then per point uint64 id, float64 xyz[3], uint8 rgb[3], float64 error, uint64 track length,
  length x (int32 image id, int32 point2D index).

All little-endian. (q, t) map world to camera, ``x_cam = R(q) x_world + t``, in COLMAP's
camera axes (+X right, +Y down, looking down +Z); :func:`camera_to_world` turns them into
picawarp's OpenGL camera-to-world (+Y up, looking down -Z). Every problem with the files is a
one-line :class:`UserError` naming the file.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from picawarp.checks import UserError
from picawarp.data.image_files import inside_dataset

# model id -> (name, number of parameters), as in COLMAP's src/colmap/sensor/models.h
CAMERA_MODELS = {
    0: ("SIMPLE_PINHOLE", 3), 1: ("PINHOLE", 4), 2: ("SIMPLE_RADIAL", 4), 3: ("RADIAL", 5),
    4: ("OPENCV", 8), 5: ("OPENCV_FISHEYE", 8), 6: ("FULL_OPENCV", 12), 7: ("FOV", 5),
    8: ("SIMPLE_RADIAL_FISHEYE", 4), 9: ("RADIAL_FISHEYE", 5), 10: ("THIN_PRISM_FISHEYE", 12),
    11: ("RAD_TAN_THIN_PRISM_FISHEYE", 16),
}
MODEL_PARAMS = {name: n for name, n in CAMERA_MODELS.values()}
SUPPORTED_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")


@dataclass
class Camera:
    id: int
    model: str
    width: int
    height: int
    params: np.ndarray  # float64, the model's parameters in COLMAP's order


@dataclass
class Image:
    id: int
    qvec: np.ndarray  # (4,) w, x, y, z: world-to-camera rotation
    tvec: np.ndarray  # (3,) world-to-camera translation
    camera_id: int
    name: str


@dataclass
class Model:
    cameras: dict  # id -> Camera
    images: dict  # id -> Image
    points: np.ndarray  # (P, 3) float64 xyz of the sparse points (empty without points3D)
    folder: Path


def model_files(folder: Path) -> str | None:
    """'.bin' or '.txt' if ``folder`` holds a COLMAP model (cameras and images), else None."""
    for ext in (".bin", ".txt"):
        if (folder / f"cameras{ext}").is_file() and (folder / f"images{ext}").is_file():
            return ext
    return None


def read_model(folder, root=None) -> Model:
    """The model in ``folder``; its files must lie inside ``root`` (the capture's folder;
    default ``folder``), symbolic links followed (:func:`image_files.inside_dataset`)."""
    folder = Path(folder)
    root = folder if root is None else Path(root)
    ext = model_files(folder)
    if ext is None:
        raise UserError(f"{folder}: no COLMAP model (cameras.bin + images.bin, or .txt) in it")
    text = ext == ".txt"
    inside = lambda name: inside_dataset(folder / name, root, f"{folder}: {name}")  # noqa: E731
    cameras = (_read_cameras_text if text else _read_cameras_binary)(inside(f"cameras{ext}"))
    images = (_read_images_text if text else _read_images_binary)(inside(f"images{ext}"))
    points_path = folder / f"points3D{ext}"
    points = ((_read_points_text if text else _read_points_binary)(inside(f"points3D{ext}"))
              if points_path.is_file() else np.zeros((0, 3)))
    for image in images.values():
        if image.camera_id not in cameras:
            raise UserError(f"{folder / f'images{ext}'}: image {image.name!r} names camera "
                            f"{image.camera_id}, which cameras{ext} does not have")
    if not images:
        raise UserError(f"{folder / f'images{ext}'}: the model has no registered images")
    return Model(cameras, images, points, folder)


def qvec_to_rotation(q) -> np.ndarray:
    """3x3 rotation of the unit quaternion (w, x, y, z) (normalized first)."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def camera_to_world(image: Image) -> np.ndarray:
    """4x4 OpenGL camera-to-world (+Y up, looking down -Z) of a COLMAP image."""
    R = qvec_to_rotation(image.qvec)
    c2w = np.eye(4)
    c2w[:3, :3] = R.T
    c2w[:3, 3] = -R.T @ image.tvec
    c2w[:3, 1:3] *= -1  # COLMAP's +Y down, +Z forward -> OpenGL's +Y up, -Z forward
    return c2w


def pinhole_and_distortion(camera: Camera, where: str):
    """((fx, fy, cx, cy), (k1, k2, p1, p2, k3)) of a camera of one of :data:`SUPPORTED_MODELS`."""
    p = camera.params
    if camera.model == "SIMPLE_PINHOLE":
        return (p[0], p[0], p[1], p[2]), (0.0,) * 5
    if camera.model == "PINHOLE":
        return (p[0], p[1], p[2], p[3]), (0.0,) * 5
    if camera.model == "SIMPLE_RADIAL":
        return (p[0], p[0], p[1], p[2]), (p[3], 0.0, 0.0, 0.0, 0.0)
    if camera.model == "RADIAL":
        return (p[0], p[0], p[1], p[2]), (p[3], p[4], 0.0, 0.0, 0.0)
    if camera.model == "OPENCV":
        return (p[0], p[1], p[2], p[3]), (p[4], p[5], p[6], p[7], 0.0)
    raise UserError(f"{where}: camera {camera.id} has model {camera.model}; supported: "
                    f"{', '.join(SUPPORTED_MODELS)} (undistort the images with colmap "
                    "image_undistorter first)")


# ---- text ----------------------------------------------------------------------------------

def _lines(path: Path):
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise UserError(f"{path}: cannot read ({e})") from None
    return text.splitlines()


def _camera(path, cid, model, width, height, params) -> Camera:
    if model not in MODEL_PARAMS:
        raise UserError(f"{path}: camera {cid} has unknown model {model!r}")
    if len(params) != MODEL_PARAMS[model]:
        raise UserError(f"{path}: camera {cid} ({model}) has {len(params)} parameters, expected "
                        f"{MODEL_PARAMS[model]}")
    params = np.asarray(params, np.float64)
    if not (width > 0 and height > 0) or not np.all(np.isfinite(params)):
        raise UserError(f"{path}: camera {cid} has a non-positive size or non-finite parameters")
    return Camera(int(cid), model, int(width), int(height), params)


def _read_cameras_text(path: Path) -> dict:
    cameras = {}
    for n, line in enumerate(_lines(path), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        try:
            cid, model, width, height = int(parts[0]), parts[1], int(parts[2]), int(parts[3])
            params = [float(v) for v in parts[4:]]
        except (IndexError, ValueError):
            raise UserError(f"{path}: line {n} is not 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS...'") from None
        cameras[cid] = _camera(path, cid, model, width, height, params)
    return cameras


def _image(path, iid, q, t, cid, name) -> Image:
    q, t = np.asarray(q, np.float64), np.asarray(t, np.float64)
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(t)) and np.linalg.norm(q) > 1e-9):
        raise UserError(f"{path}: image {name!r} has a non-finite or zero pose")
    if not name:
        raise UserError(f"{path}: image {iid} has no name")
    return Image(int(iid), q, t, int(cid), name)


def _read_images_text(path: Path) -> dict:
    images = {}
    lines = iter(enumerate(_lines(path), 1))
    for n, line in lines:
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split(maxsplit=9)
        try:
            iid = int(parts[0])
            q = [float(v) for v in parts[1:5]]
            t = [float(v) for v in parts[5:8]]
            cid, name = int(parts[8]), parts[9]
        except (IndexError, ValueError):
            raise UserError(f"{path}: line {n} is not 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID "
                            "NAME'") from None
        next(lines, None)  # the image's 2-D points (may be an empty line)
        images[iid] = _image(path, iid, q, t, cid, name)
    return images


def _read_points_text(path: Path) -> np.ndarray:
    points = []
    for n, line in enumerate(_lines(path), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        try:
            points.append([float(v) for v in line.split()[1:4]])
        except ValueError:
            points = None
        if points is None or len(points[-1]) != 3:
            raise UserError(f"{path}: line {n} is not 'POINT3D_ID X Y Z R G B ERROR TRACK...'")
    points = np.asarray(points, np.float64).reshape(-1, 3)
    return points[np.all(np.isfinite(points), axis=1)]


# ---- binary --------------------------------------------------------------------------------

class _Reader:
    def __init__(self, path: Path):
        self.path = path
        try:
            self.data = path.read_bytes()
        except OSError as e:
            raise UserError(f"{path}: cannot read ({e})") from None
        self.pos = 0

    def read(self, fmt: str):
        size = struct.calcsize("<" + fmt)
        if self.pos + size > len(self.data):
            raise UserError(f"{self.path}: truncated (the file ends at byte {len(self.data)}, inside a record)")
        values = struct.unpack_from("<" + fmt, self.data, self.pos)
        self.pos += size
        return values

    def skip(self, size: int):
        if self.pos + size > len(self.data):
            raise UserError(f"{self.path}: truncated (the file ends at byte {len(self.data)}, inside a record)")
        self.pos += size

    def name(self) -> str:
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise UserError(f"{self.path}: truncated (an image name without its end)")
        raw, self.pos = self.data[self.pos:end], end + 1
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            raise UserError(f"{self.path}: an image name is not UTF-8") from None

    def count(self, what: str, record_bytes: int) -> int:
        (n,) = self.read("Q")
        if n * record_bytes > len(self.data) - self.pos:
            raise UserError(f"{self.path}: says {n} {what}, more than the file holds (not a COLMAP "
                            "model, or truncated)")
        return n


def _read_cameras_binary(path: Path) -> dict:
    r = _Reader(path)
    cameras = {}
    for _ in range(r.count("cameras", 24)):
        cid, model_id, width, height = r.read("iiQQ")
        if model_id not in CAMERA_MODELS:
            raise UserError(f"{path}: camera {cid} has unknown model id {model_id}")
        model, n = CAMERA_MODELS[model_id]
        cameras[cid] = _camera(path, cid, model, width, height, r.read(f"{n}d"))
    return cameras


def _read_images_binary(path: Path) -> dict:
    r = _Reader(path)
    images = {}
    for _ in range(r.count("images", 73)):
        iid, qw, qx, qy, qz, tx, ty, tz, cid = r.read("i7di")
        name = r.name()
        (n_points,) = r.read("Q")
        r.skip(24 * n_points)
        images[iid] = _image(path, iid, (qw, qx, qy, qz), (tx, ty, tz), cid, name)
    return images


def _read_points_binary(path: Path) -> np.ndarray:
    r = _Reader(path)
    n = r.count("points", 51)
    points = np.empty((n, 3), np.float64)
    for i in range(n):
        points[i] = r.read("Q3d")[1:]
        r.skip(3 + 8)  # rgb, error
        (track,) = r.read("Q")
        r.skip(8 * track)
    return points[np.all(np.isfinite(points), axis=1)]
