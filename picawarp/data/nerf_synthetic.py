"""Datasets in the NeRF-synthetic (Blender) format: reading and writing.

A dataset folder holds ``transforms_{train,val,test}.json`` and the images they name::

    {"camera_angle_x": 0.69,                      # horizontal field of view, radians
     "frames": [{"file_path": "./train/r_0",      # relative to the json's folder; the
                                                  # extension may be left out (".png" added)
                 "transform_matrix": [[...], [...], [...], [...]]}, ...]}   # 4x4 camera-to-world

Cameras use OpenGL/Blender axes (+X right, +Y up, looking down -Z), as ``ops.camera_rays``
expects. Instead of ``camera_angle_x`` the instant-ngp / nerfstudio keys ``fl_x``, ``fl_y``,
``cx``, ``cy`` (pixels) with ``w``, ``h`` (the image size they refer to), and instant-NGP's
``x_fov``, ``y_fov`` (degrees) are accepted, at the top level or per frame (a frame's keys
win). Intrinsics come out as (fx, fy, cx, cy) in pixels of the loaded (possibly downscaled)
images, pixel centres at +0.5:

    fx = fl_x W / w, else 0.5 W / tan(0.5 camera_angle_x), else from x_fov alike, else fy;
    fy alike from fl_y, camera_angle_y, y_fov and H, h, else fx;   cx = cx W / w, else W / 2
    (cy alike).   (w, h: the image's own size where not given)

picawarp's own keys (written by ``picawarp.scenes``; optional, ignored by other tools):

* ``"picawarp_box": [[x0, y0, z0], [x1, y1, z1]]``: the axis-aligned scene box (lo, hi) the
  scene lies in, in world units; without it :data:`DEFAULT_BOX` (NeRF-synthetic's [-1.5, 1.5]^3).
* ``"picawarp_normalization": {"scale": s, "offset": [ox, oy, oz]}``, optionally with
  ``"rotation": [[...], [...], [...]]`` (R, by rows, a proper rotation; the identity without
  it): the similarity that mapped the source mesh into the scene, ``x_scene = s R (x_mesh -
  offset)`` (so ``x_mesh = R^T x_scene / s + offset``);
* ``"picawarp_up": {"axis": "+y", "chosen": "..."}``: the source mesh's axis that R turned to
  +Z, and how it was chosen (informative only).

Images: PNG, JPEG, WebP or any other file Pillow reads, of up to 89,478,485 pixels, RGBA, RGB,
grey, palette or CMYK (``picawarp.data.image_files``: how each is read). Colour is composited
on ``background`` with the image's straight alpha, ``c = a rgb + (1 - a) bg`` (a = 1 where the
file has no alpha).
"""

from __future__ import annotations

import json
import math
import numbers
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from picawarp.checks import UserError, check_box
from picawarp.data.cameras import CameraPath
from picawarp.data.image_files import image_size, inside_dataset, load_images
from picawarp.files import atomic_path

SPLITS = ("train", "val", "test")
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".PNG", ".JPG", ".JPEG", ".webp")
DEFAULT_BOX = ((-1.5, -1.5, -1.5), (1.5, 1.5, 1.5))
BOX_KEY = "picawarp_box"
NORMALIZATION_KEY = "picawarp_normalization"
UP_KEY = "picawarp_up"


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
    normalization: dict | None = None  # {"scale": s, "offset": [3], optionally "rotation"} or None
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

    c2w = np.zeros((len(frames), 4, 4), np.float32)
    intrinsics = np.zeros((len(frames), 4), np.float32)
    image_paths = []
    for i, frame in enumerate(frames):  # every frame checked (images from their headers) first
        where = f"{path}: frames[{i}]"
        if not isinstance(frame, dict):
            raise UserError(f"{where} is not an object")
        c2w[i] = _matrix(frame, where)
        image_paths.append(_image_path(path.parent, frame, where))
        size = image_size(image_paths[-1])[::-1]
        intrinsics[i] = np.asarray(_intrinsics(meta, frame, size, where), np.float32) / downscale
    images, alpha, _ = load_images([(p, downscale, None) for p in image_paths], bg, path.name)
    names = [str(p) for p in image_paths]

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
            size = image_size(_image_path(path.parent, frame, where))[::-1]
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
    found = find_image(folder, name, where)
    if found is None:
        raise UserError(f"{where}: image {folder / name} not found (nor with "
                        f"{', '.join(IMAGE_EXTENSIONS[:3])}, ...)")
    return found


def find_image(folder: Path, name: str, where: str) -> Path | None:
    """The file ``name`` (relative to ``folder``) names, as given or with one of
    :data:`IMAGE_EXTENSIONS` appended; None where there is none. A name that leaves ``folder``
    (absolute, through ``..`` or a symbolic link) is refused, and so is the file found where it
    does (``name + ext`` a link out of the folder: :func:`image_files.inside_dataset`)."""
    inside_dataset(folder / name, folder, f"{where}: file_path {name!r}")
    for candidate in (name, *(name + ext for ext in IMAGE_EXTENSIONS)):
        if (folder / candidate).is_file():
            return inside_dataset(folder / candidate, folder, where)
    return None


def number(meta: dict, frame: dict, key: str, where: str, default=None) -> float | None:
    """A per-frame value of ``key``, else the file's, else ``default``; a finite number (a
    JSON null counts as no value)."""
    value = next((v for v in (frame.get(key), meta.get(key), default) if v is not None), None)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise UserError(f"{where}: '{key}' must be a finite number, not {value!r}")
    return float(value)


# A focal length's keys per image axis, by priority: in pixels of the size "w" / "h" name, or
# a field of view in radians (NeRF's camera_angle_*) or degrees (instant-NGP's *_fov).
FOCAL_KEYS = {"x": ("fl_x", "camera_angle_x", "x_fov"), "y": ("fl_y", "camera_angle_y", "y_fov")}
INTRINSICS_KEYS = (*FOCAL_KEYS["x"], *FOCAL_KEYS["y"], "cx", "cy", "w", "h")


def _intrinsics(meta: dict, frame: dict, size, where: str):
    """(fx, fy, cx, cy) in pixels of an image of ``size`` (H, W) (see the module docstring)."""
    H, W = size
    get = lambda key: number(meta, frame, key, where)  # noqa: E731
    for key in ("w", "h", "fl_x", "fl_y"):
        if get(key) is not None and not get(key) > 0:
            raise UserError(f"{where}: '{key}' = {get(key):g} must be positive")
    sx = W / get("w") if get("w") else 1.0
    sy = H / get("h") if get("h") else 1.0

    def focal(axis, extent, scale):
        pixels_key, radians_key, degrees_key = FOCAL_KEYS[axis]
        if get(pixels_key) is not None:
            return finite_positive(pixels_key, get(pixels_key) * scale)
        for key, radians in ((radians_key, 1.0), (degrees_key, math.pi / 180.0)):
            if get(key) is not None:
                angle = get(key) * radians
                if not 0.0 < angle < math.pi:
                    raise UserError(f"{where}: '{key}' = {get(key):g} is not an angle in (0, "
                                    + ("pi) radians" if radians == 1.0 else "180) degrees"))
                return finite_positive(key, 0.5 * extent / math.tan(0.5 * angle))
        return None

    def finite_positive(key, f):  # the focal length in pixels, as float32 holds it
        if not (math.isfinite(f) and 0.0 < f <= FLOAT32_MAX and np.float32(f) > 0):
            raise UserError(f"{where}: '{key}' = {get(key):g} gives a focal length of {f:g} pixels, "
                            "not a finite positive number in float32 (a field of view or focal "
                            "length far out of range)")
        return f

    fx, fy = focal("x", W, sx), focal("y", H, sy)
    if fx is None and fy is None:
        raise UserError(f"{where}: missing key 'camera_angle_x' (or 'fl_x', or their y's)")
    fx, fy = (fy if fx is None else fx), (fx if fy is None else fy)  # one given: square pixels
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
    if box is None or box.shape != (2, 3):
        raise UserError(f"{path}: '{BOX_KEY}' must be [[x0, y0, z0], [x1, y1, z1]]")
    return torch.tensor(check_box(box.reshape(-1), f"{path}: '{BOX_KEY}'"), dtype=torch.float32)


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
    if norm.get("rotation") is None:
        return {"scale": scale, "offset": offset}
    try:
        rotation = np.asarray(norm["rotation"], dtype=np.float64)
    except (TypeError, ValueError):
        rotation = np.zeros(0)
    if rotation.shape != (3, 3) or not np.all(np.isfinite(rotation)) \
            or not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6) or not np.linalg.det(rotation) > 0:
        raise UserError(f"{path}: '{NORMALIZATION_KEY}' rotation must be a 3x3 rotation matrix "
                        "(3 rows, orthonormal, determinant +1)")
    return {"scale": scale, "offset": offset, "rotation": rotation.tolist()}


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
