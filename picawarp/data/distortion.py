"""Lens distortion of captured cameras: OpenCV's radial-tangential model and its inverse.

OpenCV's model (COLMAP ``OPENCV``, nerfstudio ``OPENCV``, instant-NGP's ``k1 k2 p1 p2``) acts on
normalized image coordinates x = (u - cx) / fx, y = (v - cy) / fy (u right, v down, pixel
centres at +0.5) of the ideal pinhole camera:

    r2 = x^2 + y^2,   radial = 1 + k1 r2 + k2 r2^2 + k3 r2^3
    x_d = x radial + 2 p1 x y + p2 (r2 + 2 x^2)
    y_d = y radial + p1 (r2 + 2 y^2) + 2 p2 x y

and a photo's pixel (u, v) shows the point whose *distorted* coordinates are
((u - cx) / fx, (v - cy) / fy). :func:`undistort_pixels` inverts the model by Newton's method
(float64, the 2x2 Jacobian in closed form) and returns the pixel of the ideal pinhole camera
(fx x + cx, fy y + cy) through which ``ops.camera_rays`` casts the photo pixel's ray: the
images stay as they were taken, and only the rays bend.

Coefficients are stored as (k1, k2, p1, p2, k3), OpenCV's order.
"""

from __future__ import annotations

import torch

DISTORTION_KEYS = ("k1", "k2", "p1", "p2", "k3")
NEWTON_STEPS = 20


def distort(xy: torch.Tensor, coeffs: torch.Tensor) -> torch.Tensor:
    """(R, 2) normalized pinhole coordinates -> distorted ones; ``coeffs`` (R, 5) or (5,)."""
    k1, k2, p1, p2, k3 = torch.broadcast_to(coeffs, xy.shape[:-1] + (5,)).unbind(-1)
    x, y = xy.unbind(-1)
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return torch.stack([xd, yd], -1)


def undistort(xy_d: torch.Tensor, coeffs: torch.Tensor, steps: int = NEWTON_STEPS) -> torch.Tensor:
    """The normalized pinhole coordinates that :func:`distort` maps to ``xy_d`` (R, 2), by
    Newton's method from ``xy_d`` itself, in float64 (returned in ``xy_d``'s dtype)."""
    target = xy_d.double()
    k1, k2, p1, p2, k3 = torch.broadcast_to(coeffs.double(), target.shape[:-1] + (5,)).unbind(-1)
    xy = target.clone()
    for _ in range(steps):
        x, y = xy.unbind(-1)
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        d_radial = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d radial / d r2
        fx = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - target[..., 0]
        fy = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - target[..., 1]
        j00 = radial + 2 * x * x * d_radial + 2 * p1 * y + 6 * p2 * x
        j01 = 2 * x * y * d_radial + 2 * p1 * x + 2 * p2 * y
        j10 = j01
        j11 = radial + 2 * y * y * d_radial + 6 * p1 * y + 2 * p2 * x
        det = j00 * j11 - j01 * j10
        det = torch.where(det.abs() < 1e-12, torch.full_like(det, 1e-12), det)
        step = torch.stack([(j11 * fx - j01 * fy) / det, (j00 * fy - j10 * fx) / det], -1)
        xy = xy - step
    return xy.to(xy_d.dtype)


def undistort_pixels(pixels: torch.Tensor, intrinsics: torch.Tensor, coeffs: torch.Tensor) -> torch.Tensor:
    """Photo pixels (R, 2) (u, v) of cameras with ``intrinsics`` (R, 4) or (4,) fx, fy, cx, cy and
    distortion ``coeffs`` (R, 5) or (5,) -> the ideal pinhole camera's pixels that see the same
    ray (same intrinsics), for ``ops.camera_rays``."""
    K = torch.broadcast_to(intrinsics.to(pixels.device, torch.float64), pixels.shape[:-1] + (4,))
    f, c = K[..., :2], K[..., 2:]
    xy = undistort((pixels.double() - c) / f, coeffs.to(pixels.device))
    return (xy * f + c).to(pixels.dtype)


def distort_pixels(pixels: torch.Tensor, intrinsics: torch.Tensor, coeffs: torch.Tensor) -> torch.Tensor:
    """The inverse of :func:`undistort_pixels`: pinhole pixels -> the photo's pixels."""
    K = torch.broadcast_to(intrinsics.to(pixels.device, torch.float64), pixels.shape[:-1] + (4,))
    f, c = K[..., :2], K[..., 2:]
    xy = distort((pixels.double() - c) / f, coeffs.to(pixels.device).double())
    return (xy * f + c).to(pixels.dtype)


def ray_pixels(height: int, width: int, intrinsics: torch.Tensor, coeffs: torch.Tensor | None = None,
               device="cpu") -> torch.Tensor:
    """(H W, 2) the pixels to cast a whole photo's rays through, row by row: the pixel centres
    (u + 0.5, v + 0.5), undistorted (:func:`undistort_pixels`) where ``coeffs`` (5,) says so."""
    v, u = torch.meshgrid(torch.arange(height, device=device), torch.arange(width, device=device),
                          indexing="ij")
    pixels = torch.stack([u.flatten(), v.flatten()], -1).float() + 0.5
    if coeffs is None or not bool(torch.any(coeffs != 0)):
        return pixels
    return undistort_pixels(pixels, intrinsics.reshape(4), coeffs.reshape(5))
