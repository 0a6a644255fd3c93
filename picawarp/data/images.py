"""Pictures people look at: depth colour maps, side-by-side panels, cameras (look-at, orbits),
PNGs, GIFs and MP4s."""

from __future__ import annotations

import math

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


def write_mp4(path, frames, fps: int = 12) -> bool:
    """An H.264 MP4 (yuv420p, the format every player reads) through imageio-ffmpeg; returns
    False, writing nothing, where no ffmpeg is installed. Frames are padded to even sizes."""
    try:
        import imageio_ffmpeg
        imageio_ffmpeg.get_ffmpeg_exe()
    except (ImportError, RuntimeError):
        return False
    frames = [to_uint8(f) if f.dtype != np.uint8 else f for f in frames]
    h, w = frames[0].shape[:2]
    pad = ((0, h % 2), (0, w % 2), (0, 0))
    with files.atomic_path(path) as tmp:
        writer = imageio_ffmpeg.write_frames(str(tmp), (w + w % 2, h + h % 2), fps=fps, codec="libx264",
                                             pix_fmt_out="yuv420p", quality=8, macro_block_size=1,
                                             ffmpeg_log_level="error",
                                             output_params=["-f", "mp4"])  # (the temp name's suffix is .tmp)
        writer.send(None)
        for frame in frames:
            writer.send(np.ascontiguousarray(np.pad(frame, pad, mode="edge")))
        writer.close()
    return True


def look_at(eye, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """4x4 camera-to-world of an OpenGL camera at ``eye`` looking at ``target`` (+Y of the image
    towards ``up``; straight up or down, the image's up falls back to +Y)."""
    eye = np.asarray(eye, np.float64)
    forward = np.asarray(target, np.float64) - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:
        right = np.cross(forward, (0.0, 1.0, 0.0))
    right /= np.linalg.norm(right)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, np.cross(right, forward), -forward, eye
    return m


def orbit_cameras(c2w: torch.Tensor, n_frames: int) -> torch.Tensor:
    """Camera-to-world matrices on a circle about +Z (Blender's up) at the cameras' mean radius
    and elevation (clamped to 10-60 degrees above the horizon), looking at the origin."""
    eyes = c2w[:, :3, 3].double()
    radius = eyes.norm(dim=-1).mean().item()
    elevation = torch.asin((eyes[:, 2] / eyes.norm(dim=-1)).clamp(-1, 1)).mean().item()
    if elevation > 0:
        elevation = min(max(elevation, math.radians(10)), math.radians(60))
    frames = []
    for k in range(n_frames):
        phi = 2 * math.pi * k / n_frames
        eye = radius * np.array([math.cos(elevation) * math.cos(phi),
                                 math.cos(elevation) * math.sin(phi), math.sin(elevation)])
        frames.append(look_at(eye))
    return torch.as_tensor(np.stack(frames), dtype=c2w.dtype)
