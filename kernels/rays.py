"""Pinhole camera rays in the NeRF-synthetic convention, clipped against the scene box.

Camera: 4x4 camera-to-world matrix, OpenGL/Blender axes (+X right, +Y up, looking down -Z).
For pixel coordinates (u, v) (u to the right, v down, pixel centres at +0.5) and intrinsics
(fx, fy, cx, cy):

    d_cam = ((u - cx) / fx, -(v - cy) / fy, -1),   d = normalize(R d_cam),   o = c2w[:3, 3]

so that t along a ray is metric distance. With NeRF-synthetic's ``camera_angle_x``:
fx = fy = 0.5 W / tan(0.5 camera_angle_x), cx = W/2, cy = H/2.

Ray-box clipping (slab method) against [lo, hi]:

    t_near = max(0, max_k min(t0_k, t1_k)),  t_far = min_k max(t0_k, t1_k),
    t0_k = (lo_k - o_k) / d_k,  t1_k = (hi_k - o_k) / d_k,

and the ray hits the box iff t_far > t_near; a missed ray gets near = far = 0, hit = 0.
"""

from typing import Any

import warp as wp

from ._generic import overload_floats


@wp.func
def _clip_axis(o: Any, d: Any, lo: Any, hi: Any, t_near: Any, t_far: Any):
    """One slab of the ray-box test; returns the narrowed (t_near, t_far)."""
    if wp.abs(d) < type(d)(1.0e-12):
        if o < lo or o > hi:  # parallel to the slab and outside it: empty interval
            return t_far, t_near
        return t_near, t_far
    t0 = (lo - o) / d
    t1 = (hi - o) / d
    return wp.max(t_near, wp.min(t0, t1)), wp.min(t_far, wp.max(t0, t1))


@wp.kernel
def camera_rays(
    c2w: wp.array3d(dtype=Any),  # (n_cams, 4, 4) camera-to-world
    intrinsics: wp.array2d(dtype=Any),  # (n_cams, 4): fx, fy, cx, cy
    cam: wp.array(dtype=wp.int32),  # (R,) camera of each ray
    pixel: wp.array2d(dtype=Any),  # (R, 2): u (right), v (down), in pixels
    box: wp.array2d(dtype=Any),  # (2, 3): lo, hi
    origins: wp.array2d(dtype=Any),  # out (R, 3)
    dirs: wp.array2d(dtype=Any),  # out (R, 3), unit length
    near: wp.array(dtype=Any),  # out (R,)
    far: wp.array(dtype=Any),  # out (R,)
    hit: wp.array(dtype=wp.int32),  # out (R,): 1 if the ray meets the box
):
    r = wp.tid()
    c = cam[r]
    dx = (pixel[r, 0] - intrinsics[c, 2]) / intrinsics[c, 0]
    dy = -(pixel[r, 1] - intrinsics[c, 3]) / intrinsics[c, 1]
    dz = type(dx)(-1.0)
    wx = c2w[c, 0, 0] * dx + c2w[c, 0, 1] * dy + c2w[c, 0, 2] * dz
    wy = c2w[c, 1, 0] * dx + c2w[c, 1, 1] * dy + c2w[c, 1, 2] * dz
    wz = c2w[c, 2, 0] * dx + c2w[c, 2, 1] * dy + c2w[c, 2, 2] * dz
    inv_len = type(dx)(1.0) / wp.sqrt(wx * wx + wy * wy + wz * wz)
    wx = wx * inv_len
    wy = wy * inv_len
    wz = wz * inv_len
    ox = c2w[c, 0, 3]
    oy = c2w[c, 1, 3]
    oz = c2w[c, 2, 3]
    origins[r, 0] = ox
    origins[r, 1] = oy
    origins[r, 2] = oz
    dirs[r, 0] = wx
    dirs[r, 1] = wy
    dirs[r, 2] = wz

    t_near = type(dx)(0.0)
    t_far = type(dx)(1.0e30)
    t_near, t_far = _clip_axis(ox, wx, box[0, 0], box[1, 0], t_near, t_far)
    t_near, t_far = _clip_axis(oy, wy, box[0, 1], box[1, 1], t_near, t_far)
    t_near, t_far = _clip_axis(oz, wz, box[0, 2], box[1, 2], t_near, t_far)
    if t_far > t_near:
        near[r] = t_near
        far[r] = t_far
        hit[r] = 1
    else:
        near[r] = type(dx)(0.0)
        far[r] = type(dx)(0.0)
        hit[r] = 0


overload_floats(camera_rays)
