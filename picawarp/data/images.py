"""Pictures people look at: depth colour maps, side-by-side panels, PNGs, GIFs and MP4s
(cameras and their paths: :mod:`picawarp.data.cameras`)."""

from __future__ import annotations

from pathlib import Path

import imageio.v3 as iio
import numpy as np
import torch

from picawarp import files


def to_uint8(image) -> np.ndarray:
    """Float images in [0, 1] (tensor or array) to uint8, rounded to nearest."""
    if isinstance(image, torch.Tensor):
        image = image.detach().float().cpu().numpy()
    return np.round(np.clip(np.asarray(image), 0.0, 1.0) * 255.0).astype(np.uint8)


def colorize_depth(depth: torch.Tensor, opacity: torch.Tensor) -> torch.Tensor:
    """Expected depth as a colour map (near: yellow, far: purple); empty pixels white."""
    d = depth / opacity.clamp(min=1e-6)
    mask = opacity > 0.5
    if mask.any():
        lo, hi = d[mask].min(), d[mask].max()
        x = ((d - lo) / (hi - lo).clamp(min=1e-6)).clamp(0, 1)
    else:
        x = torch.zeros_like(d)
    # a compact viridis-like ramp: purple -> teal -> yellow
    stops = torch.tensor([[0.27, 0.00, 0.33], [0.13, 0.57, 0.55], [0.99, 0.91, 0.14]], device=d.device)
    xs = (1 - x) * 2  # near is bright
    i = xs.floor().clamp(0, 1).long()
    f = (xs - i).clamp(0, 1)[..., None]
    rgb = stops[i] * (1 - f) + stops[(i + 1).clamp(max=2)] * f
    white = torch.ones_like(rgb)
    a = opacity[..., None].clamp(0, 1)
    return rgb * a + white * (1 - a)


def side_by_side(*images) -> np.ndarray:
    """Panels (H, W, 3) in [0, 1] next to each other with a thin white gap."""
    h = images[0].shape[0]
    gap = np.full((h, 2, 3), 255, np.uint8)
    parts = []
    for k, im in enumerate(images):
        if k:
            parts.append(gap)
        parts.append(to_uint8(im))
    return np.concatenate(parts, axis=1)


def resize_nearest(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """(height, width, C): nearest-neighbour resampling (each source pixel a visible block)."""
    rows = np.minimum((np.arange(height) * image.shape[0]) // height, image.shape[0] - 1)
    cols = np.minimum((np.arange(width) * image.shape[1]) // width, image.shape[1] - 1)
    return image[rows][:, cols]


def write_png(path, image) -> None:
    with files.atomic_path(path) as tmp:
        iio.imwrite(tmp, image if image.dtype == np.uint8 else to_uint8(image), extension=".png")


def write_gif(path, frames, fps: int = 12) -> None:
    with files.atomic_path(path) as tmp:
        iio.imwrite(tmp, [to_uint8(f) if f.dtype != np.uint8 else f for f in frames],
                    extension=".gif", duration=1000 / fps, loop=0)


def mp4_available() -> bool:
    """Whether :func:`write_mp4` can write (imageio-ffmpeg and its ffmpeg are installed)."""
    try:
        import imageio_ffmpeg
        imageio_ffmpeg.get_ffmpeg_exe()
    except (ImportError, RuntimeError):
        return False
    return True


def write_mp4(path, frames, fps: float = 12) -> bool:
    """An H.264 MP4 (yuv420p, the format every player reads) through imageio-ffmpeg of
    ``frames`` (any iterable: they are encoded as they come); returns False, writing nothing,
    where no ffmpeg is installed. Frames are padded to even sizes."""
    if not mp4_available():
        return False
    import imageio_ffmpeg

    writer = None
    with files.atomic_path(path) as tmp:
        try:
            for frame in frames:
                frame = to_uint8(frame) if frame.dtype != np.uint8 else frame
                h, w = frame.shape[:2]
                if writer is None:
                    size = (w + w % 2, h + h % 2)
                    writer = imageio_ffmpeg.write_frames(
                        str(tmp), size, fps=fps, codec="libx264", pix_fmt_out="yuv420p", quality=8,
                        macro_block_size=1, ffmpeg_log_level="error",
                        output_params=["-f", "mp4"])  # (the temp name's suffix is .tmp)
                    writer.send(None)
                pad = ((0, size[1] - h), (0, size[0] - w), (0, 0))
                writer.send(np.ascontiguousarray(np.pad(frame, pad, mode="edge")))
        finally:
            if writer is not None:
                writer.close()
        if writer is None:
            raise ValueError("write_mp4: no frames")
    return True


VIDEO_FORMATS = (".mp4", ".gif")


def video_path(path):
    """The file :func:`write_video` writes for ``path``: itself, or for an MP4 where no ffmpeg
    is installed, the GIF beside it."""
    path = Path(path)
    if path.suffix.lower() == ".mp4" and not mp4_available():
        return path.with_suffix(".gif")
    return path


def write_video(path, frames, fps: float = 30):
    """``frames`` as an MP4 or a GIF by ``path``'s extension (an MP4 where no ffmpeg is
    installed: the GIF :func:`video_path` names); returns the path written."""
    path = video_path(path)
    if path.suffix.lower() == ".mp4":
        write_mp4(path, frames, fps)
    else:
        write_gif(path, list(frames), fps)
    return path
