"""A dataset's image files in: their size, their pixels as RGB and alpha, masks, and a split's
images stacked, downscaled and composited.

Every image is opened through :func:`opened`, which reads the file's header and refuses an
image of more than :data:`MAX_IMAGE_PIXELS` pixels before a pixel is decoded (a 140 KB PNG can
hold 12000 x 12000 pixels: 2.3 GB as float32 colour and alpha).

Pixels (:func:`read_image`), by Pillow's mode of the file: 16-bit grey (``I;16``, ``I``) keeps
its 16 bits (value / 65535, the same in R, G and B); every other mode is converted by Pillow's
own ``convert`` to RGB, or to RGBA where the file has alpha: an alpha channel (RGBA, LA, PA) or a
transparent colour (a PNG's ``tRNS`` chunk: palette entries, or one grey or RGB value). So grey,
palette, CMYK and YCbCr JPEGs come out as RGB, and 16-bit colour PNGs at Pillow's 8-bit
precision. EXIF orientation is not applied: poses from COLMAP refer to the pixels as stored.

Every file a dataset names (frames' images, masks, ``images_k/`` siblings, sparse points, a
COLMAP model's files) is passed through :func:`inside_dataset` before it is opened: the path to
be opened, resolved (``..`` and symbolic links followed), must lie inside the dataset folder.
"""

from __future__ import annotations

import os
import re
import warnings
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from picawarp.checks import UserError, check_memory

# The most pixels one dataset image may have: Pillow's decompression-bomb limit (a 9459 x 9459
# image; Pillow itself warns above it and refuses twice it).
MAX_IMAGE_PIXELS = 89_478_485

# Memory a split takes as it loads: each view's colour and alpha in float32 (16 bytes a pixel
# of the loaded size) and, one image at a time, the decoded file in its working copies (its
# 8- or 16-bit pixels, them as float32, the straight colour, alpha and premultiplied colour).
LOADED_BYTES_PER_PIXEL = 16
DECODE_BYTES_PER_PIXEL = 56

GREY_16_BIT_MODES = ("I;16", "I;16B", "I;16L", "I;16N", "I")
ALPHA_MODES = ("RGBA", "RGBa", "LA", "La", "PA")


def inside_dataset(path, folder, where: str) -> Path:
    """``path``, the file a reader is about to open, as given, once its resolved form (``..``
    and symbolic links followed, the file itself included) is found inside the dataset folder
    ``folder`` (resolved too); a one-line UserError naming the file where it leaves it (an
    absolute name elsewhere, ``..``, or a link pointing out). Check the exact path that is
    opened: ``name + ".png"`` may be a link where ``name`` is none."""
    path = Path(path)
    root = Path(folder).resolve()
    resolved = path.resolve()
    if resolved != root and root not in resolved.parents:
        via = f" (it resolves to {resolved})" if resolved != Path(os.path.abspath(path)) else ""
        raise UserError(f"{where}: {path} leaves the dataset folder {folder}{via}: the files a "
                        "dataset names must lie inside it")
    return path


def _first_line(e: Exception) -> str:
    return f"{type(e).__name__}: {str(e).splitlines()[0]}" if str(e) else type(e).__name__


@contextmanager
def opened(path):
    """The image file at ``path`` opened by Pillow, lazily: its header read, nothing decoded
    (pixels decode on first use, inside the ``with``). An image of more than
    :data:`MAX_IMAGE_PIXELS` pixels, or a file Pillow cannot read, is a one-line UserError."""
    from PIL import Image

    try:
        with warnings.catch_warnings():  # the size is checked here, against the same limit
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            image = Image.open(path)
    except Image.DecompressionBombError as e:  # over twice the limit: no size object comes back
        found = re.search(r"\((\d+) pixels\)", str(e))
        pixels = f"{int(found.group(1)):,} pixels" if found else f"over {2 * MAX_IMAGE_PIXELS:,} pixels"
        raise UserError(f"{path}: image of {pixels}, more than the {MAX_IMAGE_PIXELS:,} a dataset "
                        "image may have: refused before decoding (a decompression bomb?)") from None
    except Exception as e:  # Pillow raises many kinds for unreadable files
        raise UserError(f"{path}: cannot read image ({_first_line(e)})") from None
    with image:
        width, height = image.size
        if width * height > MAX_IMAGE_PIXELS:
            raise UserError(f"{path}: image is {width}x{height} ({width * height:,} pixels), more than "
                            f"the {MAX_IMAGE_PIXELS:,} a dataset image may have: refused before decoding")
        yield image


def image_size(path) -> tuple[int, int]:
    """(width, height) of an image from its header alone (checked as :func:`opened` does)."""
    with opened(path) as image:
        return image.size


def read_image(path):
    """(H, W, 3) colour and (H, W) alpha in [0, 1], float32, of the image file at ``path``;
    alpha is None where the file has none (see the module docstring for each kind of file)."""
    with opened(path) as image:
        try:
            return _pixels(image)
        except Exception as e:  # a truncated or corrupt file fails as it decodes
            raise UserError(f"{path}: cannot decode image ({_first_line(e)})") from None


def _pixels(image):
    if image.mode in GREY_16_BIT_MODES:
        values = np.asarray(image)
        grey = np.clip(values.astype(np.float32) / 65535.0, 0.0, 1.0)
        transparent = image.info.get("transparency")
        alpha = None if transparent is None else (values != transparent).astype(np.float32)
        return np.repeat(grey[..., None], 3, axis=2), alpha
    has_alpha = image.mode in ALPHA_MODES or "transparency" in image.info
    pixels = np.asarray(image.convert("RGBA" if has_alpha else "RGB"), dtype=np.float32) / 255.0
    return pixels[..., :3], (pixels[..., 3] if has_alpha else None)


def read_mask(path, size, image) -> np.ndarray:
    """(H, W) float32 opacity in [0, 1] of the mask file at ``path`` for ``image`` (its size
    ``size``, (H, W)): the mask's grey value (its first channel), times its alpha if it has one."""
    rgb, alpha = read_image(path)
    if rgb.shape[:2] != tuple(size):
        raise UserError(f"{path}: mask is {rgb.shape[1]}x{rgb.shape[0]}, but its image {image} is "
                        f"{size[1]}x{size[0]}")
    return rgb[..., 0] if alpha is None else rgb[..., 0] * alpha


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


def load_images(files: list, background, what: str):
    """A split's images: ``files`` holds (image path, downscale k, mask path or None) per view.

    Returns (colour (N, h, w, 3) composited on ``background``, alpha (N, h, w), the files'
    sizes [(H, W)]), float32: each image area-averaged by its k (:func:`composite_downscaled`),
    its alpha the mask where it has one, else its own (ones where it has none). Every view
    must come out the same size. Before anything is decoded, the first file's header gives the
    memory the split needs, refused (naming ``what`` and ``--downscale``) where it is more than
    the machine has."""
    colour = alpha = None
    sizes = []
    for i, (path, k, mask) in enumerate(files):
        width, height = image_size(path)
        if colour is None:
            h, w = height // k, width // k
            if h == 0 or w == 0:
                raise UserError(f"{path}: {width}x{height} image is smaller than downscale {k}")
            needed = len(files) * h * w * LOADED_BYTES_PER_PIXEL + height * width * DECODE_BYTES_PER_PIXEL
            check_memory(needed, f"{what}'s {len(files)} images of {width}x{height}"
                         + (f" downscaled by {k}" if k > 1 else ""), "--downscale", "raise")
            colour = np.empty((len(files), h, w, 3), np.float32)
            alpha = np.empty((len(files), h, w), np.float32)
        elif (height // k, width // k) != colour.shape[1:3]:
            first_k = files[0][1]
            raise UserError(f"{path}: image is {_size_text(width, height, k)}, but {files[0][0]} is "
                            f"{_size_text(*sizes[0][::-1], first_k)} (one image size per dataset)")
        rgb, a = read_image(path)
        if mask is not None:
            a = read_mask(mask, rgb.shape[:2], path)
        elif a is None:
            a = np.ones(rgb.shape[:2], np.float32)
        colour[i], alpha[i] = composite_downscaled(rgb, a, background, k)
        sizes.append(rgb.shape[:2])
    return colour, alpha, sizes


def _size_text(width: int, height: int, k: int) -> str:
    return f"{width}x{height}" + (f" ({width // k}x{height // k} downscaled by {k})" if k > 1 else "")
