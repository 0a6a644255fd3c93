"""Captures in (picawarp.data.captures, colmap, cameras): nerfstudio and instant-NGP
transforms.json, COLMAP models (text and binary), lens distortion, the normalization into the
scene box and back, and a one-line error for every field picawarp cannot use."""

import json
import math
import struct
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
import torch
import trimesh

from picawarp.checks import UserError
from picawarp.data import captures, colmap, distortion, scenes
from picawarp.data.cameras import look_at
from picawarp.warp_ops import ops

BIG_BOX = torch.tensor([[-1e3] * 3, [1e3] * 3])


# ---- an independent float64 reference of OpenCV's model --------------------------------------

def opencv_distort(x, y, k1, k2, p1, p2, k3=0.0):
    """cv::projectPoints' distortion of normalized coordinates (x right, y down), numpy float64."""
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
    return (x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
            y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)


def test_undistorted_ray_distorts_back_to_its_photo_pixel():
    K = np.array([50.0, 46.0, 33.0, 22.0])  # fx, fy, cx, cy of a 64 x 48 photo
    coeffs = (-0.21, 0.06, 0.004, -0.003, 0.01)
    rng = np.random.default_rng(3)
    photo = np.stack([rng.uniform(0, 64, 500), rng.uniform(0, 48, 500)], -1)
    pinhole = distortion.undistort_pixels(torch.tensor(photo, dtype=torch.float32),
                                       torch.tensor(K, dtype=torch.float32), torch.tensor(coeffs))
    # the ray picawarp's kernel casts through that pinhole pixel, in camera axes (identity pose)
    cam = torch.zeros(len(photo), dtype=torch.int32)
    rays = ops.camera_rays(torch.eye(4)[None], torch.tensor(K, dtype=torch.float32)[None], cam,
                           pinhole, BIG_BOX)
    d = rays.dirs.double().numpy()
    x, y = d[:, 0] / -d[:, 2], -d[:, 1] / -d[:, 2]  # OpenCV's normalized coordinates (y down)
    xd, yd = opencv_distort(x, y, *coeffs)
    back = np.stack([K[0] * xd + K[2], K[1] * yd + K[3]], -1)
    np.testing.assert_allclose(back, photo, atol=2e-3)
    # and the distortion is not nothing: the pinhole pixels moved by pixels at the border
    assert np.abs(pinhole.numpy() - photo).max() > 2.0


def test_distort_pixels_inverts_undistort_pixels():
    K = torch.tensor([80.0, 80.0, 40.0, 30.0], dtype=torch.float64)
    coeffs = torch.tensor([0.12, -0.05, -0.002, 0.003, 0.0], dtype=torch.float64)
    px = torch.rand(200, 2, dtype=torch.float64) * torch.tensor([80.0, 60.0])
    back = distortion.distort_pixels(distortion.undistort_pixels(px, K, coeffs), K, coeffs)
    torch.testing.assert_close(back, px, atol=1e-8, rtol=0)


def test_training_views_gather_the_undistorted_pixels_of_their_lens():
    from picawarp.train.trainer import Views

    H, W = 5, 7
    K = torch.tensor([[9.0, 9.5, 3.4, 2.6], [9.0, 9.5, 3.4, 2.6], [8.0, 8.0, 3.5, 2.5]])
    dist = torch.tensor([[-0.2, 0.05, 0.01, 0.0, 0.0]] * 2 + [[0.1, 0.0, 0.0, -0.01, 0.0]])
    views = Views(torch.zeros(3, H, W, 3), torch.eye(4).repeat(3, 1, 1), K, H, W, None, dist)
    table, index = views.photo_pixels()
    assert table.shape == (2, H * W, 2) and index[0] == index[1] != index[2]
    v, u = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    photo = torch.stack([u.flatten(), v.flatten()], -1).float() + 0.5
    for i in range(3):
        torch.testing.assert_close(table[index[i]], distortion.undistort_pixels(photo, K[i], dist[i]))
        torch.testing.assert_close(views.ray_pixels(i), table[index[i]])


# ---- hand-made captures ----------------------------------------------------------------------

def ring_cameras(n, radius, centre=(0.0, 0.0, 0.0), height=0.6):
    out = []
    for i in range(n):
        phi = 2 * math.pi * i / n
        eye = np.array(centre) + radius * np.array([math.cos(phi), math.sin(phi), height])
        out.append(look_at(eye, centre))
    return np.stack(out)


def sphere_masks(c2w, K, H, W, centre, r):
    """(N, H, W) bool: the pixels (centres, pinhole) whose rays hit the sphere."""
    v, u = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    d_cam = np.stack([(u - K[2]) / K[0], -(v - K[3]) / K[1], -np.ones_like(u)], -1)
    masks = []
    for m in c2w:
        d = d_cam @ m[:3, :3].T
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        oc = m[:3, 3] - centre
        b = d @ oc
        masks.append(b * b - (oc @ oc - r * r) > 0)
    return np.stack(masks)


def write_png(path, array):
    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, array, extension=".png")


def nerfstudio_capture(root, n=9, H=12, W=16, masks=True, **top):
    """A capture of a sphere (radius 0.5 at (2, -1, 3)) seen by a ring of n cameras, frames
    written in reverse name order, per-frame focal lengths, masks; returns (json path, c2w,
    focal lengths by frame name)."""
    centre = np.array([2.0, -1.0, 3.0])
    c2w = ring_cameras(n, 4.0, centre)
    frames, focal = [], {}
    for i in reversed(range(n)):
        fl = (14.0 + i) * W / 16  # per frame
        K = (fl, fl * 1.1, W / 2 + 0.3, H / 2 - 0.2)
        mask = sphere_masks(c2w[i:i + 1], K, H, W, centre, 0.5)[0]
        rgb = np.zeros((H, W, 3), np.uint8)
        rgb[..., 0] = 200
        rgb[..., 2] = 40 + 10 * i
        write_png(root / "images" / f"frame_{i:03d}.png", rgb)
        frame = {"file_path": f"images/frame_{i:03d}.png", "transform_matrix": c2w[i].tolist(),
                 "fl_x": K[0], "fl_y": K[1]}
        if masks:
            write_png(root / "masks" / f"frame_{i:03d}.png", (mask * 255).astype(np.uint8))
            frame["mask_path"] = f"masks/frame_{i:03d}.png"
        frames.append(frame)
        focal[f"frame_{i:03d}"] = K
    meta = {"camera_model": "PINHOLE", "cx": W / 2 + 0.3, "cy": H / 2 - 0.2, "w": W, "h": H,
            **top, "frames": frames}
    path = root / "transforms.json"
    path.write_text(json.dumps(meta))
    return path, c2w, focal


def test_nerfstudio_split_intrinsics_masks_and_normalization(tmp_path):
    path, c2w, focal = nerfstudio_capture(tmp_path, H=48, W=64)
    train = captures.load_split(tmp_path, "train", background=(0.0, 1.0, 0.0))
    test = captures.load_split(path, "test", background=(0.0, 1.0, 0.0))
    # nerfstudio's interval split on the frames sorted by name: 0 and 8 held out
    names = lambda s: [p.rsplit("/", 1)[-1][:-4] for p in s.file_names]  # noqa: E731
    assert names(test) == ["frame_000", "frame_008"]
    assert names(train) == [f"frame_{i:03d}" for i in range(1, 8)]
    assert captures.load_split(path, "val").file_names == test.file_names
    # per-frame intrinsics win over the top level's
    for name, K in zip(names(train), train.intrinsics.tolist()):
        np.testing.assert_allclose(K, focal[name], rtol=1e-6)
    # the mask is the alpha: outside it the background (green), inside the photo's colour
    a = train.alpha[0]
    assert 0 < float(a.mean()) < 1
    np.testing.assert_allclose(train.images[0][a == 0].numpy(), [[0.0, 1.0, 0.0]] * int((a == 0).sum()))
    np.testing.assert_allclose(train.images[0][a == 1][:, 0].numpy(), 200 / 255, rtol=1e-6)
    # normalization: from the masks' visual hull of the sphere (radius 0.5 at (2, -1, 3)): it
    # holds the sphere, and exceeds it by little (9 views of 64 x 48, masks grown by a pixel)
    norm = train.normalization
    assert train.capture["normalized_by"] == "the masks' visual hull"
    np.testing.assert_allclose(norm["offset"], [2.0, -1.0, 3.0], atol=0.1)
    half = 1.0 / norm["scale"]
    assert 0.5 <= half - np.abs(np.array(norm["offset"]) - [2.0, -1.0, 3.0]).max() and half < 0.5 * 1.3
    s, o = norm["scale"], np.array(norm["offset"])
    order = [int(n[-3:]) for n in names(train)]
    np.testing.assert_allclose(train.c2w[:, :3, 3].numpy(), s * (c2w[order, :3, 3] - o), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(train.c2w[:, :3, :3].numpy(), c2w[order, :3, :3], atol=1e-6)
    assert train.distortion is None and torch.equal(train.box, test.box)
    # the sphere, in scene units, lies inside the scene box
    lo, hi = train.box.numpy()
    assert np.all(lo < s * (np.array([2, -1, 3]) - o) - s * 0.5) and np.all(hi > s * (np.array([2, -1, 3]) - o) + s * 0.5)


def test_explicit_split_lists(tmp_path):
    path, _, _ = nerfstudio_capture(tmp_path, masks=False, train_filenames=[
        "images/frame_002.png", "./images/frame_004.png"], test_filenames=["images/frame_006.png"])
    assert [p[-13:] for p in captures.load_split(path, "train").file_names] == \
        ["frame_002.png", "frame_004.png"]
    for split in ("val", "test"):  # no val list: the test list serves both
        assert captures.load_split(path, split).file_names[0].endswith("frame_006.png")


def test_downscaled_images_from_their_folder(tmp_path):
    path, _, focal = nerfstudio_capture(tmp_path, masks=False)
    for p in (tmp_path / "images").iterdir():
        write_png(tmp_path / "images_2" / p.name, np.full((6, 8, 3), 90, np.uint8))
    s = captures.load_split(path, "test", downscale=2)
    assert (s.H, s.W) == (6, 8) and all("images_2" in f for f in s.file_names)
    np.testing.assert_allclose(s.intrinsics[0].numpy(), np.array(focal["frame_000"]) / 2, rtol=1e-6)
    np.testing.assert_allclose(s.images.numpy(), 90 / 255, rtol=1e-6)
    s3 = captures.load_split(path, "test", downscale=4)  # no images_4: averaged in memory
    assert (s3.H, s3.W) == (3, 4)


def test_opencv_capture_casts_rays_through_the_distorted_pixels(tmp_path):
    path, _, _ = nerfstudio_capture(tmp_path, masks=False, camera_model="OPENCV", k1=-0.1, k2=0.02,
                                    p1=0.001, p2=-0.002)
    s = captures.load_split(path, "train")
    np.testing.assert_allclose(s.distortion[0].numpy(), [-0.1, 0.02, 0.001, -0.002, 0.0], rtol=1e-6)
    # without masks or points the bound is what the cameras look at: centred on the ring's centre
    assert s.capture["normalized_by"] == "the cameras' common view"
    np.testing.assert_allclose(s.normalization["offset"], [2.0, -1.0, 3.0], atol=1e-6)


def test_ply_points_bound_the_object(tmp_path):
    pts = trimesh.creation.icosphere(2, radius=0.5).vertices + [2.0, -1.0, 3.0]
    trimesh.PointCloud(pts).export(tmp_path / "sparse_pc.ply")
    path, _, _ = nerfstudio_capture(tmp_path, masks=False, ply_file_path="sparse_pc.ply")
    s = captures.load_split(path, "train")
    assert s.capture["normalized_by"] == "the sparse points"
    np.testing.assert_allclose(s.normalization["offset"], [2.0, -1.0, 3.0], atol=0.02)
    assert 1.0 / s.normalization["scale"] == pytest.approx(0.5 * 1.1, rel=0.06)  # grown by 5% a side


def test_without_masks_the_background_model_bounds_the_object_by_the_cameras(tmp_path):
    """The sparse points of a capture without masks hold the room too: with the background
    model (on, or auto: photos without masks) the box is what the cameras look at instead."""
    rng = np.random.default_rng(0)
    room = rng.uniform(-8, 8, (400, 3)) + [2.0, -1.0, 3.0]  # walls and floor, all around
    trimesh.PointCloud(room).export(tmp_path / "sparse_pc.ply")
    path, _, _ = nerfstudio_capture(tmp_path, masks=False, ply_file_path="sparse_pc.ply")
    off = captures.load_split(path, "train")
    assert off.capture["normalized_by"] == "the sparse points"
    assert 1.0 / off.normalization["scale"] > 6.0  # the room's half-size
    for setting in ("auto", "on"):
        s = captures.load_split(path, "train", background_model=setting)
        assert s.capture["normalized_by"] == "the cameras' common view"
        np.testing.assert_allclose(s.normalization["offset"], [2.0, -1.0, 3.0], atol=1e-6)
        assert 1.0 / s.normalization["scale"] < 3.0


def test_capture_box_wins(tmp_path):
    path, _, _ = nerfstudio_capture(tmp_path)
    s = captures.load_split(path, "train", object_box=[0, -2, 2, 4, 0, 3])
    assert s.normalization == {"scale": 0.5, "offset": [2.0, -1.0, 2.5]}
    np.testing.assert_allclose(s.box.numpy(), [[-1.25, -0.75, -0.5], [1.25, 0.75, 0.5]])


def test_instant_ngp_unit_cube_is_the_bound(tmp_path):
    c2w = ring_cameras(9, 4.0)
    write_png(tmp_path / "a.png", np.zeros((4, 4, 3), np.uint8))
    meta = {"camera_angle_x": 0.8, "aabb_scale": 4, "scale": 0.25, "offset": [0.5, 0.3, 0.7],
            "frames": [{"file_path": "a.png", "transform_matrix": m.tolist()} for m in c2w]}
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    s = captures.load_split(tmp_path, "train")
    assert s.capture["format"] == "instant-ngp" and s.capture["aabb_scale"] == 4
    # x_ngp = cycle(0.25 x + offset) in [0, 1]^3, the offset added in the capture's axes:
    # x in [-0.5, 0.5] / 0.25, y in [-0.3, 0.7] / 0.25, z in [-0.7, 0.3] / 0.25
    lo = np.array([-0.5, -0.3, -0.7]) / 0.25
    hi = np.array([0.5, 0.7, 0.3]) / 0.25
    np.testing.assert_allclose(s.normalization["offset"], (lo + hi) / 2, atol=1e-9)
    assert s.normalization["scale"] == pytest.approx(0.25 * 2)
    assert s.intrinsics[0, 0] == pytest.approx(2.0 / math.tan(0.4))


# ---- instant-NGP's transforms.json as colmap2nerf.py writes it -------------------------------

def colmap2nerf_camera(w, h, fl_x, fl_y, cx, cy, k1=0.0, k2=0.0, p1=0.0, p2=0.0):
    """A camera's keys as instant-NGP's scripts/colmap2nerf.py writes them (from a COLMAP
    PINHOLE or OPENCV camera): floats for w and h, k3 and k4 zero, the fields of view."""
    angle_x, angle_y = 2 * math.atan(w / (2 * fl_x)), 2 * math.atan(h / (2 * fl_y))
    return {"w": float(w), "h": float(h), "fl_x": fl_x, "fl_y": fl_y, "k1": k1, "k2": k2, "k3": 0,
            "k4": 0, "p1": p1, "p2": p2, "cx": cx, "cy": cy, "is_fisheye": False,
            "camera_angle_x": angle_x, "camera_angle_y": angle_y,
            "fovx": math.degrees(angle_x), "fovy": math.degrees(angle_y)}


NGP_CAMERAS = [colmap2nerf_camera(16, 12, 14.0, 15.0, 8.2, 5.9),
               colmap2nerf_camera(16, 12, 13.0, 13.5, 7.7, 6.1, k1=-0.05, k2=0.01, p1=0.001, p2=0.002)]


def colmap2nerf_capture(root, n=10, cameras=1, missing=(5,), **top):
    """transforms.json as colmap2nerf.py writes it for ``cameras`` COLMAP cameras (one: its keys
    at the top level; more: each frame its camera's): ``aabb_scale``, frames in COLMAP's order
    (not by name) with ``"file_path": "./images/frame_K.jpg"`` (K = 1..n, relative to the json),
    a ``sharpness`` and a pose of a ring of cameras 4 units from the origin looking at it, z up;
    the JPEGs of frames ``missing`` (K) deleted afterwards. Returns (json path, {K: c2w},
    {K: camera keys})."""
    c2w = ring_cameras(n, 4.0)
    frames, poses, camera_of = [], {}, {}
    for i in np.random.default_rng(5).permutation(n):
        k = int(i) + 1
        path = root / "images" / f"frame_{k}.jpg"
        path.parent.mkdir(parents=True, exist_ok=True)
        iio.imwrite(path, np.full((12, 16, 3), (20 * k, 120, 200 - 10 * k), np.uint8), extension=".jpg")
        frame = {"file_path": f"./images/frame_{k}.jpg", "sharpness": 40.0 + 3.1 * k,
                 "transform_matrix": c2w[i].tolist()}
        camera_of[k] = NGP_CAMERAS[k % cameras]
        if cameras > 1:
            frame.update(camera_of[k])
        frames.append(frame)
        poses[k] = c2w[i]
    meta = {**(NGP_CAMERAS[0] if cameras == 1 else {}), "aabb_scale": 16, **top, "frames": frames}
    path = root / "transforms.json"
    path.write_text(json.dumps(meta, indent=2))
    for k in missing:
        (root / "images" / f"frame_{k}.jpg").unlink()
    return path, poses, camera_of


def cycle(v):
    """instant-NGP's axes of capture vectors (..., 3): (y, z, x) (nerf_loader.h)."""
    return v[..., [1, 2, 0]]


def uncycle(v):
    return v[..., [2, 0, 1]]


def nerf_matrix_to_ngp(c2w, scale, offset):
    """instant-NGP's camera matrix (3 x 4) of a transforms.json pose, as nerf_loader.h's
    nerf_matrix_to_ngp computes it: columns 1 and 2 negated, the position scaled and offset,
    then the rows cycled."""
    m = c2w[:3].copy()
    m[:, 1:3] *= -1
    m[:, 3] = m[:, 3] * scale + offset
    return m[[1, 2, 0]]


def frame_number(file_name):
    return int(file_name.rsplit("_", 1)[1].split(".")[0])


# variant: (top-level keys, instant-NGP's scale and offset worked out by hand from its loader:
# defaults 0.33 and 0.5; "aabb" fits that box in the unit cube: scale 1 / longest side 4,
# offset 0.5 - scale * centre (1, -0.5, 1))
NGP_PLACEMENTS = {
    "as colmap2nerf writes it": ({}, 0.33, [0.5, 0.5, 0.5]),
    "scale and offset": ({"scale": 0.2, "offset": [0.4, 0.6, 0.5]}, 0.2, [0.4, 0.6, 0.5]),
    "offset one number": ({"scale": 0.25, "offset": 0.45}, 0.25, [0.45, 0.45, 0.45]),
    "aabb": ({"aabb": [[-1, -2, 0], [3, 1, 2]], "scale": 7}, 0.25, [0.25, 0.625, 0.25]),
}


@pytest.mark.parametrize("placement", list(NGP_PLACEMENTS))
def test_colmap2nerf_output_reads_as_instant_ngp_reads_it(tmp_path, capsys, placement):
    top, scale, offset = NGP_PLACEMENTS[placement]
    path, poses, _ = colmap2nerf_capture(tmp_path, integer_depth_scale=0.001, up=[0, 0, 1], **top)
    captures._CACHE.clear()
    train = captures.load_split(path, "train")
    test = captures.load_split(tmp_path, "test")
    # the frame without its image is skipped, with one warning line for the capture
    warnings = [line for line in capsys.readouterr().err.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1 and "1 of 10 frames skipped" in warnings[0] and "frame_5.jpg" in warnings[0]
    # the frames in instant-NGP's natural order (frame_2 before frame_10), split every 8th
    kept = [1, 2, 3, 4, 6, 7, 8, 9, 10]
    assert [frame_number(f) for f in test.file_names] == [kept[0], kept[8]]
    assert [frame_number(f) for f in train.file_names] == kept[1:8]
    # the poses: instant-NGP's unit cube [0, 1]^3 is the object's [-1, 1]^3 (the scene box
    # grown by 0.25): x_scene = 2 uncycle(x_ngp) - 1, axes as instant-NGP's camera has them
    # (its columns 1 and 2 negated)
    np.testing.assert_allclose(train.box.numpy(), [[-1.25] * 3, [1.25] * 3], atol=1e-6)
    for split in (train, test):
        for c2w, name in zip(split.c2w.double().numpy(), split.file_names):
            ngp = nerf_matrix_to_ngp(poses[frame_number(name)], scale, np.array(offset))
            np.testing.assert_allclose(c2w[:3, 3], 2 * uncycle(ngp[:, 3]) - 1, atol=1e-5)
            np.testing.assert_allclose(c2w[:3, :3], uncycle(ngp[:, :3].T).T * [1, -1, -1], atol=1e-6)
    # intrinsics: fl_x in pixels of the image (w is its width), the principal point cx / w of it
    camera = NGP_CAMERAS[0]
    np.testing.assert_allclose(train.intrinsics.numpy(), [[camera["fl_x"], camera["fl_y"],
                                                           camera["cx"], camera["cy"]]] * 7, rtol=1e-6)
    assert train.distortion is None and train.capture["aabb_scale"] == 16


def test_colmap2nerf_cameras_per_frame(tmp_path):
    path, _, camera_of = colmap2nerf_capture(tmp_path, cameras=2, missing=())
    s = captures.load_split(path, "train")
    for K, D, name in zip(s.intrinsics.numpy(), s.distortion.numpy(), s.file_names):
        camera = camera_of[frame_number(name)]
        np.testing.assert_allclose(K, [camera["fl_x"], camera["fl_y"], camera["cx"], camera["cy"]], rtol=1e-6)
        np.testing.assert_allclose(D, [camera["k1"], camera["k2"], camera["p1"], camera["p2"], 0.0], rtol=1e-6)
    assert len({tuple(K) for K in s.intrinsics.tolist()}) == 2


def test_n_frames_and_sharpness_discard_threshold_pick_frames_as_instant_ngp(tmp_path, capsys):
    """n_frames keeps the first frames in instant-NGP's order; sharpness_discard_threshold t drops
    a frame whose sharpness is at most t times its neighbours' mean (frame_3's 5 against about
    45, at t = 0.5; the others' are within 20% of their neighbours')."""
    path, _, _ = colmap2nerf_capture(tmp_path, n_frames=8, sharpness_discard_threshold=0.5)
    meta = json.loads(path.read_text())
    next(f for f in meta["frames"] if f["file_path"].endswith("frame_3.jpg"))["sharpness"] = 5.0
    path.write_text(json.dumps(meta))
    s = captures.load_split(path, "train")
    test = captures.load_split(path, "test")
    names = sorted(frame_number(f) for f in s.file_names + test.file_names)
    assert names == [1, 2, 4, 6, 7, 8]
    warning = capsys.readouterr().err.strip().splitlines()[-1]
    assert "2 of 8 frames skipped" in warning and "1 whose image file is missing" in warning \
        and "1 whose sharpness" in warning


def test_a_capture_of_missing_images_is_one_line_error(tmp_path):
    colmap2nerf_capture(tmp_path, n=3, missing=(1, 2, 3))
    one_line_error(lambda: captures.load_split(tmp_path, "train"), "no frame to train on",
                   "3 whose image file is missing")


def warning_lines(capsys):
    return [line for line in capsys.readouterr().err.splitlines() if line.startswith("warning:")]


@pytest.mark.parametrize("lists", [False, True])
def test_nerfstudio_frames_without_their_image_are_skipped(tmp_path, capsys, lists):
    """Frames 3 and 8 of 9 without their image: skipped with one warning line for the capture,
    the interval split made of the 7 left (frame 0 held out), or the split lists without them."""
    path, c2w, _ = nerfstudio_capture(tmp_path, masks=False)
    if lists:
        meta = json.loads(path.read_text())
        meta["train_filenames"] = [f"images/frame_{i:03d}.png" for i in range(1, 8)]
        meta["test_filenames"] = ["images/frame_000.png", "images/frame_008.png"]
        path.write_text(json.dumps(meta))
    for i in (3, 8):
        (tmp_path / "images" / f"frame_{i:03d}.png").unlink()
    captures._CACHE.clear()
    train = captures.load_split(path, "train")
    test = captures.load_split(path, "test")
    warnings = warning_lines(capsys)
    assert len(warnings) == 1, warnings
    assert "2 of 9 frames skipped" in warnings[0] and "images/frame_003.png, ..." in warnings[0]
    number_of = lambda name: int(Path(name).stem.split("_")[1])  # noqa: E731
    assert [number_of(f) for f in train.file_names] == [1, 2, 4, 5, 6, 7]
    assert [number_of(f) for f in test.file_names] == [0]
    # each kept frame keeps its own pose (the normalization: a scale and an offset)
    s, offset = train.normalization["scale"], np.array(train.normalization["offset"])
    for k, name in enumerate(train.file_names):
        np.testing.assert_allclose(train.c2w[k, :3, 3].numpy(), s * (c2w[number_of(name), :3, 3] - offset),
                                   rtol=1e-5, atol=1e-5)


def test_nerfstudio_split_list_of_missing_images_alone_is_one_line_error(tmp_path):
    path, _, _ = nerfstudio_capture(tmp_path, masks=False)
    meta = json.loads(path.read_text())
    meta["train_filenames"] = [f"images/frame_{i:03d}.png" for i in range(1, 9)]
    meta["test_filenames"] = ["images/frame_000.png"]
    path.write_text(json.dumps(meta))
    (tmp_path / "images" / "frame_000.png").unlink()
    captures._CACHE.clear()
    one_line_error(lambda: captures.load_split(path, "train"), "'test_filenames'", "skipped")


def test_colmap_images_without_their_file_are_skipped(tmp_path, capsys):
    root = colmap_capture(tmp_path / "c")
    (root / "images" / "img_4.png").unlink()
    captures._CACHE.clear()
    train = captures.load_split(root, "train")
    test = captures.load_split(root / "sparse" / "0", "test")
    warnings = warning_lines(capsys)
    assert len(warnings) == 1 and "1 of 9 frames skipped" in warnings[0], warnings
    assert "1 whose image file is missing (images/img_4.png)" in warnings[0]
    names = sorted(Path(f).name for f in train.file_names + test.file_names)
    assert names == [f"img_{i}.png" for i in (0, 1, 2, 3, 5, 6, 7, 8)]
    for i in range(9):
        (root / "images" / f"img_{i}.png").unlink(missing_ok=True)
    captures._CACHE.clear()
    one_line_error(lambda: captures.load_split(root, "train"), "no frame to train on",
                   "9 whose image file is missing")


@pytest.mark.parametrize("top", [{"aabb_scale": 128}, {"aabb_scale": 1}, {"aabb_scale": 3.0},
                                 {"x_fov": 53.0, **dict.fromkeys(["fl_x", "fl_y", "camera_angle_x", "camera_angle_y"])},
                                 {"camera_angle_y": 0.8, **dict.fromkeys(["fl_x", "fl_y", "camera_angle_x"])},
                                 {"enable_depth_loading": True, "render_aabb": [[0, 0, 0], [1, 1, 1]],
                                  "sharpen": 0.5, "n_extra_learnable_dims": 16},
                                 {"scale": None, "offset": None, "aabb": None, "aabb_scale": None,
                                  "n_frames": None, "sharpness_discard_threshold": None}])
def test_instant_ngp_accepts(tmp_path, top):
    path, _, _ = colmap2nerf_capture(tmp_path, n=3, missing=())
    meta = json.loads(path.read_text())
    meta.update(top)
    keep_nulls = "scale" in top  # nulls: no value
    path.write_text(json.dumps({k: v for k, v in meta.items() if v is not None or keep_nulls}))
    s = captures.load_split(path, "test")
    fx, fy = s.intrinsics[0, :2].tolist()
    if "x_fov" in top:  # degrees, and fy the same where only x is given
        assert fx == pytest.approx(8 / math.tan(math.radians(26.5))) and fy == pytest.approx(fx)
    elif "camera_angle_y" in top:
        assert fx == pytest.approx(6 / math.tan(0.4)) and fy == pytest.approx(fx)


# ---- COLMAP ---------------------------------------------------------------------------------

def rotation_to_qvec(R):
    w = math.sqrt(max(0.0, 1 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    return np.array([w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w),
                     (R[1, 0] - R[0, 1]) / (4 * w)])


COLMAP_CAMERAS = [(1, "PINHOLE", 16, 12, [14.0, 15.0, 8.2, 5.9]),
                  (2, "OPENCV", 16, 12, [13.0, 13.5, 7.7, 6.1, -0.05, 0.01, 0.001, 0.002])]


def colmap_world_to_camera(n=9):
    """(R, t) of n cameras: OpenCV axes, looking at the point (1, 2, -3) from a tilted ring."""
    out = []
    for i in range(n):
        phi = 2 * math.pi * i / n
        eye = np.array([1.0, 2.0, -3.0]) + 5 * np.array([math.cos(phi), 0.5, math.sin(phi)])
        z = np.array([1.0, 2.0, -3.0]) - eye
        z /= np.linalg.norm(z)
        x = np.cross(z, [0.0, -1.0, 0.0])
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])  # rows: camera axes in world
        out.append((R, -R @ eye))
    return out


def num(values):
    return " ".join(f"{float(v):.17g}" for v in values)


def write_colmap_text(folder, poses, points):
    folder.mkdir(parents=True)
    lines = ["# Camera list", *(f"{c} {m} {w} {h} " + num(p) for c, m, w, h, p in COLMAP_CAMERAS)]
    (folder / "cameras.txt").write_text("\n".join(lines) + "\n")
    lines = ["# Image list with two lines of data per image:", "#   IMAGE_ID, QW, ..."]
    for i, (R, t) in enumerate(poses):
        q = rotation_to_qvec(R)
        lines.append(f"{i + 1} " + num([*q, *t]) + f" {1 + i % 2} img_{i}.png")
        lines.append("" if i % 2 else "1.5 2.5 -1 3.0 4.0 7")  # empty 2-D points lines too
    (folder / "images.txt").write_text("\n".join(lines) + "\n")
    lines = [f"{k + 1} {num(p)} 10 20 30 0.5 1 0 2 1" for k, p in enumerate(points)]
    (folder / "points3D.txt").write_text("# 3D point list\n" + "\n".join(lines) + "\n")


MODEL_IDS = {"PINHOLE": 1, "OPENCV": 4, "FULL_OPENCV": 6}


def write_colmap_binary(folder, poses, points, cameras_=COLMAP_CAMERAS):
    folder.mkdir(parents=True)
    b = struct.pack("<Q", len(cameras_))
    for c, m, w, h, p in cameras_:
        b += struct.pack("<iiQQ", c, MODEL_IDS[m], w, h) + struct.pack(f"<{len(p)}d", *p)
    (folder / "cameras.bin").write_bytes(b)
    b = struct.pack("<Q", len(poses))
    for i, (R, t) in enumerate(poses):
        b += struct.pack("<i7di", i + 1, *rotation_to_qvec(R), *t, 1 + i % 2)
        b += f"img_{i}.png".encode() + b"\0" + struct.pack("<Q", 2) + struct.pack("<ddqddq", 1, 2, -1, 3, 4, 5)
    (folder / "images.bin").write_bytes(b)
    b = struct.pack("<Q", len(points))
    for k, p in enumerate(points):
        b += struct.pack("<Q3d3Bd", k + 1, *p, 10, 20, 30, 0.5) + struct.pack("<Q", 2) + struct.pack("<iiii", 1, 0, 2, 1)
    (folder / "points3D.bin").write_bytes(b)


@pytest.mark.parametrize("fmt", ["txt", "bin"])
def test_colmap_model_poses_project_like_colmap(tmp_path, fmt):
    poses = colmap_world_to_camera()
    points = np.random.default_rng(0).normal([1.0, 2.0, -3.0], 0.4, (40, 3))
    model = tmp_path / "sparse" / "0"
    (write_colmap_text if fmt == "txt" else write_colmap_binary)(model, poses, points)
    for i in range(len(poses)):
        write_png(tmp_path / "images" / f"img_{i}.png", np.full((12, 16, 3), 128, np.uint8))
    s = captures.load_split(tmp_path, "train")
    assert s.capture["format"] == "colmap" and s.capture["normalized_by"] == "the sparse points"
    norm = s.normalization
    # a world point seen by COLMAP's camera at pixel (u, v) lies on picawarp's ray of (u, v)
    X = points[:5]
    frames = [int(f.rsplit("_", 1)[1][:-4]) for f in s.file_names]
    for j, i in enumerate(frames):
        R, t = poses[i]
        cid, model_name, w, h, p = COLMAP_CAMERAS[i % 2]
        xc = X @ R.T + t
        x, y = xc[:, 0] / xc[:, 2], xc[:, 1] / xc[:, 2]
        if model_name == "OPENCV":
            x, y = opencv_distort(x, y, *p[4:])
        uv = np.stack([p[0] * x + p[2], p[1] * y + p[3]], -1)
        px = torch.tensor(uv, dtype=torch.float32)
        if s.distortion is not None:
            px = distortion.undistort_pixels(px, s.intrinsics[j], s.distortion[j])
        rays = ops.camera_rays(s.c2w[j:j + 1], s.intrinsics[j:j + 1], torch.zeros(5, dtype=torch.int32),
                               px, BIG_BOX)
        Xs = norm["scale"] * (X - np.array(norm["offset"]))
        o, d = rays.origins.double().numpy(), rays.dirs.double().numpy()
        off_ray = (Xs - o) - ((Xs - o) * d).sum(-1, keepdims=True) * d
        np.testing.assert_allclose(np.linalg.norm(off_ray, axis=-1), 0, atol=2e-4)
    assert s.distortion is not None and float(s.distortion.abs().sum()) > 0


def test_colmap_text_and_binary_agree(tmp_path):
    poses = colmap_world_to_camera(5)
    points = np.random.default_rng(1).normal(size=(7, 3))
    write_colmap_text(tmp_path / "t", poses, points)
    write_colmap_binary(tmp_path / "b", poses, points)
    a, b = colmap.read_model(tmp_path / "t"), colmap.read_model(tmp_path / "b")
    np.testing.assert_allclose(a.points, b.points)
    np.testing.assert_allclose(a.points, points)
    for i in a.images:
        np.testing.assert_allclose(colmap.camera_to_world(a.images[i]), colmap.camera_to_world(b.images[i]))
        assert a.images[i].name == b.images[i].name
    assert [c.params.tolist() for c in a.cameras.values()] == [c.params.tolist() for c in b.cameras.values()]


# ---- normalization round trip ---------------------------------------------------------------

def test_mesh_moved_by_a_similarity_comes_back_in_its_frame(tmp_path):
    """A capture of a mesh under x' = 3.7 R x + t: the scene-space mesh (the field's frame)
    denormalized by the run's record is the moved mesh, and the unmoved capture's scene-space
    mesh is the same up to the rotation (the normalization takes out scale and position)."""
    mesh = trimesh.creation.box(extents=(1.0, 0.6, 0.4))
    angle = 0.7
    R = trimesh.transformations.rotation_matrix(angle, [1, 2, 3])[:3, :3]
    t = np.array([10.0, -4.0, 7.0])
    moved = mesh.copy()
    moved.vertices = 3.7 * mesh.vertices @ R.T + t
    root = tmp_path / "cap"
    for name, m, transform in (("plain", mesh, lambda x: x), ("moved", moved, lambda x: 3.7 * x @ R.T + t)):
        folder = root / name
        folder.mkdir(parents=True)
        trimesh.PointCloud(m.vertices).export(folder / "points.ply")
        c2w = ring_cameras(9, 3.0)
        frames = []
        for i, c in enumerate(c2w):
            c = c.copy()
            c[:3, :3] = (R if name == "moved" else np.eye(3)) @ c[:3, :3]
            c[:3, 3] = transform(c[None, :3, 3])[0]
            write_png(folder / f"{i}.png", np.zeros((4, 4, 3), np.uint8))
            frames.append({"file_path": f"{i}.png", "transform_matrix": c.tolist()})
        (folder / "transforms.json").write_text(json.dumps({"fl_x": 4.0, "w": 4, "h": 4, "ply_file_path":
                                                            "points.ply", "frames": frames}))
    plain = captures.load_split(root / "plain", "train")
    split = captures.load_split(root / "moved", "train")
    norm = split.normalization
    scene = moved.copy()
    scene.vertices = norm["scale"] * (moved.vertices - np.array(norm["offset"]))
    # the field sees the object inside its box ...
    assert np.all(scene.vertices > split.box[0].numpy()) and np.all(scene.vertices < split.box[1].numpy())
    # ... with the cameras where they were relative to it: ray geometry is scale-free, so a
    # scene point projects to the same pixel whichever capture it came from
    j = 0
    Xp = plain.normalization["scale"] * (mesh.vertices - np.array(plain.normalization["offset"]))
    cam_plain = (Xp - plain.c2w[j, :3, 3].double().numpy()) @ plain.c2w[j, :3, :3].double().numpy()
    cam_moved = (scene.vertices - split.c2w[j, :3, 3].double().numpy()) @ split.c2w[j, :3, :3].double().numpy()
    proj = lambda c: c[:, :2] / c[:, 2:]  # noqa: E731
    np.testing.assert_allclose(proj(cam_moved), proj(cam_plain), atol=1e-4)
    # and the record a run keeps brings the scene-space mesh back to the capture's coordinates
    from picawarp.train import config, run
    from picawarp.train.checkpoint import run_normalization
    out = tmp_path / "run"
    out.mkdir()
    run.record_capture(out, split)
    cfg = config.TrainConfig(data=str(root / "moved"), background_model="off")  # (as loaded above)
    back = scenes.denormalize_mesh(scene, run_normalization(out, cfg))
    np.testing.assert_allclose(back.vertices, moved.vertices, atol=1e-6 * 3.7)
    # without the record it is worked out again from the capture, the same
    assert run_normalization(tmp_path / "elsewhere", cfg) == norm


# ---- refusals: one line each ----------------------------------------------------------------

def one_line_error(fn, *match):
    with pytest.raises(UserError) as e:
        fn()
    msg = str(e.value)
    assert "\n" not in msg, msg
    for m in match:
        assert m in msg, msg
    return msg


@pytest.mark.parametrize("change, match", [
    ({"camera_model": "OPENCV_FISHEYE"}, ["camera_model 'OPENCV_FISHEYE' is not supported"]),
    ({"camera_model": "EQUIRECTANGULAR"}, ["EQUIRECTANGULAR"]),
    ({"camera_model": "OPENCV", "k4": 0.1}, ["'k4'"]),
    ({"k1": "big"}, ["'k1' must be a finite number"]),
    ({"w": -3}, ["'w' = -3 must be positive"]),
    ({"train_filenames": ["images/nope.png"], "val_filenames": ["images/frame_000.png"]},
     ["train_filenames[0]", "no frame's file_path"]),
    ({"train_filenames": "images/frame_001.png", "val_filenames": []}, ["'train_filenames' must be a list"]),
    ({"train_filenames": ["images/frame_001.png"]}, ["neither 'val_filenames'"]),
    ({"test_filenames": ["images/frame_001.png"]}, ["'train_filenames' is not"]),
    ({"ply_file_path": "missing.ply"}, ["ply_file_path", "not found"]),
    ({"frames": []}, ["'frames' is empty"]),
])
def test_nerfstudio_refusals(tmp_path, change, match):
    path, _, _ = nerfstudio_capture(tmp_path)
    meta = json.loads(path.read_text())
    meta.update(change)
    path.write_text(json.dumps(meta))
    captures._CACHE.clear()
    one_line_error(lambda: captures.load_split(path, "train"), *match)


def test_frame_level_refusals(tmp_path):
    path, _, _ = nerfstudio_capture(tmp_path)
    meta = json.loads(path.read_text())
    meta["frames"][3]["mask_path"] = "masks/absent.png"
    path.write_text(json.dumps(meta))
    one_line_error(lambda: captures.load_split(path, "train"), "frames[3] mask_path", "not found")
    meta["frames"][3]["mask_path"] = "masks/small.png"
    write_png(tmp_path / "masks" / "small.png", np.zeros((3, 3), np.uint8))
    path.write_text(json.dumps(meta))
    one_line_error(lambda: captures.load_split(path, "train"), "mask is 3x3", "is 16x12")
    del meta["frames"][3]["mask_path"]
    meta["frames"][2]["transform_matrix"] = [[1, 0], [0, 1]]
    path.write_text(json.dumps(meta))
    one_line_error(lambda: captures.load_split(path, "train"), "frames[", "transform_matrix has shape")


@pytest.mark.parametrize("change, match", [
    ({"is_fisheye": True}, ["'is_fisheye'"]),
    ({"latlong": True}, ["'latlong'", "not supported"]),
    ({"offset": [0.5, 0.5]}, ["'offset' must be a number or [x, y, z]"]),
    ({"offset": "middle"}, ["'offset'"]),
    ({"aabb": [[0, 0, 0], [1, 1]]}, ["'aabb' must be"]),
    ({"scale": 0}, ["'scale' must be a positive"]),
    ({"aabb_scale": "x"}, ["'aabb_scale'"]),
    ({"aabb_scale": 1e300}, ["'aabb_scale' must be a number from 1 to 128", "1e+300"]),
    ({"aabb_scale": 256}, ["'aabb_scale' must be a number from 1 to 128"]),
    ({"aabb_scale": 0.5}, ["'aabb_scale' must be a number from 1 to 128"]),
    ({"aabb_scale": True}, ["'aabb_scale'"]),
    ({"n_frames": 0}, ["'n_frames' must be a positive integer"]),
    ({"n_frames": 2.5}, ["'n_frames' must be a positive integer"]),
    ({"sharpness_discard_threshold": "high"}, ["'sharpness_discard_threshold'"]),
    ({"frames": [{"file_path": "./images/frame_1.jpg", "sharpness": "x", "transform_matrix": np.eye(4).tolist()}]},
     ["frames[0]", "'sharpness' must be a finite number"]),
    ({"frames": [{"file_path": "../frame_1.jpg", "transform_matrix": np.eye(4).tolist()}]},
     ["frames[0]", "leaves the dataset folder"]),
])
def test_instant_ngp_refusals(tmp_path, change, match):
    path, _, _ = colmap2nerf_capture(tmp_path, n=3, missing=())
    meta = json.loads(path.read_text())
    meta.update(change)
    path.write_text(json.dumps(meta))
    captures._CACHE.clear()
    one_line_error(lambda: captures.load_split(tmp_path, "train"), *match)


def test_colmap_refusals(tmp_path):
    poses = colmap_world_to_camera(3)
    full = [(c, "FULL_OPENCV", 16, 12, [14.0, 15.0, 8.0, 6.0] + [0.0] * 8) for c in (1, 2)]
    write_colmap_binary(tmp_path / "m" / "sparse" / "0", poses, np.zeros((0, 3)), full)
    (tmp_path / "m" / "images").mkdir()
    for i in range(3):
        write_png(tmp_path / "m" / "images" / f"img_{i}.png", np.zeros((12, 16, 3), np.uint8))
    one_line_error(lambda: captures.load_split(tmp_path / "m", "train"), "FULL_OPENCV", "supported")
    # truncated binaries, a camera the images name but cameras.bin lacks, text that is no model
    write_colmap_binary(tmp_path / "t", poses, np.zeros((2, 3)))
    data = (tmp_path / "t" / "images.bin").read_bytes()
    (tmp_path / "t" / "images.bin").write_bytes(data[:-30])
    one_line_error(lambda: colmap.read_model(tmp_path / "t"), "images.bin", "truncated")
    (tmp_path / "t" / "images.bin").write_bytes(data)
    (tmp_path / "t" / "points3D.bin").write_bytes(struct.pack("<Q", 10**9))
    one_line_error(lambda: colmap.read_model(tmp_path / "t"), "points3D.bin", "more than the file holds")
    write_colmap_text(tmp_path / "x", poses, np.zeros((0, 3)))
    (tmp_path / "x" / "cameras.txt").write_text("1 PINHOLE 16 12 14 15 8\n")
    one_line_error(lambda: colmap.read_model(tmp_path / "x"), "camera 1 (PINHOLE) has 3 parameters")
    (tmp_path / "x" / "cameras.txt").write_text("7 PINHOLE 16 12 14 15 8 6\n")
    one_line_error(lambda: colmap.read_model(tmp_path / "x"), "names camera 1")
    (tmp_path / "x" / "cameras.txt").write_text("one PINHOLE\n")
    one_line_error(lambda: colmap.read_model(tmp_path / "x"), "line 1 is not")


def test_dataset_format_refusals(tmp_path):
    one_line_error(lambda: captures.dataset_format(tmp_path / "absent"), "no such file")
    one_line_error(lambda: captures.dataset_format(tmp_path), "found none of")
    (tmp_path / "notes.txt").write_text("x")
    one_line_error(lambda: captures.dataset_format(tmp_path / "notes.txt"), "not a transforms.json")
    path, _, _ = nerfstudio_capture(tmp_path / "c")
    one_line_error(lambda: captures.load_split(path, "train", object_box=[0, 0, 0, 1, -1, 1]),
                   "--capture-box 0 0 0 1 -1 1: a box is", "each lo below its hi")


@pytest.mark.slow
def test_train_and_extract_on_a_capture(tmp_path, settings):
    """The commands on a capture: train records its normalization, extract writes the mesh in
    the capture's coordinates (inside the object's bound there), --capture-box is refused for
    a NeRF-synthetic folder."""
    from picawarp.cli import extract, train

    path, _, _ = nerfstudio_capture(tmp_path / "cap", n=10, H=24, W=32, camera_model="OPENCV", k1=-0.05)
    out = tmp_path / "run"
    train.main(["--data", str(path), "--out", str(out), "--iters", "60", "--stage2", "off",
                "--field", "mlp", "--width", "32", "--turntable-frames", "0",
                *settings(rays=256, samples=16, warmup=5)])
    record = json.loads((out / "capture.json").read_text())
    assert record["format"] == "nerfstudio" and record["normalized_by"] == "the masks' visual hull"
    metrics = json.loads((out / "metrics.json").read_text())
    np.testing.assert_allclose(metrics["scene_box"], record["picawarp_box"], rtol=1e-6)
    from picawarp.train.checkpoint import load_field
    trained = load_field(out / "checkpoint.pt")
    lo, hi = torch.tensor(trained.box, dtype=torch.float32)
    with torch.no_grad():  # a level set the barely trained field has: its densest tenth
        sigma = trained.field.sigma(lo + (hi - lo) * torch.rand(4096, 3))
    extract.main([str(out), "--res", "24", "--threshold", f"{float(sigma.quantile(0.9)):.6g}"])
    mesh = trimesh.load(out / "mesh.ply", process=False)
    s, o = record["picawarp_normalization"]["scale"], np.array(record["picawarp_normalization"]["offset"])
    box = np.array(record["picawarp_box"]) / s + o  # the scene box in capture coordinates
    assert np.all(mesh.vertices >= box[0] - 1e-4) and np.all(mesh.vertices <= box[1] + 1e-4)
    assert np.linalg.norm(mesh.vertices.mean(0) - [2.0, -1.0, 3.0]) < 1.0  # near the sphere, not the origin
    # the run validated on the capture's val views, and its test cameras are those it trained
    # with: in the scene box (normalized), not the capture's own frame
    rows = (out / "log.csv").read_text().splitlines()
    assert "val_psnr" in rows[0]
    from picawarp.train.renders import run_cameras
    test_cams = run_cameras(out, trained, "test")
    eyes = test_cams.c2w[:, :3, 3]
    assert len(test_cams) > 0 and np.abs(eyes).max() < 10 * np.abs(np.array(trained.box)).max()
    with pytest.raises(SystemExit) as e:
        train.main(["--data", str(tmp_path / "cap"), "--mesh", "x.ply", "--out", str(tmp_path / "r2")])
    assert e.value.code == 2


# ---- captures without alpha train -----------------------------------------------------------

def colmap_capture(root):
    """A COLMAP model (binary, sparse/0) of the ring of colmap_world_to_camera, its photos in
    images/, no masks."""
    poses = colmap_world_to_camera()
    points = np.random.default_rng(0).normal([1.0, 2.0, -3.0], 0.4, (40, 3))
    write_colmap_binary(root / "sparse" / "0", poses, points)
    for i in range(len(poses)):
        write_png(root / "images" / f"img_{i}.png", np.full((12, 16, 3), (90, 128, 30 + 20 * i), np.uint8))
    return root


def white_masks_capture(root):
    """nerfstudio_capture with every mask all white (the object everywhere)."""
    path, _, _ = nerfstudio_capture(root)
    for mask in (root / "masks").iterdir():
        write_png(mask, np.full((12, 16), 255, np.uint8))
    return path


CAPTURES_WITHOUT_ALPHA = {
    "nerfstudio without masks": lambda root: nerfstudio_capture(root, masks=False)[0],
    "nerfstudio with all-white masks": white_masks_capture,
    "COLMAP without masks": colmap_capture,
    "instant-NGP (colmap2nerf.py)": lambda root: colmap2nerf_capture(root)[0],
}


@pytest.mark.slow
@pytest.mark.parametrize("kind", list(CAPTURES_WITHOUT_ALPHA))
def test_a_capture_without_alpha_trains(tmp_path, kind):
    from test_data import train_a_few_steps

    data = CAPTURES_WITHOUT_ALPHA[kind](tmp_path / "capture")
    split = captures.load_split(data, "train")
    assert torch.all(split.alpha == 1) and torch.all(torch.isfinite(split.images))
    train_a_few_steps(data, tmp_path / "run")


def test_all_white_masks_bound_the_object_as_no_masks_do(tmp_path):
    """A mask with no background outlines nothing: the capture is bounded as one without masks
    (what the cameras look at), not by a hull as large as the views' common frustum."""
    white = captures.load_split(white_masks_capture(tmp_path / "white"), "train")
    plain = captures.load_split(nerfstudio_capture(tmp_path / "plain", masks=False)[0], "train")
    assert white.capture["normalized_by"] == plain.capture["normalized_by"] != "the masks' visual hull"
    assert white.normalization == plain.normalization
    np.testing.assert_allclose(white.normalization["offset"], [2.0, -1.0, 3.0], atol=1e-6)


# ---- decompression bombs: every image a reader opens is refused from its header --------------

@pytest.fixture(scope="module")
def bomb(tmp_path_factory):
    """A 12000 x 12000 grey PNG of zeros: 140 KB."""
    from test_safety import png_bomb

    path = tmp_path_factory.mktemp("bomb") / "bomb.png"
    png_bomb(path, 12000, 12000)
    assert path.stat().st_size < 200_000
    return path


def _bomb_in(root, kind, bomb):
    """A capture of ``kind`` whose one file read as an image of a training view (the photo, its
    mask, its images_2 sibling) is ``bomb``; returns (--data, downscale)."""
    import shutil

    if kind.startswith("COLMAP"):
        colmap_capture(root)
        target = {"COLMAP image": "images/img_1.png", "COLMAP mask": "masks/img_1.png.png",
                  "COLMAP images_2": "images_2/img_1.png"}[kind]
        if kind == "COLMAP images_2":
            for photo in (root / "images").iterdir():
                write_png(root / "images_2" / photo.name, np.zeros((6, 8, 3), np.uint8))
        data = root
    elif kind == "instant-NGP image":
        data, _, _ = colmap2nerf_capture(root, missing=())
        target = "images/frame_2.jpg"  # Pillow goes by the content, not the name
    else:
        data, _, _ = nerfstudio_capture(root)
        target = {"nerfstudio image": "images/frame_003.png", "nerfstudio mask": "masks/frame_003.png",
                  "nerfstudio images_2": "images_2/frame_003.png",
                  "nerfstudio masks_2": "masks_2/frame_003.png"}[kind]
        if "_2" in kind:
            for folder, shape in (("images", (6, 8, 3)), ("masks", (6, 8))):
                for image in (root / folder).iterdir():
                    write_png(root / f"{folder}_2" / image.name, np.zeros(shape, np.uint8))
    (root / target).parent.mkdir(exist_ok=True)
    shutil.copyfile(bomb, root / target)
    return data, 2 if "_2" in kind else 1


@pytest.mark.parametrize("kind", ["nerfstudio image", "nerfstudio mask", "nerfstudio images_2",
                                  "nerfstudio masks_2", "instant-NGP image", "COLMAP image",
                                  "COLMAP mask", "COLMAP images_2"])
def test_a_small_png_of_a_huge_image_is_refused_before_decoding_by_every_reader(tmp_path, monkeypatch,
                                                                              bomb, kind):
    from PIL import Image

    data, downscale = _bomb_in(tmp_path / "capture", kind, bomb)
    decoded = []
    load = Image.Image.load
    monkeypatch.setattr(Image.Image, "load", lambda self: decoded.append(self.size) or load(self))
    captures._CACHE.clear()
    one_line_error(lambda: captures.load_split(data, "train", downscale=downscale),
                   "image is 12000x12000 (144,000,000 pixels), more than the 89,478,485", "refused before decoding")
    assert (12000, 12000) not in decoded
