"""Captures of real objects: nerfstudio and instant-NGP ``transforms.json``, COLMAP sparse models.

``--data`` names, besides a NeRF-synthetic folder (``transforms_train.json``, see
``picawarp.data.nerf_synthetic``):

* **nerfstudio** ``transforms.json`` (the file, or the folder holding it), as ``ns-process-data``
  writes it: camera-to-world ``transform_matrix`` per frame (OpenGL axes, as NeRF-synthetic);
  ``fl_x fl_y cx cy w h`` at the top level or per frame (a frame's keys win); ``camera_model``
  PINHOLE, SIMPLE_PINHOLE, SIMPLE_RADIAL, RADIAL or OPENCV with ``k1 k2 p1 p2`` (and ``k3``;
  or their list ``distortion_params``), which bend the rays (``picawarp.data.distortion``): the
  photos are used as taken; ``mask_path`` per frame, the mask used as alpha (the object alone
  on ``--background``); ``ply_file_path``,
  the sparse points; ``train_filenames`` / ``val_filenames`` / ``test_filenames`` where given,
  else nerfstudio's interval split: frames sorted by file name, every 8th (0, 8, 16, ...) held
  out for val and test. With ``--downscale k``, images (and masks) come from the sibling folder
  ``images_k/`` (``masks_k/``) where it exists, as ``ns-process-data`` writes them, else they
  are area-averaged in memory. Frames whose image file is missing are skipped, with one warning
  line that counts them (and left out of the split lists).
* **instant-NGP** ``transforms.json`` (``colmap2nerf.py``): recognised by ``aabb_scale``,
  ``scale``, ``offset`` or ``aabb`` without ``camera_model``, and read as instant-NGP's loader
  reads it (:func:`ngp_frames`, :func:`_ngp_bound`): frames in its natural order of file_path,
  the first ``n_frames``, those blurrier than ``sharpness_discard_threshold`` times their
  neighbours' ``sharpness`` dropped, and frames whose image is missing skipped with one warning
  line. Same cameras (``fl_x``, ``camera_angle_x``, ``x_fov`` or their y's, ``k1 k2 p1 p2``, at
  the top or per frame; ``is_fisheye`` and instant-NGP's other lenses are refused). instant-NGP
  maps a capture point x to ``x_ngp = cycle(scale x + offset)`` (its axes cycled to y, z, x)
  and expects the object in its unit cube: that cube, mapped back, is the object's bound here
  (default scale 0.33, offset 0.5: [-1.5, 1.5]^3). Keys picawarp has no use for are ignored.
* a **COLMAP** sparse model: a folder with ``sparse/0/`` (or ``sparse/``, or the model folder
  itself) holding ``cameras``, ``images`` and ``points3D`` (``.bin`` or ``.txt``) and the
  photos in ``images/`` (``images_k/`` with ``--downscale k``); masks, where present, in
  ``masks/`` as ``NAME.png`` or ``STEM.png``. Camera models SIMPLE_PINHOLE, PINHOLE,
  SIMPLE_RADIAL, RADIAL and OPENCV. The split is the interval one above. Registered images
  whose file is missing are skipped, with one warning line that counts them.

Every file a capture names (images, masks, ``images_k/`` and ``masks_k/`` siblings, sparse
points, the COLMAP model's files) must lie inside its folder, the transforms.json's or the
COLMAP capture's (a COLMAP NAME inside ``images/``), as the path to be opened resolves, symbolic
links followed: one leaving it is a one-line error naming it
(``picawarp.data.image_files.inside_dataset``).

**Normalization.** A capture's poses may be in any frame and unit. The object's bound B
(world units) is, by priority: ``object_box`` (``--capture-box``), instant-NGP's unit cube, the
visual hull of the masks (voxels inside the mask, grown by a pixel, of every view that sees
them, on two 64^3 grids, coarse then fine; masks all white, outlining nothing, left out),
the sparse points (1st to 99th percentile per axis, grown by 5%), or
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
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from picawarp.checks import UserError, check_box
from picawarp.data import colmap, nerf_synthetic
from picawarp.data.distortion import DISTORTION_KEYS, distort
from picawarp.data.image_files import image_size, inside_dataset, load_images, read_mask
from picawarp.data.nerf_synthetic import (INTRINSICS_KEYS, Split, _background, _image_path, _intrinsics,
                                          _matrix, _read_json, find_image, number)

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
    hull: np.ndarray | None = None  # the masks' visual hull's bounds (masks_hull) ...
    hull_known: bool = False  # ... once worked out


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
               object_box=None, background_model: str = "off") -> Split:
    """Split ``split`` of the dataset at ``path`` (any format above), poses normalized into the
    scene box (captures; see the module docstring; ``background_model``: the run's setting,
    which picks the bound of a capture without masks), as a :class:`nerf_synthetic.Split`."""
    kind, where = dataset_format(path)
    if kind == "nerf-synthetic":
        return nerf_synthetic.load_split(where, split, background=background, downscale=downscale)
    if split not in nerf_synthetic.SPLITS:
        raise ValueError(f"unknown split {split!r}")
    bg = _background(background)
    downscale = _downscale(downscale)
    capture = read_capture(path, downscale)
    normalization, box, how = capture_normalization(capture, object_box, background_model)
    frames = [capture.frames[i] for i in capture.splits[split]]
    s, offset = normalization["scale"], np.asarray(normalization["offset"])

    factors = [1 if frame.downscaled else downscale for frame in frames]
    images, alpha, sizes = load_images([(frame.image, k, frame.mask) for frame, k in zip(frames, factors)],
                                       bg, capture.path.name)
    intrinsics = np.array([np.asarray(_intrinsics(frame.camera, {}, size, frame.where)) / k
                           for frame, size, k in zip(frames, sizes, factors)], np.float32)
    c2w = np.stack([frame.c2w for frame in frames])
    c2w[:, :3, 3] = s * (c2w[:, :3, 3] - offset)
    c2w = c2w.astype(np.float32)
    distortion = np.stack([frame.distortion for frame in frames]).astype(np.float32)
    names = [str(frame.image) for frame in frames]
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


# nerfstudio's order of its 'distortion_params' (camera_utils.get_distortion_params)
NERFSTUDIO_DISTORTION_ORDER = ("k1", "k2", "k3", "k4", "p1", "p2")
# instant-NGP's lenses other than the pinhole with k1 k2 p1 p2 (its read_lens): the key that
# selects each
NGP_OTHER_LENSES = {"ftheta_p0": "f-theta", "latlong": "latitude-longitude",
                    "equirectangular": "equirectangular", "orthographic": "orthographic"}


def _camera_model(meta: dict, frame: dict, where: str, kind: str) -> np.ndarray:
    """The frame's distortion (k1, k2, p1, p2, k3) from its keys k1 k2 k3 p1 p2 (k4 must be 0),
    or from nerfstudio's ``distortion_params`` [k1, k2, k3, k4, p1, p2] where given (a frame's
    win over the file's). nerfstudio applies the coefficients whatever ``camera_model`` is
    called, and so does picawarp. Models and lenses picawarp does not handle are refused."""
    if kind == "instant-ngp":
        if frame.get("is_fisheye", meta.get("is_fisheye", False)):
            raise UserError(f"{where}: 'is_fisheye' cameras are not supported (only pinhole cameras "
                            "with k1 k2 p1 p2)")
        for key, lens in NGP_OTHER_LENSES.items():
            if key in frame or key in meta:
                raise UserError(f"{where}: '{key}': instant-NGP's {lens} lens is not supported (only "
                                "pinhole cameras with k1 k2 p1 p2)")
    model = frame.get("camera_model", meta.get("camera_model"))
    if model is not None and model not in SUPPORTED_CAMERA_MODELS:
        raise UserError(f"{where}: camera_model {model!r} is not supported; supported: "
                        f"{', '.join(SUPPORTED_CAMERA_MODELS)}")
    listed = frame.get("distortion_params", meta.get("distortion_params"))
    if listed is None:
        coeffs = {key: number(meta, frame, key, where, 0.0) for key in NERFSTUDIO_DISTORTION_ORDER}
    else:
        coeffs = dict(zip(NERFSTUDIO_DISTORTION_ORDER, _distortion_params(listed, where)))
    if coeffs["k4"]:
        raise UserError(f"{where}: 'k4' = {coeffs['k4']:g}: only OpenCV's k1 k2 k3 p1 p2 are supported "
                        "(k4 belongs to fisheye and FULL_OPENCV models)")
    return np.array([coeffs[key] for key in DISTORTION_KEYS], np.float64)


def _distortion_params(listed, where: str) -> np.ndarray:
    try:
        values = np.asarray(listed, np.float64)
    except (TypeError, ValueError):
        values = np.zeros(0)
    if values.shape != (len(NERFSTUDIO_DISTORTION_ORDER),) or not np.all(np.isfinite(values)):
        raise UserError(f"{where}: 'distortion_params' must be six numbers "
                        f"[{', '.join(NERFSTUDIO_DISTORTION_ORDER)}], not {listed!r}")
    return values


def _split_lists(meta: dict, frames: list, path: Path, skipped=()) -> dict | None:
    """Frame indices by split from train/val/test_filenames, or None where none is given; the
    names of frames ``skipped`` (their file_paths: images missing) are left out of the lists."""
    given = {s: meta.get(f"{s}_filenames") for s in nerf_synthetic.SPLITS}
    if all(v is None for v in given.values()):
        return None
    index = {os.path.normpath(f.camera["_file_path"]): i for i, f in enumerate(frames)}
    skipped = {os.path.normpath(name) for name in skipped}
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
            if i is None and os.path.normpath(name) in skipped:
                continue
            if i is None:
                raise UserError(f"{path}: {s}_filenames[{j}] = {name!r} is no frame's file_path")
            picked.append(i)
        if not picked:
            raise UserError(f"{path}: every frame '{s}_filenames' names was skipped (its image "
                            "file is missing)")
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


def _sibling(folder: Path, relative: str, k: int, where: str) -> Path | None:
    """``images/a.png`` -> ``images_k/a.png`` (under ``folder``) where that file exists (and
    lies inside ``folder``: :func:`inside_dataset`)."""
    parts = Path(relative).parts
    parts = parts[1:] if parts and parts[0] == "." else parts
    if k == 1 or len(parts) < 2:
        return None
    candidate = folder.joinpath(f"{parts[0]}_{k}", *parts[1:])
    return inside_dataset(candidate, folder, where) if candidate.is_file() else None


def _read_transforms(path: Path, kind: str, downscale: int) -> Capture:
    meta = _read_json(path)
    entries = _frame_entries(meta, path)
    if kind == "instant-ngp":
        entries, skipped = ngp_frames(entries, meta, path)
    else:
        entries.sort(key=lambda entry: entry[1]["file_path"])  # nerfstudio's order
        missing = [i for i, (where, frame) in enumerate(entries)
                   if find_image(path.parent, frame["file_path"], where) is None]
        skipped = [entries[i][1]["file_path"] for i in missing]
        report_skipped(path, len(entries), len(entries) - len(missing), [missing_reason(skipped)])
        entries = [entry for i, entry in enumerate(entries) if i not in set(missing)]
    frames = [_transforms_frame(meta, frame, where, path.parent, kind, downscale)
              for where, frame in entries]
    splits = _split_lists(meta, frames, path, skipped) or interval_split(len(frames), path)
    points = _ply_points(path.parent, meta, path) if meta.get("ply_file_path") is not None else None
    extra, object_box = {}, None
    if kind == "instant-ngp":
        object_box, extra = _ngp_bound(meta, path)
    return Capture(kind, path, frames, splits, points, object_box, extra)


def _frame_entries(meta: dict, path: Path) -> list:
    """[(where, frame)] of the file's frames, each an object with a file_path."""
    raw = meta.get("frames")
    if not isinstance(raw, list):
        raise UserError(f"{path}: missing key 'frames' (a list of frames)")
    if not raw:
        raise UserError(f"{path}: 'frames' is empty")
    entries = []
    for i, frame in enumerate(raw):
        where = f"{path}: frames[{i}]"
        if not isinstance(frame, dict):
            raise UserError(f"{where} is not an object")
        if not isinstance(frame.get("file_path"), str) or not frame["file_path"]:
            raise UserError(f"{where}: missing key 'file_path'")
        entries.append((where, frame))
    return entries


def _transforms_frame(meta: dict, frame: dict, where: str, folder: Path, kind: str,
                      downscale: int) -> Frame:
    """One frame of a transforms.json: its pose, image (``images_k/`` where it has one), mask,
    intrinsics keys (checked) and distortion."""
    c2w = _matrix(frame, where)
    image = _image_path(folder, frame, where)
    camera = {key: frame.get(key, meta.get(key)) for key in INTRINSICS_KEYS}
    camera = {key: value for key, value in camera.items() if value is not None}
    _intrinsics(camera, {}, (1, 1), where)  # the keys' presence and values, checked now
    camera["_file_path"] = frame["file_path"]
    distortion = _camera_model(meta, frame, where, kind)
    mask = None
    if frame.get("mask_path") is not None:
        if not isinstance(frame["mask_path"], str) or not frame["mask_path"]:
            raise UserError(f"{where}: 'mask_path' must be a file name, not {frame['mask_path']!r}")
        mask = _image_path(folder, {"file_path": frame["mask_path"]}, where + " mask_path")
    small = _sibling(folder, os.path.relpath(image, folder), downscale, where)
    if small is not None:
        image = small
        if mask is not None:
            mask = _sibling(folder, os.path.relpath(mask, folder), downscale, where + " mask_path") or mask
        in_pixels = any(key in camera for key in ("fl_x", "fl_y", "cx", "cy"))
        if in_pixels and not ("w" in camera and "h" in camera):
            raise UserError(f"{where}: images from {small.parent.name}/ need 'w' and 'h' "
                            "(the size fl_x, cx... refer to)")
    return Frame(image, mask, c2w, camera, distortion, where, downscaled=small is not None)


# ---- instant-NGP ---------------------------------------------------------------------------

SHARPNESS_NEIGHBOURS = 3  # instant-NGP compares a frame's sharpness with frames i-3 .. i+2


def ngp_frames(entries: list, meta: dict, path: Path) -> list:
    """The frames (``entries``: [(where, frame)]) instant-NGP trains on, in its order, as its
    loader (src/nerf_loader.cu) picks them: backslashes in file_path made slashes, frames sorted
    by file_path in natural order ("img2" before "img10"), the first ``n_frames`` kept where
    given, and where the first frame has a ``sharpness``, only those whose sharpness exceeds
    ``sharpness_discard_threshold`` (default 0) times the mean of their neighbours'
    (:func:`blurry_frames`). A frame whose image file is missing is skipped (instant-NGP skips
    it where frames have a sharpness, nerfstudio's instant-NGP parser always), and one warning
    line counts the frames skipped; none left is a UserError. Returns (the frames kept, the
    file_paths of those skipped as missing)."""
    entries = [(where, {**frame, "file_path": frame["file_path"].replace("\\", "/")})
               for where, frame in entries]
    entries.sort(key=lambda entry: _natural_key(entry[1]["file_path"]))
    n_frames = number(meta, {}, "n_frames", str(path))
    if n_frames is not None:
        if not (n_frames >= 1 and n_frames.is_integer()):
            raise UserError(f"{path}: 'n_frames' must be a positive integer, not {meta['n_frames']!r}")
        entries = entries[:int(n_frames)]
    missing = {i for i, (where, frame) in enumerate(entries)
               if find_image(path.parent, frame["file_path"], where) is None}
    blurry = blurry_frames(entries, meta, path) - missing
    kept = [entry for i, entry in enumerate(entries) if i not in missing | blurry]
    skipped = [entries[i][1]["file_path"] for i in sorted(missing)]
    reasons = [missing_reason(skipped)]
    if blurry:
        reasons.append(f"{len(blurry)} whose sharpness is at most sharpness_discard_threshold times "
                       "their neighbours' mean")
    report_skipped(path, len(entries), len(kept), reasons)
    return kept, skipped


def missing_reason(names: list) -> str | None:
    """'N whose image file is missing (first, ...)' for the frames ``names``; None for none."""
    if not names:
        return None
    return (f"{len(names)} whose image file is missing ({names[0]}"
            + (", ..." if len(names) > 1 else "") + ")")


def report_skipped(path, total: int, kept: int, reasons: list) -> None:
    """One warning line on stderr for the ``total - kept`` frames of a capture skipped, for
    ``reasons`` (None entries ignored); a UserError where none is ``kept``."""
    reasons = [r for r in reasons if r]
    if not kept:
        raise UserError(f"{path}: no frame to train on: {'; '.join(reasons)}")
    if reasons:
        print(f"warning: {path}: {total - kept} of {total} frames skipped: {'; '.join(reasons)}",
              file=sys.stderr)


def _natural_key(name: str) -> list:
    """Sorts names as instant-NGP's natural order does: digit runs by their value."""
    return [int(part) if i % 2 else part for i, part in enumerate(re.split(r"([0-9]+)", name))]


def blurry_frames(entries: list, meta: dict, path: Path) -> set:
    """Indices of the frames instant-NGP discards as blurrier than their neighbours, where the
    first frame has a ``sharpness`` (colmap2nerf.py writes each frame's variance of the
    Laplacian): frame i goes where its sharpness is not above t times the mean sharpness of
    frames max(0, i - 3) to min(i + 3, n - 1) - 1, t = ``sharpness_discard_threshold``
    (default 0: only frames of sharpness 0 or below go), a frame without one counting 1."""
    if not entries or "sharpness" not in entries[0][1]:
        return set()
    threshold = number(meta, {}, "sharpness_discard_threshold", str(path), 0.0)
    sharpness = [number({}, frame, "sharpness", where, 1.0) for where, frame in entries]
    blurry = set()
    n = len(sharpness)
    for i, value in enumerate(sharpness):
        window = sharpness[max(0, i - SHARPNESS_NEIGHBOURS):min(i + SHARPNESS_NEIGHBOURS, n - 1)]
        mean = sum(window) / len(window) if window else value  # (no neighbours: one frame)
        if not value > threshold * mean:
            blurry.add(i)
    return blurry


NGP_MAX_AABB_SCALE = 128  # instant-NGP refuses more (1 << (NERF_CASCADES() - 1))


def _ngp_bound(meta: dict, path: Path):
    """(instant-NGP's unit cube in the capture's coordinates, the record of what placed it).

    instant-NGP maps a capture point x to x_ngp = cycle(scale x + offset), its axes cycled to
    (y, z, x) (nerf_loader.h's nerf_position_to_ngp: the offset is added in the capture's axes),
    and expects the object in the unit cube [0, 1]^3, which the cycle maps onto itself: in the
    capture's coordinates the object's bound is [-offset / scale, (1 - offset) / scale] on each
    axis. ``scale`` (default 0.33) and ``offset`` (default 0.5; one number, or [x, y, z]) are the
    file's, unless ``aabb`` [[x0, y0, z0], [x1, y1, z1]] is given: instant-NGP then fits that box
    into the unit cube, scale = 1 / its longest side, offset = 0.5 - scale * its centre.
    ``aabb_scale`` (instant-NGP's training cube, that many unit cubes wide) must be within
    instant-NGP's range, 1 to 128."""
    where = str(path)
    scale = number(meta, {}, "scale", where, NGP_DEFAULT_SCALE)
    if not scale > 0:
        raise UserError(f"{path}: 'scale' must be a positive number, not {meta['scale']!r}")
    offset = _ngp_offset(NGP_DEFAULT_OFFSET if meta.get("offset") is None else meta["offset"], path)
    if meta.get("aabb") is not None:
        aabb = _ngp_aabb(meta["aabb"], path)
        scale = 1.0 / max(float(np.abs(aabb[1] - aabb[0]).max()), 1e-6)
        offset = 0.5 - scale * aabb.mean(axis=0)
    aabb_scale = number(meta, {}, "aabb_scale", where, 1.0)
    if not 1 <= aabb_scale <= NGP_MAX_AABB_SCALE:
        raise UserError(f"{path}: 'aabb_scale' must be a number from 1 to {NGP_MAX_AABB_SCALE} "
                        "(instant-NGP's range; colmap2nerf.py writes a power of two), not "
                        f"{meta['aabb_scale']!r}")
    bound = np.stack([(0.0 - offset) / scale, (1.0 - offset) / scale])
    return bound, {"aabb_scale": aabb_scale, "ngp_scale": scale, "ngp_offset": offset.tolist()}


def _ngp_offset(offset, path: Path) -> np.ndarray:
    values = _finite_array(offset)
    if values is not None and values.ndim == 0:
        values = np.full(3, values)
    if values is None or values.shape != (3,):
        raise UserError(f"{path}: 'offset' must be a number or [x, y, z], not {offset!r}")
    return values


def _ngp_aabb(aabb, path: Path) -> np.ndarray:
    values = _finite_array(aabb)
    if values is None or values.shape != (2, 3):
        raise UserError(f"{path}: 'aabb' must be [[x0, y0, z0], [x1, y1, z1]], not {aabb!r}")
    return values


def _finite_array(value) -> np.ndarray | None:
    """``value`` as a float64 array where it is numbers, all finite (no booleans); else None."""
    if isinstance(value, bool) or (isinstance(value, list) and any(isinstance(v, bool) for v in value)):
        return None
    try:
        values = np.asarray(value, np.float64)
    except (TypeError, ValueError):
        return None
    return values if np.all(np.isfinite(values)) else None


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


def _in_folder(root: Path, folder: Path, name: str, where: str) -> Path:
    """``folder / name`` for a COLMAP image NAME (relative to its images folder ``folder``),
    checked to lie inside ``folder`` (no ``..`` or absolute name out of it) and ``folder``
    inside the capture's folder ``root``, symbolic links followed
    (:func:`image_files.inside_dataset`)."""
    if folder.exists():
        inside_dataset(folder, root, where)
    return inside_dataset(folder / name, folder, where)


def _read_colmap(model_folder: Path, downscale: int) -> Capture:
    # the capture's folder: sparse/0 -> its grandparent, sparse -> its parent, else the model's;
    # every file read (the model's, images, masks) must lie inside it
    root = next((r for r in (model_folder, model_folder.parent, model_folder.parent.parent)
                 if (r / "images").is_dir()), model_folder)
    model = colmap.read_model(model_folder, root)
    images_dir = root / "images"
    if not images_dir.is_dir():
        raise UserError(f"{model_folder}: no images/ folder beside the model (looked in {root})")
    small_dir = root / f"images_{downscale}"
    use_small = downscale > 1 and small_dir.is_dir()
    masks_dir = root / "masks"
    frames, missing = [], []
    for image in model.images.values():
        where = f"{model_folder}: image {image.name!r}"
        cam = model.cameras[image.camera_id]
        (fx, fy, cx, cy), distortion = colmap.pinhole_and_distortion(cam, where)
        path = _in_folder(root, small_dir if use_small else images_dir, image.name, where)
        if not path.is_file():
            missing.append(os.path.relpath(path, root))
            continue
        mask = None
        for name in (f"{image.name}.png", str(Path(image.name).with_suffix(".png"))):
            candidate = _in_folder(root, masks_dir, name, f"{where}: mask")
            if candidate.is_file():
                mask, mask_name = candidate, name
                break
        if use_small and mask is not None:
            small_mask = _in_folder(root, root / f"masks_{downscale}", mask_name, f"{where}: mask")
            mask = small_mask if small_mask.is_file() else mask
        camera = {"fl_x": fx, "fl_y": fy, "cx": cx, "cy": cy, "w": cam.width, "h": cam.height,
                  "_file_path": image.name}
        frames.append(Frame(path, mask, colmap.camera_to_world(image), camera,
                            np.asarray(distortion, np.float64), where, downscaled=use_small))
    report_skipped(model_folder, len(model.images), len(frames), [missing_reason(sorted(missing))])
    frames.sort(key=lambda f: f.camera["_file_path"])
    return Capture("colmap", model_folder, frames, interval_split(len(frames), model_folder),
                   model.points if len(model.points) else None)


# ---- normalization -------------------------------------------------------------------------

def capture_normalization(capture: Capture, object_box=None, background_model: str = "off"):
    """({"scale", "offset"}, scene box (2, 3), what bounded the object) (module docstring).
    ``background_model`` on (or auto, which is on for photos without masks): a capture without
    masks is bounded by what the cameras look at, not by its sparse points (which hold the
    room too: the background model is what stands for it, and the box is the object's)."""
    if object_box is not None:
        bound, how = _box_array(object_box), "--capture-box"
    elif capture.object_box is not None:
        bound, how = capture.object_box, "instant-NGP's unit cube (scale, offset)"
    elif masks_hull(capture) is not None:
        bound, how = capture.hull, "the masks' visual hull"
    elif background_model in ("on", "auto"):
        bound, how = camera_bounds(capture.frames), "the cameras' common view"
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
    return np.array(check_box(box, "--capture-box"), np.float64)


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
    size = image_size(frames[0].image)[::-1]
    fx, fy, _, _ = _intrinsics(frames[0].camera, {}, size, frames[0].where)
    fx, fy = fx / size[1], fy / size[0]  # focal lengths over the image's width and height
    half = distance * 0.5 * min(1.0 / fx, 1.0 / fy)
    if not half > 0:
        half = max(distance, 1e-6)
    return np.stack([centre - half, centre + half])


def masks_hull(capture: Capture) -> np.ndarray | None:
    """The bounds of the capture's masks' visual hull (:func:`mask_hull_bounds`), worked out
    once; None without masks, or where no mask has background to outline the object."""
    if not capture.hull_known:
        has_masks = any(f.mask is not None for f in capture.frames)
        capture.hull = mask_hull_bounds(capture.frames) if has_masks else None
        capture.hull_known = True
    return capture.hull


def mask_hull_bounds(frames: list) -> np.ndarray | None:
    """Bounds of the masks' visual hull: voxels (64^3 over a cube around the cameras' common
    centre, then again over the first pass's bounds) inside the mask of every view whose image
    they fall in, and in at least half the views' images. Views whose mask is all object (all
    white: no silhouette) bound nothing and are left out; None where every view's is."""
    views = []
    for f in frames:
        if f.mask is None:
            continue
        mask = read_mask(f.mask, image_size(f.image)[::-1], f.image) >= 0.5
        if mask.all():
            continue
        step = max(1, mask.shape[1] // HULL_MASK_WIDTH)
        K = np.asarray(_intrinsics(f.camera, {}, mask.shape, f.where), np.float64)
        views.append((_dilate(mask[::step, ::step]), K / step, f.c2w, f.distortion))
    if not views:
        return None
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
