"""Captures of real objects: nerfstudio and instant-NGP ``transforms.json``, COLMAP sparse models.

``--data`` names, besides a NeRF-synthetic folder (``transforms_train.json``, see
``picawarp.data.nerf_synthetic``):

* **nerfstudio** ``transforms.json`` (the file, or the folder holding it), as ``ns-process-data``
  writes it: camera-to-world ``transform_matrix`` per frame (OpenGL axes, as NeRF-synthetic);
  ``fl_x fl_y cx cy w h`` at the top level or per frame (a frame's keys win); ``camera_model``
  PINHOLE, SIMPLE_PINHOLE, SIMPLE_RADIAL, RADIAL or OPENCV with ``k1 k2 p1 p2`` (and ``k3``),
  which bend the rays (``picawarp.data.distortion``): the photos are used as taken; ``mask_path``
  per frame, the mask used as alpha (the object alone on ``--background``); ``ply_file_path``,
  the sparse points; ``train_filenames`` / ``val_filenames`` / ``test_filenames`` where given,
  else nerfstudio's interval split: frames sorted by file name, every 8th (0, 8, 16, ...) held
  out for val and test. With ``--downscale k``, images (and masks) come from the sibling folder
  ``images_k/`` (``masks_k/``) where it exists, as ``ns-process-data`` writes them, else they
  are area-averaged in memory.
* **instant-NGP** ``transforms.json`` (``colmap2nerf.py``): recognised by ``aabb_scale``,
  ``scale`` or ``offset`` without ``camera_model``. Same cameras (``camera_angle_x`` or
  ``fl_x``..., ``k1 k2 p1 p2``; ``is_fisheye`` is refused). instant-NGP maps a capture point x
  to ``x_ngp = scale * (x_1, x_2, x_0) + offset`` (its axes cycled) and expects the object in
  its unit cube: that cube, mapped back, is the object's bound here (default scale 0.33,
  offset 0.5: [-1.5, 1.5]^3).
* a **COLMAP** sparse model: a folder with ``sparse/0/`` (or ``sparse/``, or the model folder
  itself) holding ``cameras``, ``images`` and ``points3D`` (``.bin`` or ``.txt``) and the
  photos in ``images/`` (``images_k/`` with ``--downscale k``); masks, where present, in
  ``masks/`` as ``NAME.png`` or ``STEM.png``. Camera models SIMPLE_PINHOLE, PINHOLE,
  SIMPLE_RADIAL, RADIAL and OPENCV. The split is the interval one above.

**Normalization.** A capture's poses may be in any frame and unit. The object's bound B
(world units) is, by priority: ``object_box`` (``--capture-box``), instant-NGP's unit cube, the
visual hull of the masks (voxels inside the mask, grown by a pixel, of every view that sees
them, on two 64^3 grids, coarse then fine), the sparse points (1st to 99th percentile per axis, grown by 5%), or
else what the cameras look at (the point nearest all optical axes, the view's half-width at
the median distance). Then

    x_scene = s (x_world - offset),   offset = centre of B,   s = 1 / (half the largest side of B)

(so the object spans [-1, 1] on its longest axis), the scene box is B in scene units grown by
0.25 on every side, and ``Split.normalization`` = {"scale": s, "offset": offset} is the record
NeRF-synthetic folders keep as ``picawarp_normalization``: meshes, extracted geometry and
reports come back in the capture's own coordinates. Nothing is rotated: the axes (and the
cube axes of a stylization) are the capture's.
"""

from __future__ import annotations

import math
import numbers
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from picawarp.checks import UserError
from picawarp.data import colmap, nerf_synthetic
from picawarp.data.distortion import DISTORTION_KEYS, distort
from picawarp.data.nerf_synthetic import (Split, _background, _image_path, _intrinsics, _matrix,
                                          _read_image, _read_json, composite_downscaled)

CAPTURE_JSON = "transforms.json"
EVAL_INTERVAL = 8  # nerfstudio's interval split: every 8th frame held out
MARGIN = 0.25  # the scene box around the object's bound, in scene units (the object: [-1, 1])
SUPPORTED_CAMERA_MODELS = ("PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")
HULL_RES = 64
HULL_MASK_WIDTH = 160  # masks are subsampled to about this width for the hull
NGP_DEFAULT_SCALE, NGP_DEFAULT_OFFSET = 0.33, (0.5, 0.5, 0.5)


@dataclass
class Frame:
    image: Path
    mask: Path | None
    c2w: np.ndarray  # (4, 4) OpenGL camera-to-world, the capture's coordinates
    camera: dict  # intrinsics keys for nerf_synthetic._intrinsics (fl_x, fl_y, cx, cy, w, h, ...)
    distortion: np.ndarray  # (5,) k1, k2, p1, p2, k3
    where: str  # for messages
    downscaled: bool = False  # image read from an images_k folder (already k times smaller)


@dataclass
class Capture:
    format: str  # "nerfstudio", "instant-ngp", "colmap"
    path: Path  # the json file, or the COLMAP model folder
    frames: list  # Frame, sorted by image file name
    splits: dict  # split -> frame indices
    points: np.ndarray | None = None  # (P, 3) sparse points, capture coordinates
    object_box: np.ndarray | None = None  # (2, 3) a bound the format itself gives (instant-NGP)
    extra: dict = field(default_factory=dict)
    hull: np.ndarray | None = None  # the masks' visual hull's bounds, once worked out


# ---- finding the format --------------------------------------------------------------------

def dataset_format(path) -> tuple[str, Path]:
    """("nerf-synthetic" | "nerfstudio" | "instant-ngp" | "colmap", the folder, json or model
    folder to read) for a ``--data`` path; a one-line UserError if it is none of them."""
    path = Path(path)
    if not path.exists():
        raise UserError(f"--data {path}: no such file or folder")
    if path.is_file():
        if path.suffix.lower() != ".json":
            raise UserError(f"--data {path}: not a transforms.json, a NeRF-synthetic folder or a "
                            "COLMAP folder")
        if path.name.startswith("transforms_"):
            return "nerf-synthetic", path.parent
        return _json_format(_read_json(path)), path
    if (path / "transforms_train.json").is_file():
        return "nerf-synthetic", path
    if (path / CAPTURE_JSON).is_file():
        return _json_format(_read_json(path / CAPTURE_JSON)), path / CAPTURE_JSON
    for model in (path, path / "sparse" / "0", path / "sparse"):
        if model.is_dir() and colmap.model_files(model):
            return "colmap", model
    raise UserError(f"--data {path}: found none of transforms_train.json (NeRF-synthetic), "
                    "transforms.json (nerfstudio / instant-NGP), sparse/0/ (COLMAP) in it")


def _json_format(meta: dict) -> str:
    if "camera_model" not in meta and any(k in meta for k in ("aabb_scale", "scale", "offset")):
        return "instant-ngp"
    return "nerfstudio"


def is_capture(path) -> bool:
    return dataset_format(path)[0] != "nerf-synthetic"


# ---- reading -------------------------------------------------------------------------------

def load_split(path, split: str, background=(1.0, 1.0, 1.0), downscale: int = 1,
               object_box=None) -> Split:
    """Split ``split`` of the dataset at ``path`` (any format above), poses normalized into the
    scene box (captures; see the module docstring), as a :class:`nerf_synthetic.Split`."""
    kind, where = dataset_format(path)
    if kind == "nerf-synthetic":
        return nerf_synthetic.load_split(where, split, background=background, downscale=downscale)
    if split not in nerf_synthetic.SPLITS:
        raise ValueError(f"unknown split {split!r}")
    bg = _background(background)
    downscale = _downscale(downscale)
    capture = read_capture(path, downscale)
    normalization, box, how = capture_normalization(capture, object_box)
    frames = [capture.frames[i] for i in capture.splits[split]]
    s, offset = normalization["scale"], np.asarray(normalization["offset"])

    images = alpha = None
    c2w = np.zeros((len(frames), 4, 4), np.float32)
    intrinsics = np.zeros((len(frames), 4), np.float32)
    distortion = np.zeros((len(frames), 5), np.float32)
    names, size = [], None
    for i, frame in enumerate(frames):
        rgb, a = _read_image(frame.image)
        if frame.mask is not None:
            a = _read_mask(frame.mask, rgb.shape[:2], frame.image)
        k = 1 if frame.downscaled else downscale
        if size is None:
            size = rgb.shape[:2]
            h, w = size[0] // k, size[1] // k
            if h == 0 or w == 0:
                raise UserError(f"{frame.image}: {size[1]}x{size[0]} image is smaller than downscale {k}")
            images = np.empty((len(frames), h, w, 3), np.float32)
            alpha = np.empty((len(frames), h, w), np.float32)
        elif rgb.shape[:2] != size:
            raise UserError(f"{frame.image}: image is {rgb.shape[1]}x{rgb.shape[0]}, but {names[0]} "
                            f"is {size[1]}x{size[0]} (picawarp needs one image size per capture)")
        images[i], alpha[i] = composite_downscaled(rgb, a, bg, k)
        intrinsics[i] = np.asarray(_intrinsics(frame.camera, {}, size, frame.where), np.float32) / k
        m = frame.c2w.copy()
        m[:3, 3] = s * (m[:3, 3] - offset)
        c2w[i] = m
        distortion[i] = frame.distortion
        names.append(str(frame.image))
    return Split(
        images=torch.from_numpy(images), alpha=torch.from_numpy(alpha),
        c2w=torch.from_numpy(c2w), intrinsics=torch.from_numpy(intrinsics),
        H=images.shape[1], W=images.shape[2], file_names=names, split=split,
        transforms_path=capture.path, background=bg, box=torch.tensor(box, dtype=torch.float32),
        normalization=normalization,
        distortion=torch.from_numpy(distortion) if np.any(distortion != 0) else None,
        capture={"format": capture.format, "normalized_by": how, **capture.extra},
    )


def _downscale(k) -> int:
    if isinstance(k, bool) or not isinstance(k, numbers.Integral) or k < 1:
        raise UserError(f"downscale must be a positive integer, not {k!r}")
    return int(k)


_CACHE: dict = {}


def read_capture(path, downscale: int = 1) -> Capture:
    """The frames, split and sparse points of a capture (nerfstudio, instant-NGP or COLMAP)."""
    kind, where = dataset_format(path)
    info = os.stat(where)
    stamp = (kind, str(Path(where).resolve()), info.st_mtime_ns, info.st_size, downscale)
    if stamp not in _CACHE:
        if kind == "colmap":
            _CACHE[stamp] = _read_colmap(where, downscale)
        elif kind in ("nerfstudio", "instant-ngp"):
            _CACHE[stamp] = _read_transforms(where, kind, downscale)
        else:
            raise UserError(f"{path} is a NeRF-synthetic folder, not a capture")
    return _CACHE[stamp]


def _number(meta: dict, frame: dict, key: str, where: str, default=None):
    value = frame.get(key, meta.get(key, default))
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise UserError(f"{where}: '{key}' must be a finite number, not {value!r}")
    return float(value)


def _camera_model(meta: dict, frame: dict, where: str, kind: str) -> np.ndarray:
    """The frame's distortion (k1, k2, p1, p2, k3); refuses models picawarp does not handle."""
    if kind == "instant-ngp" and frame.get("is_fisheye", meta.get("is_fisheye", False)):
        raise UserError(f"{where}: 'is_fisheye' cameras are not supported (only pinhole cameras "
                        "with k1 k2 p1 p2)")
    model = frame.get("camera_model", meta.get("camera_model"))
    if model is not None and model not in SUPPORTED_CAMERA_MODELS:
        raise UserError(f"{where}: camera_model {model!r} is not supported; supported: "
                        f"{', '.join(SUPPORTED_CAMERA_MODELS)}")
    k4 = _number(meta, frame, "k4", where, 0.0)
    if k4:
        raise UserError(f"{where}: 'k4' = {k4:g}: only OpenCV's k1 k2 k3 p1 p2 are supported "
                        "(k4 belongs to fisheye and FULL_OPENCV models)")
    coeffs = np.array([_number(meta, frame, k, where, 0.0) for k in DISTORTION_KEYS], np.float64)
    if model in ("PINHOLE", "SIMPLE_PINHOLE") and np.any(coeffs != 0):
        pass  # nerfstudio applies given coefficients whatever the model is called; so do we
    return coeffs


def _split_lists(meta: dict, frames: list, path: Path) -> dict | None:
    """Frame indices by split from train/val/test_filenames, or None where none is given."""
    given = {s: meta.get(f"{s}_filenames") for s in nerf_synthetic.SPLITS}
    if all(v is None for v in given.values()):
        return None
    index = {os.path.normpath(f.camera["_file_path"]): i for i, f in enumerate(frames)}
    splits = {}
    for s, names in given.items():
        if names is None:
            continue
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise UserError(f"{path}: '{s}_filenames' must be a list of file names")
        if not names:
            raise UserError(f"{path}: '{s}_filenames' is empty")
        picked = []
        for j, name in enumerate(names):
            i = index.get(os.path.normpath(name))
            if i is None:
                raise UserError(f"{path}: {s}_filenames[{j}] = {name!r} is no frame's file_path")
            picked.append(i)
        splits[s] = picked
    if "train" not in splits:
        raise UserError(f"{path}: val/test_filenames are given but 'train_filenames' is not")
    if "val" not in splits and "test" not in splits:
        raise UserError(f"{path}: 'train_filenames' is given but neither 'val_filenames' nor "
                        "'test_filenames'")
    splits.setdefault("val", splits.get("test"))
    splits.setdefault("test", splits["val"])
    return splits


def interval_split(n: int, where) -> dict:
    """nerfstudio's interval split of n frames (sorted by name): 0, 8, 16, ... to val and test."""
    if n < 2:
        raise UserError(f"{where}: a capture needs at least 2 frames (one to train, one to test)")
    held = [i for i in range(n) if i % EVAL_INTERVAL == 0]
    return {"train": [i for i in range(n) if i % EVAL_INTERVAL], "val": held, "test": held}


def _sibling(folder: Path, relative: str, k: int) -> Path | None:
    """``images/a.png`` -> ``images_k/a.png`` (under ``folder``) where that file exists."""
    parts = Path(relative).parts
    parts = parts[1:] if parts and parts[0] == "." else parts
    if k == 1 or len(parts) < 2:
        return None
    candidate = folder.joinpath(f"{parts[0]}_{k}", *parts[1:])
    return candidate if candidate.is_file() else None


def _read_transforms(path: Path, kind: str, downscale: int) -> Capture:
    meta = _read_json(path)
    folder = path.parent
    raw = meta.get("frames")
    if not isinstance(raw, list):
        raise UserError(f"{path}: missing key 'frames' (a list of frames)")
    if not raw:
        raise UserError(f"{path}: 'frames' is empty")
    frames = []
    for i, frame in enumerate(raw):
        where = f"{path}: frames[{i}]"
        if not isinstance(frame, dict):
            raise UserError(f"{where} is not an object")
        c2w = _matrix(frame, where)
        image = _image_path(folder, frame, where)
        camera = {k: frame.get(k, meta.get(k)) for k in
                  ("fl_x", "fl_y", "cx", "cy", "w", "h", "camera_angle_x", "camera_angle_y")}
        camera = {k: v for k, v in camera.items() if v is not None}
        _intrinsics(camera, {}, (1, 1), where)  # the keys' presence and values, checked now
        camera["_file_path"] = frame["file_path"]
        distortion = _camera_model(meta, frame, where, kind)
        mask = None
        if frame.get("mask_path") is not None:
            if not isinstance(frame["mask_path"], str) or not frame["mask_path"]:
                raise UserError(f"{where}: 'mask_path' must be a file name, not {frame['mask_path']!r}")
            mask = _image_path(folder, {"file_path": frame["mask_path"]}, where + " mask_path")
        small = _sibling(folder, os.path.relpath(image, folder), downscale)
        if small is not None:
            image = small
            if mask is not None:
                mask = _sibling(folder, os.path.relpath(mask, folder), downscale) or mask
            if "w" not in camera and "camera_angle_x" not in camera:
                raise UserError(f"{where}: images from {small.parent.name}/ need 'w' and 'h' "
                                "(the size fl_x, cx... refer to)")
        frames.append(Frame(image, mask, c2w, camera, distortion, where, downscaled=small is not None))
    order = sorted(range(len(frames)), key=lambda i: str(frames[i].camera["_file_path"]))
    frames = [frames[i] for i in order]
    splits = _split_lists(meta, frames, path) or interval_split(len(frames), path)
    points = _ply_points(folder, meta, path) if meta.get("ply_file_path") is not None else None
    extra, object_box = {}, None
    if kind == "instant-ngp":
        object_box, extra = _ngp_bound(meta, path)
    return Capture(kind, path, frames, splits, points, object_box, extra)


def _ngp_bound(meta: dict, path: Path):
    """instant-NGP's unit cube in the capture's coordinates, and its aabb_scale."""
    scale = meta.get("scale", NGP_DEFAULT_SCALE)
    offset = meta.get("offset", list(NGP_DEFAULT_OFFSET))
    aabb = meta.get("aabb_scale", 1)
    ok = (isinstance(scale, (int, float)) and not isinstance(scale, bool) and math.isfinite(scale)
          and scale > 0)
    if not ok:
        raise UserError(f"{path}: 'scale' must be a positive number, not {scale!r}")
    try:
        offset = np.asarray(offset, np.float64)
    except (TypeError, ValueError):
        offset = np.zeros(0)
    if offset.shape != (3,) or not np.all(np.isfinite(offset)):
        raise UserError(f"{path}: 'offset' must be [x, y, z], not {meta.get('offset')!r}")
    if isinstance(aabb, bool) or not isinstance(aabb, (int, float)) or not aabb >= 1 or \
            not math.isfinite(aabb):
        raise UserError(f"{path}: 'aabb_scale' must be a number >= 1 (a power of two up to 128), "
                        f"not {aabb!r}")
    # x_ngp[j] = scale * x[(j + 1) % 3] + offset[j]: capture axis a is instant-NGP's axis (a - 1) % 3
    ngp_axis = [(a - 1) % 3 for a in range(3)]
    lo = (0.0 - offset[ngp_axis]) / scale
    hi = (1.0 - offset[ngp_axis]) / scale
    return np.stack([lo, hi]), {"aabb_scale": float(aabb), "ngp_scale": float(scale),
                                "ngp_offset": offset.tolist()}


def _ply_points(folder: Path, meta: dict, path: Path) -> np.ndarray:
    import trimesh

    name = meta["ply_file_path"]
    ply = _image_path(folder, {"file_path": name}, f"{path}: ply_file_path") if isinstance(name, str) \
        else None
    if ply is None:
        raise UserError(f"{path}: 'ply_file_path' must be a file name")
    try:
        points = np.asarray(trimesh.load(ply, process=False).vertices, np.float64).reshape(-1, 3)
    except Exception as e:  # trimesh raises many kinds for unreadable files
        raise UserError(f"{ply}: cannot read the sparse points ({type(e).__name__}: {e})") from None
    return points[np.all(np.isfinite(points), axis=1)]


def _read_colmap(model_folder: Path, downscale: int) -> Capture:
    model = colmap.read_model(model_folder)
    # the capture's folder: sparse/0 -> its grandparent, sparse -> its parent, else the model's
    root = next((r for r in (model_folder, model_folder.parent, model_folder.parent.parent)
                 if (r / "images").is_dir()), model_folder)
    images_dir = root / "images"
    if not images_dir.is_dir():
        raise UserError(f"{model_folder}: no images/ folder beside the model (looked in {root})")
    small_dir = root / f"images_{downscale}"
    use_small = downscale > 1 and small_dir.is_dir()
    masks_dir = root / "masks"
    frames = []
    for image in model.images.values():
        where = f"{model_folder}: image {image.name!r}"
        cam = model.cameras[image.camera_id]
        (fx, fy, cx, cy), distortion = colmap.pinhole_and_distortion(cam, where)
        path = (small_dir if use_small else images_dir) / image.name
        if not path.is_file():
            raise UserError(f"{where}: image file {path} not found")
        mask = None
        for candidate in (masks_dir / f"{image.name}.png", masks_dir / Path(image.name).with_suffix(".png")):
            if candidate.is_file():
                mask = candidate
                break
        if use_small and mask is not None:
            small_mask = root / f"masks_{downscale}" / mask.relative_to(masks_dir)
            mask = small_mask if small_mask.is_file() else mask
        camera = {"fl_x": fx, "fl_y": fy, "cx": cx, "cy": cy, "w": cam.width, "h": cam.height,
                  "_file_path": image.name}
        frames.append(Frame(path, mask, colmap.camera_to_world(image), camera,
                            np.asarray(distortion, np.float64), where, downscaled=use_small))
    frames.sort(key=lambda f: f.camera["_file_path"])
    return Capture("colmap", model_folder, frames, interval_split(len(frames), model_folder),
                   model.points if len(model.points) else None)


def _read_mask(path: Path, size, image: Path) -> np.ndarray:
    rgb, a = _read_image(path)
    if rgb.shape[:2] != tuple(size):
        raise UserError(f"{path}: mask is {rgb.shape[1]}x{rgb.shape[0]}, but its image {image} is "
                        f"{size[1]}x{size[0]}")
    return rgb[..., 0] * a  # a grey mask (or its alpha, for an RGBA one)


# ---- normalization -------------------------------------------------------------------------

def capture_normalization(capture: Capture, object_box=None):
    """({"scale", "offset"}, scene box (2, 3), what bounded the object) (module docstring)."""
    if object_box is not None:
        bound, how = _box_array(object_box), "--capture-box"
    elif capture.object_box is not None:
        bound, how = capture.object_box, "instant-NGP's unit cube (scale, offset)"
    elif any(f.mask is not None for f in capture.frames):
        if capture.hull is None:
            capture.hull = mask_hull_bounds(capture.frames)
        bound, how = capture.hull, "the masks' visual hull"
    elif capture.points is not None and len(capture.points) >= 8:
        bound, how = point_bounds(capture.points), "the sparse points"
    else:
        bound, how = camera_bounds(capture.frames), "the cameras' common view"
    lo, hi = np.asarray(bound, np.float64)
    offset = 0.5 * (lo + hi)
    half = 0.5 * float(np.max(hi - lo))
    if not half > 0 or not math.isfinite(half):
        raise UserError(f"{capture.path}: the object's bound from {how} is empty")
    scale = 1.0 / half
    box = np.stack([scale * (lo - offset) - MARGIN, scale * (hi - offset) + MARGIN])
    return {"scale": scale, "offset": offset.tolist()}, box, how


def _box_array(box) -> np.ndarray:
    b = np.asarray(box, np.float64).reshape(-1)
    if b.shape != (6,) or not np.all(np.isfinite(b)) or np.any(b[:3] >= b[3:]):
        raise UserError(f"--capture-box {list(box)}: expected lo_x lo_y lo_z hi_x hi_y hi_z with lo < hi")
    return np.stack([b[:3], b[3:]])


def point_bounds(points: np.ndarray) -> np.ndarray:
    lo, hi = np.percentile(points, 1, axis=0), np.percentile(points, 99, axis=0)
    grow = 0.05 * (hi - lo)
    return np.stack([lo - grow, hi + grow])


def look_at_centre(c2w: np.ndarray) -> np.ndarray:
    """The point nearest (least squares) to every camera's optical axis; the cameras' mean
    position where the axes are (nearly) parallel."""
    eyes, forward = c2w[:, :3, 3], -c2w[:, :3, 2]
    forward = forward / np.linalg.norm(forward, axis=1, keepdims=True)
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for o, d in zip(eyes, forward):
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ o
    if np.linalg.cond(A) > 1e6:
        return eyes.mean(0)
    return np.linalg.solve(A, b)


def camera_bounds(frames: list) -> np.ndarray:
    c2w = np.stack([f.c2w for f in frames])
    centre = look_at_centre(c2w)
    distance = float(np.median(np.linalg.norm(c2w[:, :3, 3] - centre, axis=1)))
    size = _image_size(frames[0])
    fx, fy, _, _ = _intrinsics(frames[0].camera, {}, size, frames[0].where)
    fx, fy = fx / size[1], fy / size[0]  # focal lengths over the image's width and height
    half = distance * 0.5 * min(1.0 / fx, 1.0 / fy)
    if not half > 0:
        half = max(distance, 1e-6)
    return np.stack([centre - half, centre + half])


def _image_size(frame: Frame):
    """(H, W) of a frame's image, from the file's header."""
    from PIL import Image

    try:
        with Image.open(frame.image) as im:
            return im.size[1], im.size[0]
    except Exception as e:  # Pillow raises many kinds for unreadable files
        raise UserError(f"{frame.image}: cannot read image ({type(e).__name__}: {e})") from None


def mask_hull_bounds(frames: list) -> np.ndarray:
    """Bounds of the masks' visual hull: voxels (64^3 over a cube around the cameras' common
    centre, then again over the first pass's bounds) inside the mask of every view whose image
    they fall in, and in at least half the views' images."""
    views = []
    for f in frames:
        if f.mask is None:
            continue
        mask = _read_mask(f.mask, _image_size(f), f.image)
        step = max(1, mask.shape[1] // HULL_MASK_WIDTH)
        K = np.asarray(_intrinsics(f.camera, {}, mask.shape, f.where), np.float64)
        views.append((_dilate(mask[::step, ::step] >= 0.5), K / step, f.c2w, f.distortion))
    c2w = np.stack([v[2] for v in views])
    centre = look_at_centre(c2w)
    radius = float(np.max(np.linalg.norm(c2w[:, :3, 3] - centre, axis=1)))
    lo, hi = centre - radius, centre + radius
    for _ in range(2):
        cell = (hi - lo) / HULL_RES
        axes = [lo[a] + (np.arange(HULL_RES) + 0.5) * cell[a] for a in range(3)]
        points = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        inside = _hull(points, views)
        if not inside.any():
            raise UserError(f"{frames[0].where.split(': frames[')[0]}: the masks' visual hull is "
                            "empty (masks that disagree with the poses?); give --capture-box")
        kept = points[inside]
        lo, hi = kept.min(0) - cell, kept.max(0) + cell
    return np.stack([lo + 0.5 * cell, hi - 0.5 * cell])


def _dilate(mask: np.ndarray) -> np.ndarray:
    """The mask grown by one pixel (8-neighbourhood): a silhouette's rim pixels, below half
    coverage, would otherwise carve the object's own boundary away in every view."""
    padded = np.pad(mask, 1)
    out = np.zeros_like(mask)
    for dy in range(3):
        for dx in range(3):
            out |= padded[dy:dy + mask.shape[0], dx:dx + mask.shape[1]]
    return out


def _hull(points: np.ndarray, views: list) -> np.ndarray:
    p = torch.from_numpy(points)
    seen = torch.zeros(len(p), dtype=torch.int32)
    out = torch.zeros(len(p), dtype=torch.bool)
    for mask, K, c2w, coeffs in views:
        R, o = torch.from_numpy(c2w[:3, :3]), torch.from_numpy(c2w[:3, 3])
        cam = (p - o) @ R  # R^T (p - o), OpenGL axes
        depth = -cam[:, 2]
        front = depth > 1e-9
        xy = torch.stack([cam[:, 0], -cam[:, 1]], -1) / depth.clamp(min=1e-9)[:, None]
        xy = distort(xy, torch.from_numpy(coeffs))
        u = xy[:, 0] * K[0] + K[2]
        v = xy[:, 1] * K[1] + K[3]
        h, w = mask.shape
        in_image = front & (u >= 0) & (u < w * 1.0) & (v >= 0) & (v < h * 1.0)
        cols = u.clamp(0, w - 1).long()
        rows = v.clamp(0, h - 1).long()
        m = torch.from_numpy(mask)[rows, cols]
        seen += in_image.int()
        out |= in_image & ~m
    return ((seen * 2 >= len(views)) & ~out).numpy()
