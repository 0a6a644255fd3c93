"""Cameras and camera paths: look-at poses, orbits and spirals about a centre, and the cameras
of a nerfstudio ``camera_path.json``.

Poses are 4x4 camera-to-world matrices of OpenGL cameras (+X right, +Y up, looking down -Z),
the convention of NeRF-synthetic, nerfstudio and ``ops.camera_rays``; intrinsics are
(fx, fy, cx, cy) in pixels, pixel centres at +0.5.

An orbit about ``center`` with axis ``up`` (unit u) at ``radius`` r and ``elevation`` e puts
frame k of n at

    eye_k = center + r (cos e (cos phi_k a + sin phi_k b) + sin e u),   phi_k = 2 pi k / n,

a = the unit projection of +X on the plane normal to u (of +Y where u is along X), b = u x a,
each camera looking at ``center`` with its image's up towards u. A spiral is the same with
``turns`` turns and the elevation swinging by +-``swing`` about e: e_k = e + swing sin(2 pi k / n).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass

import numpy as np
import torch

from picawarp.checks import MAX_FRAMES, MAX_IMAGE_SIDE, UserError

MAX_CAMERA_PATH_BYTES = MAX_FRAMES * 2048  # a camera_path.json entry is a few hundred bytes


@dataclass
class CameraPath:
    """Cameras to render, one per frame, all of one image size."""

    c2w: np.ndarray  # (N, 4, 4) float64 camera-to-world
    intrinsics: np.ndarray  # (N, 4) fx, fy, cx, cy in pixels of (height, width) images
    height: int
    width: int
    fps: float | None = None  # the frame rate the path was made for, where it names one

    def __len__(self) -> int:
        return self.c2w.shape[0]

    def resized(self, width: int) -> "CameraPath":
        """The same cameras for images ``width`` pixels wide (the height keeps the aspect)."""
        scale = width / self.width
        height = max(1, round(self.height * scale))
        k = self.intrinsics * np.array([scale, height / self.height, scale, height / self.height])
        return CameraPath(self.c2w, k, height, int(width), self.fps)

    def first(self, n: int) -> "CameraPath":
        return CameraPath(self.c2w[:n], self.intrinsics[:n], self.height, self.width, self.fps)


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


def _unit(v, name: str) -> np.ndarray:
    v = np.asarray(v, np.float64)
    n = float(np.linalg.norm(v))
    if v.shape != (3,) or not np.all(np.isfinite(v)) or n < 1e-12:
        text = " ".join(f"{float(x):g}" for x in np.atleast_1d(v).ravel())
        raise UserError(f"{name} {text} is not a direction (three numbers, not all 0)")
    return v / n


def orbit_axes(up) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(u, a, b): the unit ``up`` and the orbit plane's axes (the module docstring)."""
    u = _unit(up, "up")
    ref = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    a = ref - ref.dot(u) * u
    a /= np.linalg.norm(a)
    return u, a, np.cross(u, a)


def camera_positions(c2w) -> np.ndarray:
    """(N, 3) float64 positions (the translation column) of cameras ``c2w`` (N, 4, 4), a numpy
    array or a torch tensor on any device."""
    if hasattr(c2w, "detach"):  # a torch tensor
        c2w = c2w.detach().double().cpu().numpy()
    return np.asarray(c2w, np.float64)[:, :3, 3]


def orbit_of(c2w, center=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0)) -> tuple[float, float]:
    """(radius, elevation in radians) of cameras ``c2w`` (N, 4, 4) about ``center``: their
    mean distance from it and their mean angle above the plane normal to ``up``."""
    u, _, _ = orbit_axes(up)
    offsets = camera_positions(c2w) - np.asarray(center, np.float64)
    dist = np.linalg.norm(offsets, axis=-1)
    sines = np.clip(offsets @ u / np.maximum(dist, 1e-12), -1.0, 1.0)
    return float(dist.mean()), float(np.arcsin(sines).mean())


def orbit_path(n: int, center=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0), radius: float = 4.0,
               elevation: float = math.radians(30), turns: float = 1.0,
               swing: float = 0.0) -> np.ndarray:
    """(n, 4, 4) cameras on an orbit (``swing`` 0) or a spiral about ``center`` (the module
    docstring; angles in radians), each looking at ``center``."""
    if n < 1:
        raise UserError(f"a camera path needs at least one frame, not {n}")
    if not (math.isfinite(radius) and radius > 0):
        raise UserError(f"orbit radius {radius} must be positive")
    u, a, b = orbit_axes(up)
    c = np.asarray(center, np.float64)
    frames = []
    for k in range(n):
        phi = 2 * math.pi * turns * k / n
        e = elevation + swing * math.sin(2 * math.pi * k / n)
        eye = c + radius * (math.cos(e) * (math.cos(phi) * a + math.sin(phi) * b) + math.sin(e) * u)
        frames.append(look_at(eye, c, u))
    return np.stack(frames)


PHOTO_ELEVATION = (math.radians(20), math.radians(35))  # pictures: modestly above the horizon


def turntable_elevation(elevation: float) -> float:
    """A turntable's elevation (radians): the cameras' ``elevation`` clamped to
    :data:`PHOTO_ELEVATION`, as a person photographs an object standing on the ground."""
    lo, hi = PHOTO_ELEVATION
    return min(max(elevation, lo), hi)


def orbit_cameras(c2w: torch.Tensor, n_frames: int) -> torch.Tensor:
    """Camera-to-world matrices on a circle about +Z (Blender's up) at the cameras' mean radius
    and elevation (clamped to 20-35 degrees above the horizon), looking at the origin."""
    radius, elevation = orbit_of(c2w.double().numpy())
    path = orbit_path(n_frames, radius=radius, elevation=turntable_elevation(elevation))
    return torch.as_tensor(path, dtype=c2w.dtype)


def photo_views(c2w, count: int, center=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0)) -> list[int]:
    """The indices of ``count`` of the cameras ``c2w`` (N, 4, 4) that show the scene as a person
    photographs an object, ``up`` up: those whose elevation above the plane normal to ``up``
    (about ``center``) is nearest the middle of :data:`PHOTO_ELEVATION` (27.5 degrees), the
    nearest first (ties: the lower index)."""
    u, _, _ = orbit_axes(up)
    offsets = camera_positions(c2w) - np.asarray(center, np.float64)
    dist = np.maximum(np.linalg.norm(offsets, axis=-1), 1e-12)
    elevation = np.arcsin(np.clip(offsets @ u / dist, -1.0, 1.0))
    order = np.argsort(np.abs(elevation - 0.5 * sum(PHOTO_ELEVATION)), kind="stable")
    return [int(i) for i in order[:max(0, int(count))]]


def pinhole(fov_y_degrees: float, height: int, width: int) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) of a square-pixel pinhole with vertical field of view ``fov_y_degrees``
    (three.js's and so nerfstudio's viewer's convention), the principal point at the centre."""
    f = 0.5 * height / math.tan(math.radians(fov_y_degrees) / 2)
    return f, f, 0.5 * width, 0.5 * height


def read_camera_path(path) -> CameraPath:
    """The cameras of a nerfstudio ``camera_path.json`` (what its viewer exports and
    ``ns-render camera-path`` reads): ``render_height``, ``render_width``, optional ``fps`` and
    ``camera_type`` (perspective only), and ``camera_path``, a list of ``{"camera_to_world":
    16 numbers (row-major 4x4, OpenGL axes), "fov": vertical degrees}``. A malformed file is a
    one-line UserError naming the field; so is one of more than ``MAX_FRAMES`` cameras or
    images past ``MAX_IMAGE_SIDE`` pixels (``picawarp.checks``), and a file too large to be one
    (checked before it is parsed)."""
    try:
        if os.path.getsize(path) > MAX_CAMERA_PATH_BYTES:
            raise UserError(f"camera path {path}: {os.path.getsize(path):,} bytes, more than a "
                            f"camera path of {MAX_FRAMES:,} frames holds")
        with open(path, encoding="utf-8") as f:
            meta = json.load(f)
    except FileNotFoundError:
        raise UserError(f"camera path {path} does not exist") from None
    except (OSError, UnicodeDecodeError) as e:
        raise UserError(f"camera path {path}: cannot read ({e})") from None
    except json.JSONDecodeError as e:
        raise UserError(f"camera path {path}: malformed JSON ({e.msg} at line {e.lineno})") from None
    except RecursionError:
        raise UserError(f"camera path {path}: JSON nested too deeply") from None
    if not isinstance(meta, dict):
        raise UserError(f"camera path {path}: expected a JSON object (nerfstudio's camera_path.json)")
    kind = meta.get("camera_type", "perspective")
    if kind != "perspective":
        raise UserError(f"camera path {path}: camera_type {kind!r} is not supported (perspective only)")
    size = []
    for key in ("render_height", "render_width"):
        value = meta.get(key)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                or value != int(value) or not 1 <= value <= MAX_IMAGE_SIDE:
            raise UserError(f"camera path {path}: '{key}' must be a whole number of pixels from 1 "
                            f"to {MAX_IMAGE_SIDE}, not {value!r}")
        size.append(int(value))
    height, width = size
    fps = meta.get("fps")
    if fps is not None and (isinstance(fps, bool) or not isinstance(fps, (int, float))
                            or not math.isfinite(fps) or fps <= 0):
        raise UserError(f"camera path {path}: 'fps' must be a positive number, not {fps!r}")
    cameras = meta.get("camera_path")
    if not isinstance(cameras, list) or not cameras:
        raise UserError(f"camera path {path}: 'camera_path' must be a non-empty list of cameras")
    if len(cameras) > MAX_FRAMES:
        raise UserError(f"camera path {path}: {len(cameras):,} cameras; a video takes at most "
                        f"{MAX_FRAMES:,} frames")
    c2w = np.zeros((len(cameras), 4, 4))
    intrinsics = np.zeros((len(cameras), 4))
    for i, camera in enumerate(cameras):
        where = f"camera path {path}: camera_path[{i}]"
        if not isinstance(camera, dict):
            raise UserError(f"{where} is not an object")
        try:
            m = np.asarray(camera["camera_to_world"], np.float64).reshape(4, 4)
        except KeyError:
            raise UserError(f"{where}: missing key 'camera_to_world'") from None
        except (TypeError, ValueError):
            raise UserError(f"{where}: 'camera_to_world' must be 16 numbers (a 4x4 matrix)") from None
        if not np.all(np.isfinite(m)) or not np.allclose(m[3], [0, 0, 0, 1], atol=1e-6):
            raise UserError(f"{where}: 'camera_to_world' must be finite with last row 0 0 0 1")
        if abs(np.linalg.det(m[:3, :3])) < 1e-9:
            raise UserError(f"{where}: 'camera_to_world' has a singular rotation")
        fov = camera.get("fov")
        if isinstance(fov, bool) or not isinstance(fov, (int, float)) or not 0 < fov < 180:
            raise UserError(f"{where}: 'fov' must be a vertical field of view in degrees, "
                            f"between 0 and 180, not {fov!r}")
        c2w[i] = m
        intrinsics[i] = pinhole(fov, height, width)
    return CameraPath(c2w, intrinsics, height, width, None if fps is None else float(fps))
