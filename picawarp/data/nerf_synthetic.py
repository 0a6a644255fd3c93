"""Datasets in the NeRF-synthetic (Blender) format: reading and writing.

A dataset folder holds ``transforms_{train,val,test}.json`` and the images they name::

    {"camera_angle_x": 0.69,                      # horizontal field of view, radians
     "frames": [{"file_path": "./train/r_0",      # relative to the json's folder; the
                                                  # extension may be left out (".png" added)
                 "transform_matrix": [[...], [...], [...], [...]]}, ...]}   # 4x4 camera-to-world

Cameras use OpenGL/Blender axes (+X right, +Y up, looking down -Z), as ``ops.camera_rays``
expects. Instead of ``camera_angle_x`` the instant-ngp / nerfstudio keys ``fl_x``, ``fl_y``,
``cx``, ``cy`` (pixels) with ``w``, ``h`` (the image size they refer to) are accepted, at the
top level or per frame (a frame's keys win). Intrinsics come out as (fx, fy, cx, cy) in pixels
of the loaded (possibly downscaled) images, pixel centres at +0.5:

    fx = 0.5 W / tan(0.5 camera_angle_x)   (or fl_x W / w),   fy = fl_y H / h, else
         0.5 H / tan(0.5 camera_angle_y), else fx;   cx = cx W / w, else W / 2 (cy alike).

picawarp's own keys (written by ``picawarp.scenes``; optional, ignored by other tools):

* ``"picawarp_box": [[x0, y0, z0], [x1, y1, z1]]``: the axis-aligned scene box (lo, hi) the
  scene lies in, in world units; without it :data:`DEFAULT_BOX` (NeRF-synthetic's [-1.5, 1.5]^3).
* ``"picawarp_normalization": {"scale": s, "offset": [ox, oy, oz]}``: the similarity that
  mapped the source mesh into the scene, ``x_scene = s * (x_mesh - offset)`` (so
  ``x_mesh = x_scene / s + offset``).

Images may be RGBA or RGB (or grey), 8- or 16-bit (Pillow reads 16-bit colour PNGs at 8-bit
precision; 16-bit grey keeps all 16 bits). Colour is composited on ``background`` with the
image's straight alpha: ``c = a rgb + (1 - a) bg``.
"""

from __future__ import annotations

import json
import math
import numbers
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from picawarp.checks import UserError, check_memory
from picawarp.data.cameras import CameraPath
from picawarp.files import atomic_path

SPLITS = ("train", "val", "test")
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".PNG", ".JPG", ".JPEG", ".webp")
DEFAULT_BOX = ((-1.5, -1.5, -1.5), (1.5, 1.5, 1.5))
BOX_KEY = "picawarp_box"
NORMALIZATION_KEY = "picawarp_normalization"


@dataclass
class Split:
    """One split of a dataset, as tensors ready for training (float32, CPU)."""

    images: torch.Tensor  # (N, H, W, 3) colour composited on ``background``
    alpha: torch.Tensor  # (N, H, W) opacity (all ones for images without alpha)
    c2w: torch.Tensor  # (N, 4, 4) camera-to-world, OpenGL axes
    intrinsics: torch.Tensor  # (N, 4) fx, fy, cx, cy in pixels of these images
    H: int
    W: int
    file_names: list[str]  # the image files read, in frame order
    split: str  # the split asked for
    transforms_path: Path  # the json actually read (val may fall back to test)
    background: tuple[float, float, float]
    box: torch.Tensor = field(default_factory=lambda: torch.tensor(DEFAULT_BOX))  # (2, 3) lo, hi
    normalization: dict | None = None  # {"scale": s, "offset": [3]} or None
    distortion: torch.Tensor | None = None  # (N, 5) k1 k2 p1 p2 k3 (picawarp.data.distortion), or None
    capture: dict | None = None  # a capture's format and what bounded it (picawarp.data.captures)

    def __len__(self) -> int:
        return self.images.shape[0]


# ---- reading -------------------------------------------------------------------------------

def load_split(root, split: str, background=(1.0, 1.0, 1.0), downscale: int = 1) -> Split:
    """Read split ``split`` of the NeRF-synthetic dataset in folder ``root``.

    ``background``: RGB in [0, 1] (or one grey value) the images are composited on.
    ``downscale``: integer factor k; each k x k block is area-averaged (premultiplied colour and
    alpha averaged, then composited), rows and columns past a multiple of k are cropped, and
    the intrinsics are divided by k. A missing ``transforms_val.json`` falls back to
    ``transforms_test.json`` (``Split.transforms_path`` says which file was read).
    Every problem with the files raises :class:`picawarp.cli.UserError` naming the file.
    """
    bg = _background(background)
    if isinstance(downscale, bool) or not isinstance(downscale, numbers.Integral) or downscale < 1:
        raise UserError(f"downscale must be a positive integer, not {downscale!r}")
    downscale = int(downscale)
    path = transforms_path(root, split)
    meta = _read_json(path)
    frames = meta.get("frames")
    if not isinstance(frames, list):
        raise UserError(f"{path}: missing key 'frames' (a list of frames)")
    if not frames:
        raise UserError(f"{path}: 'frames' is empty")

    images = alpha = None
    c2w = np.zeros((len(frames), 4, 4), np.float32)
    intrinsics = np.zeros((len(frames), 4), np.float32)
    names, size = [], None
    for i, frame in enumerate(frames):
        where = f"{path}: frames[{i}]"
        if not isinstance(frame, dict):
            raise UserError(f"{where} is not an object")
        c2w[i] = _matrix(frame, where)
        image_path = _image_path(path.parent, frame, where)
        width, height = image_size(image_path)  # from the header: nothing decoded yet
        if size is None:
            size = (height, width)
            h, w = size[0] // downscale, size[1] // downscale
            if h == 0 or w == 0:
                raise UserError(f"{image_path}: {size[1]}x{size[0]} image is smaller than downscale {downscale}")
            check_memory(len(frames) * h * w * LOADED_BYTES_PER_PIXEL + height * width * DECODE_BYTES_PER_PIXEL,
                         f"{path.name}'s {len(frames)} images of {width}x{height}"
                         + (f" downscaled by {downscale}" if downscale > 1 else ""), "--downscale", "raise")
            images = np.empty((len(frames), h, w, 3), np.float32)
            alpha = np.empty((len(frames), h, w), np.float32)
        if (height, width) != size:
            raise UserError(f"{image_path}: image is {width}x{height}, "
                            f"but {names[0]} is {size[1]}x{size[0]}")
        rgb, a = _read_image(image_path)
        if rgb.shape[:2] != size:  # a header that does not tell the decoded size
            raise UserError(f"{image_path}: image decodes to {rgb.shape[1]}x{rgb.shape[0]}, but its "
                            f"header says {width}x{height}")
        images[i], alpha[i] = composite_downscaled(rgb, a, bg, downscale)
        intrinsics[i] = np.asarray(_intrinsics(meta, frame, size, where), np.float32) / downscale
        names.append(str(image_path))

    return Split(
        images=torch.from_numpy(images), alpha=torch.from_numpy(alpha),
        c2w=torch.from_numpy(c2w), intrinsics=torch.from_numpy(intrinsics),
        H=images.shape[1], W=images.shape[2], file_names=names, split=split,
        transforms_path=path, background=bg, box=_box(meta, path),
        normalization=read_normalization(meta, path),
    )


def load_cameras(root, split: str, downscale: int = 1):
    """The cameras of split ``split`` (a :class:`picawarp.data.cameras.CameraPath`) without
    reading its images: poses and intrinsics as :func:`load_split` gives them, the image size
    from the first image's header."""
    from PIL import Image

    path = transforms_path(root, split)
    meta = _read_json(path)
    frames = meta.get("frames")
    if not isinstance(frames, list) or not frames:
        raise UserError(f"{path}: missing key 'frames' (a non-empty list of frames)")
    c2w = np.zeros((len(frames), 4, 4))
    intrinsics = np.zeros((len(frames), 4))
    size = None
    for i, frame in enumerate(frames):
        where = f"{path}: frames[{i}]"
        if not isinstance(frame, dict):
            raise UserError(f"{where} is not an object")
        c2w[i] = _matrix(frame, where)
        if size is None:
            image_path = _image_path(path.parent, frame, where)
            try:
                with Image.open(image_path) as image:
                    size = image.size[::-1]
            except Exception as e:  # Pillow raises many kinds for unreadable files
                raise UserError(f"{image_path}: cannot read image ({type(e).__name__})") from None
        intrinsics[i] = np.asarray(_intrinsics(meta, frame, size, where)) / downscale
    return CameraPath(c2w, intrinsics, size[0] // downscale, size[1] // downscale)


def transforms_path(root, split: str) -> Path:
    """``root/transforms_{split}.json``; for a missing val split, the test split's file."""
    root = Path(root)
    if not root.is_dir():
        raise UserError(f"dataset folder {root} does not exist" if not root.exists()
                        else f"dataset path {root} is not a folder")
    path = root / f"transforms_{split}.json"
    if path.is_file():
        return path
    fallback = root / "transforms_test.json"
    if split == "val" and fallback.is_file():
        return fallback
    raise UserError(f"{path}: transforms file not found")


def composite_downscaled(rgb: np.ndarray, a: np.ndarray, background, k: int = 1):
    """Area-average (H, W, 3) straight colour and (H, W) alpha by k, composite on ``background``.

    c = mean(a rgb) + (1 - mean(a)) bg over each k x k block; returns (colour, alpha) float32.
    """
    h, w = rgb.shape[0] // k, rgb.shape[1] // k
    premult = (rgb[: h * k, : w * k] * a[: h * k, : w * k, None]).astype(np.float32)
    a = a[: h * k, : w * k].astype(np.float32)
    if k > 1:
        premult = premult.reshape(h, k, w, k, 3).mean(axis=(1, 3))
        a = a.reshape(h, k, w, k).mean(axis=(1, 3))
    color = premult + (1.0 - a[..., None]) * np.asarray(background, np.float32)
    return color, a


def _background(background) -> tuple[float, float, float]:
    try:
        values = np.asarray(background, np.float64)
    except (TypeError, ValueError):
        values = np.zeros(0)
    if values.ndim == 0:
        values = np.full(3, values)
    if values.shape != (3,) or not np.all(np.isfinite(values)):
        raise UserError(f"background must be an RGB triple, not {background!r}")
    return tuple(float(v) for v in values)


def _read_json(path: Path) -> dict:
    try:
        with open(path, encoding="utf-8") as f:
            meta = json.load(f)
    except json.JSONDecodeError as e:
        raise UserError(f"{path}: malformed JSON ({e.msg} at line {e.lineno} column {e.colno})") from None
    except RecursionError:
        raise UserError(f"{path}: JSON nested too deeply to be a transforms file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise UserError(f"{path}: cannot read ({e})") from None
    if not isinstance(meta, dict):
        raise UserError(f"{path}: expected a JSON object at the top level")
    return meta


def _matrix(frame: dict, where: str) -> np.ndarray:
    """frame's transform_matrix as a 4x4 (a 3x4 gets the row 0 0 0 1)."""
    if "transform_matrix" not in frame:
        raise UserError(f"{where}: missing key 'transform_matrix'")
    try:
        m = np.asarray(frame["transform_matrix"], dtype=np.float64)
    except (TypeError, ValueError):
        raise UserError(f"{where}: transform_matrix is not a matrix of numbers") from None
    if m.shape == (3, 4):
        m = np.vstack([m, [0.0, 0.0, 0.0, 1.0]])
    if m.shape != (4, 4):
        raise UserError(f"{where}: transform_matrix has shape {m.shape}, expected 4x4")
    if not np.all(np.isfinite(m)):
        raise UserError(f"{where}: transform_matrix has non-finite entries")
    if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        raise UserError(f"{where}: transform_matrix's last row is {m[3].tolist()}, expected [0, 0, 0, 1]")
    if np.abs(m).max() > FLOAT32_MAX:
        raise UserError(f"{where}: transform_matrix has an entry beyond float32's range "
                        f"({np.abs(m).max():.3g})")
    axes = np.linalg.norm(m[:3, :3], axis=0)
    det = float(np.linalg.det(m[:3, :3]))
    if axes.min() <= 0 or abs(det) < 1e-6 * float(np.prod(axes)):
        raise UserError(f"{where}: transform_matrix's rotation is singular (determinant {det:.3g}): "
                        "a camera needs three independent axes")
    return m


FLOAT32_MAX = 3.4e38


def _image_path(folder: Path, frame: dict, where: str) -> Path:
    """The image file of a frame: file_path as given, else with a known extension appended."""
    name = frame.get("file_path")
    if not isinstance(name, str) or not name:
        raise UserError(f"{where}: missing key 'file_path'")
    base = folder / name
    root = folder.resolve()
    if Path(name).is_absolute() or root not in (root / name).resolve().parents:
        raise UserError(f"{where}: file_path {name!r} leaves the dataset folder {folder} (images "
                        "must lie inside it)")
    if base.is_file():
        return base
    for ext in IMAGE_EXTENSIONS:
        candidate = folder / (name + ext)
        if candidate.is_file():
            return candidate
    raise UserError(f"{where}: image {base} not found (nor with {', '.join(IMAGE_EXTENSIONS[:3])}, ...)")


# Memory a split takes as it loads: each view's colour and alpha in float32 (16 bytes a pixel
# of the loaded size) and, one image at a time, the decoded file in its working copies (its
# 8- or 16-bit pixels, them as float32, the straight colour, alpha and premultiplied colour).
LOADED_BYTES_PER_PIXEL = 16
DECODE_BYTES_PER_PIXEL = 56

# The most pixels one dataset image may have: Pillow's decompression-bomb limit (a 9459 x 9459
# image; Pillow itself warns above it and refuses twice it). A small file can decode to a huge
# image (a 140 KB grey PNG to 12000 x 12000: 2.3 GB as float32 colour and alpha), so the size
# is read from the file's header and checked before anything is decoded.
MAX_IMAGE_PIXELS = 89_478_485


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image from its header alone (Pillow opens files lazily). An image
    of more than :data:`MAX_IMAGE_PIXELS` pixels is refused here, before any decoding."""
    import re
    import warnings

    from PIL import Image

    try:
        with warnings.catch_warnings():  # the size is checked here, against the same limit
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(path) as im:
                width, height = im.size
    except Image.DecompressionBombError as e:  # over twice the limit: no size object comes back
        found = re.search(r"\((\d+) pixels\)", str(e))
        pixels = f"{int(found.group(1)):,} pixels" if found else f"over {2 * MAX_IMAGE_PIXELS:,} pixels"
        raise UserError(f"{path}: image of {pixels}, more than the {MAX_IMAGE_PIXELS:,} a dataset "
                        "image may have: refused before decoding (a decompression bomb?)") from None
    except Exception as e:  # Pillow raises many kinds for unreadable files
        raise UserError(f"{path}: cannot read image ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None
    if width * height > MAX_IMAGE_PIXELS:
        raise UserError(f"{path}: image is {width}x{height} ({width * height:,} pixels), more than the "
                        f"{MAX_IMAGE_PIXELS:,} a dataset image may have: refused before decoding")
    return width, height


def _read_image(path: Path):
    """(H, W, 3) straight colour and (H, W) alpha in [0, 1], float32."""
    import imageio.v3 as iio

    try:
        img = np.asarray(iio.imread(path, plugin="pillow"))
    except Exception as e:  # imageio raises many kinds for unreadable files
        raise UserError(f"{path}: cannot read image ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None
    if img.dtype == np.uint8:
        img = img.astype(np.float32) / 255.0
    elif img.dtype == np.uint16:
        img = img.astype(np.float32) / 65535.0
    elif img.dtype.kind == "f":
        img = img.astype(np.float32)
    else:
        raise UserError(f"{path}: unsupported pixel type {img.dtype}")
    if img.ndim == 2:
        img = img[..., None]
    if img.ndim != 3 or img.shape[2] not in (1, 2, 3, 4):
        raise UserError(f"{path}: unsupported image shape {img.shape}")
    channels = img.shape[2]
    color = img[..., :3] if channels >= 3 else np.repeat(img[..., :1], 3, axis=2)
    alpha = img[..., -1] if channels in (2, 4) else np.ones(img.shape[:2], np.float32)
    return color, alpha


def _number(meta: dict, frame: dict, key: str, where: str):
    """A per-frame value of ``key``, else the file's, else None; must be a finite number."""
    value = frame.get(key, meta.get(key))
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise UserError(f"{where}: '{key}' must be a finite number, not {value!r}")
    return float(value)


def _intrinsics(meta: dict, frame: dict, size, where: str):
    """(fx, fy, cx, cy) in pixels of an image of ``size`` (H, W) (see the module docstring)."""
    H, W = size
    get = lambda key: _number(meta, frame, key, where)  # noqa: E731
    for key in ("w", "h", "fl_x", "fl_y"):
        if get(key) is not None and not get(key) > 0:
            raise UserError(f"{where}: '{key}' = {get(key):g} must be positive")
    sx = W / get("w") if get("w") else 1.0
    sy = H / get("h") if get("h") else 1.0

    def focal(fl_key, angle_key, extent, scale):
        if get(fl_key) is not None:
            return get(fl_key) * scale
        angle = get(angle_key)
        if angle is None:
            return None
        if not 0.0 < angle < math.pi:
            raise UserError(f"{where}: '{angle_key}' = {angle} is not an angle in (0, pi) radians")
        return 0.5 * extent / math.tan(0.5 * angle)

    fx = focal("fl_x", "camera_angle_x", W, sx)
    if fx is None:
        raise UserError(f"{where}: missing key 'camera_angle_x' (or 'fl_x')")
    fy = focal("fl_y", "camera_angle_y", H, sy)
    fy = fx if fy is None else fy
    if fx <= 0 or fy <= 0:
        raise UserError(f"{where}: focal length must be positive (fx={fx}, fy={fy})")
    cx = get("cx") * sx if get("cx") is not None else 0.5 * W
    cy = get("cy") * sy if get("cy") is not None else 0.5 * H
    return fx, fy, cx, cy


def _box(meta: dict, path: Path) -> torch.Tensor:
    if BOX_KEY not in meta:
        return torch.tensor(DEFAULT_BOX, dtype=torch.float32)
    try:
        box = np.asarray(meta[BOX_KEY], dtype=np.float64)
    except (TypeError, ValueError):
        box = None
    if box is None or box.shape != (2, 3) or not np.all(np.isfinite(box)) or not np.all(box[0] < box[1]):
        raise UserError(f"{path}: '{BOX_KEY}' must be [[x0, y0, z0], [x1, y1, z1]] with lo < hi")
    return torch.tensor(box, dtype=torch.float32)


def read_normalization(meta: dict, path: Path) -> dict | None:
    norm = meta.get(NORMALIZATION_KEY)
    if norm is None:
        return None
    try:
        scale = float(norm["scale"])
        offset = [float(v) for v in norm["offset"]]
    except (TypeError, KeyError, ValueError):
        scale, offset = float("nan"), []
    if not (math.isfinite(scale) and scale > 0 and len(offset) == 3 and all(map(math.isfinite, offset))):
        raise UserError(f"{path}: '{NORMALIZATION_KEY}' must be {{\"scale\": s > 0, \"offset\": [x, y, z]}}")
    return {"scale": scale, "offset": offset}


# ---- writing -------------------------------------------------------------------------------

def write_split(root, split: str, images_rgba, c2w, camera_angle_x: float, extra: dict | None = None) -> Path:
    """Write a split the NeRF-synthetic way: ``root/split/r_{i}.png`` and ``root/transforms_{split}.json``.

    images_rgba: (N, H, W, 4) uint8, straight (not premultiplied) alpha; c2w: (N, 4, 4)
    camera-to-world (OpenGL axes); camera_angle_x: horizontal field of view in radians.
    Frames get ``"file_path": "./split/r_i"`` without extension, like the original scenes;
    ``extra`` adds top-level keys (e.g. picawarp_box). Every file is written atomically.
    Returns the json's path.
    """
    import imageio.v3 as iio

    images = np.asarray(images_rgba)
    c2w = np.asarray(c2w, dtype=np.float64)
    if images.dtype != np.uint8 or images.ndim != 4 or images.shape[3] != 4:
        raise ValueError(f"images_rgba must be (N, H, W, 4) uint8, got {images.shape} {images.dtype}")
    if c2w.shape != (images.shape[0], 4, 4):
        raise ValueError(f"c2w must be ({images.shape[0]}, 4, 4), got {c2w.shape}")
    root = Path(root)
    frames = []
    for i, (image, matrix) in enumerate(zip(images, c2w)):
        name = f"{split}/r_{i}"
        with atomic_path(root / f"{name}.png") as tmp:
            iio.imwrite(tmp, image, extension=".png")
        frames.append({"file_path": f"./{name}", "transform_matrix": matrix.tolist()})
    meta = {"camera_angle_x": float(camera_angle_x), **(extra or {}), "frames": frames}
    path = root / f"transforms_{split}.json"
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(meta, indent=4) + "\n", encoding="utf-8")
    return path
