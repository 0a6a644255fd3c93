"""Ray casting against a triangle mesh (``wp.Mesh``, BVH) and diffuse shading of the hits.

Ray r is ``o + t d`` (d unit length, from ``ops.camera_rays``, so t is metric distance).
``wp.mesh_query_ray`` returns the nearest hit with 0 <= t < max_t on face f = (i0, i1, i2)
and barycentrics (u, v) of its first two corners:

    p = b0 p_i0 + b1 p_i1 + b2 p_i2,   (b0, b1, b2) = (u, v, 1 - u - v)
    n_geo = normalize((p_i1 - p_i0) x (p_i2 - p_i0))      (winding order decides its side)

A miss gets t = inf, hit = 0, face = -1, n = 0, b = 0.

Shading (Lambert under fixed lights, so colour depends on the surface point only, never on
the view, as a NeRF's training images should):

    n_f = n_geo if n_geo . d < 0 else -n_geo                          (the side that is seen)
    albedo = b0 c_{f,0} + b1 c_{f,1} + b2 c_{f,2}                      (corner colours)
    rgb = clamp(albedo (ambient + sum_k I_k max(0, n_f . l_k)), 0, 1)

with unit directions l_k towards light k. Per-face colours repeat one colour at the three
corners, per-vertex colours gather c_{f,j} = c_{i_j}; a plain mesh gets a uniform clay grey.

Antialiasing, per pixel (x, y) of an image: n x n stratified jittered sub-pixel samples

    (u, v)_{ij} = (x + (i + xi_1) / n,  y + (j + xi_2) / n),   xi ~ U[0, 1) (seeded),

(then, for n > 1, the pixel centre (x + 1/2, y + 1/2), which gives the depth), and with
h_s = 1 on a hit, over the s = n^2 samples:

    alpha = (1/s) sum_s h_s,   rgb = sum_s h_s rgb_s / max(1, sum_s h_s)   (straight alpha)
"""

import warp as wp


@wp.kernel
def raycast(
    mesh: wp.uint64,  # wp.Mesh.id
    origins: wp.array2d(dtype=wp.float32),  # (R, 3)
    dirs: wp.array2d(dtype=wp.float32),  # (R, 3), unit length
    max_t: wp.float32,  # hits at t >= max_t are misses
    depth: wp.array(dtype=wp.float32),  # out (R,): t of the nearest hit, inf on a miss
    hit: wp.array(dtype=wp.int32),  # out (R,): 1 on a hit
    face: wp.array(dtype=wp.int32),  # out (R,): triangle index, -1 on a miss
    normal: wp.array2d(dtype=wp.float32),  # out (R, 3): unit geometric normal n_geo
    bary: wp.array2d(dtype=wp.float32),  # out (R, 3): (b0, b1, b2)
):
    r = wp.tid()
    o = wp.vec3(origins[r, 0], origins[r, 1], origins[r, 2])
    d = wp.vec3(dirs[r, 0], dirs[r, 1], dirs[r, 2])
    q = wp.mesh_query_ray(mesh, o, d, max_t)
    if q.result:
        n = wp.normalize(q.normal)
        depth[r] = q.t
        hit[r] = 1
        face[r] = q.face
        normal[r, 0] = n[0]
        normal[r, 1] = n[1]
        normal[r, 2] = n[2]
        bary[r, 0] = q.u
        bary[r, 1] = q.v
        bary[r, 2] = 1.0 - q.u - q.v
    else:
        depth[r] = wp.inf
        hit[r] = 0
        face[r] = -1
        for k in range(3):
            normal[r, k] = 0.0
            bary[r, k] = 0.0


@wp.kernel
def shade_lambert(
    dirs: wp.array2d(dtype=wp.float32),  # (R, 3) ray directions
    hit: wp.array(dtype=wp.int32),  # (R,) from raycast
    face: wp.array(dtype=wp.int32),  # (R,)
    normal: wp.array2d(dtype=wp.float32),  # (R, 3) n_geo
    bary: wp.array2d(dtype=wp.float32),  # (R, 3)
    corner_colors: wp.array3d(dtype=wp.float32),  # (F, 3, 3): c_{f,j}, RGB albedo of corner j
    light_dirs: wp.array2d(dtype=wp.float32),  # (L, 3) unit, towards the light
    light_power: wp.array(dtype=wp.float32),  # (L,) I_k
    ambient: wp.float32,
    rgb: wp.array2d(dtype=wp.float32),  # out (R, 3); 0 on a miss
):
    r = wp.tid()
    if hit[r] == 0:
        for c in range(3):
            rgb[r, c] = 0.0
        return
    n = wp.vec3(normal[r, 0], normal[r, 1], normal[r, 2])
    d = wp.vec3(dirs[r, 0], dirs[r, 1], dirs[r, 2])
    if wp.dot(n, d) > 0.0:
        n = -n
    light = ambient
    for k in range(light_dirs.shape[0]):
        l = wp.vec3(light_dirs[k, 0], light_dirs[k, 1], light_dirs[k, 2])
        light += light_power[k] * wp.max(0.0, wp.dot(n, l))
    f = face[r]
    for c in range(3):
        albedo = (bary[r, 0] * corner_colors[f, 0, c] + bary[r, 1] * corner_colors[f, 1, c]
                  + bary[r, 2] * corner_colors[f, 2, c])
        rgb[r, c] = wp.clamp(albedo * light, 0.0, 1.0)


@wp.kernel
def pixel_samples(
    y0: wp.int32,  # first image row of this batch
    width: wp.int32,
    n: wp.int32,  # samples per pixel per axis
    seed: wp.int32,
    pixels: wp.array2d(dtype=wp.float32),  # out (P n^2 [+ P], 2): pixel-major samples, then centres
):
    p = wp.tid()  # pixel of the batch
    x = float(p % width)
    y = float(y0 + p // width)
    if n == 1:
        pixels[p, 0] = x + 0.5
        pixels[p, 1] = y + 0.5
        return
    state = wp.rand_init(seed, p)
    s = n * n
    for k in range(s):
        pixels[p * s + k, 0] = x + (float(k % n) + wp.randf(state)) / float(n)
        pixels[p * s + k, 1] = y + (float(k // n) + wp.randf(state)) / float(n)
    centre = pixels.shape[0] - pixels.shape[0] // (s + 1) + p
    pixels[centre, 0] = x + 0.5
    pixels[centre, 1] = y + 0.5


@wp.kernel
def resolve_pixels(
    n: wp.int32,  # samples per pixel per axis (as in pixel_samples)
    hit: wp.array(dtype=wp.int32),  # (P n^2 [+ P],) per ray, in pixel_samples' order
    rgb: wp.array2d(dtype=wp.float32),  # (P n^2 [+ P], 3) shaded colour per ray
    depth: wp.array(dtype=wp.float32),  # (P n^2 [+ P],) t per ray
    rgba: wp.array2d(dtype=wp.float32),  # out (P, 4): straight colour, alpha
    pixel_depth: wp.array(dtype=wp.float32),  # out (P,): t of the pixel-centre ray
):
    p = wp.tid()
    s = n * n
    hits = float(0.0)
    r = float(0.0)
    g = float(0.0)
    b = float(0.0)
    for k in range(s):
        i = p * s + k
        if hit[i] != 0:
            hits += 1.0
            r += rgb[i, 0]
            g += rgb[i, 1]
            b += rgb[i, 2]
    inv = 1.0 / wp.max(hits, 1.0)
    rgba[p, 0] = r * inv
    rgba[p, 1] = g * inv
    rgba[p, 2] = b * inv
    rgba[p, 3] = hits / float(s)
    if n == 1:
        pixel_depth[p] = depth[p]
    else:
        pixel_depth[p] = depth[depth.shape[0] - depth.shape[0] // (s + 1) + p]
