"""Camera paths (orbits, spirals, nerfstudio camera_path.json), videos (MP4 read back, the GIF
fallback), the training log and its curves: no training here."""

import json
import math

import imageio.v3 as iio
import imageio_ffmpeg
import numpy as np
import pytest
import torch

from picawarp.checks import UserError
from picawarp.data import cameras, images, plots
from picawarp.train import log


def random_unit(rng):
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


@pytest.mark.parametrize("swing, turns", [(0.0, 1.0), (math.radians(20), 2.0)])
def test_orbit_and_spiral_cameras_look_at_the_centre_from_the_radius(swing, turns):
    rng = np.random.default_rng(1)
    center, up = rng.normal(size=3), random_unit(rng)
    radius, elevation, n = 2.7, math.radians(25), 16
    path = cameras.orbit_path(n, center, up, radius, elevation, turns=turns, swing=swing)
    assert path.shape == (n, 4, 4)
    for k, m in enumerate(path):
        r, eye = m[:3, :3], m[:3, 3]
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)  # a rotation
        assert np.linalg.det(r) == pytest.approx(1.0)
        offset = eye - center
        assert np.linalg.norm(offset) == pytest.approx(radius)
        # OpenGL: the camera looks down its -Z axis, at the centre
        np.testing.assert_allclose(-r[:, 2], -offset / radius, atol=1e-12)
        # its elevation above the plane normal to up, as asked (a spiral's swings)
        expected = elevation + swing * math.sin(2 * math.pi * k / n)
        assert math.asin(offset @ up / radius) == pytest.approx(expected, abs=1e-9)
        assert r[:, 1] @ up > 0  # the image's up is towards up
    # the azimuths go round `turns` times, evenly: consecutive eyes equally far apart
    steps = np.linalg.norm(np.diff(path[:, :3, 3], axis=0), axis=1)
    if swing == 0:
        np.testing.assert_allclose(steps, steps[0], rtol=1e-9)
        assert steps[0] == pytest.approx(2 * radius * math.cos(elevation) * math.sin(math.pi / n))


def test_orbit_of_recovers_the_radius_and_elevation_of_an_orbit():
    center, up = np.array([0.3, -1.0, 2.0]), np.array([0.0, 1.0, 0.0])
    path = cameras.orbit_path(12, center, up, 3.5, math.radians(-15))
    radius, elevation = cameras.orbit_of(path, center, up)
    assert radius == pytest.approx(3.5) and elevation == pytest.approx(math.radians(-15))


def test_turntable_about_z_matches_the_blender_convention():
    """orbit_cameras (the turntables): frame 0 on +X at the cameras' radius, looking at 0, at
    their elevation clamped to 20-35 degrees (45 -> 35; a sphere of cameras, 0 -> 20)."""
    import torch

    eyes = torch.tensor([[0.0, 4.0, 4.0], [4.0, 0.0, 4.0]], dtype=torch.float64)
    c2w = torch.stack([torch.as_tensor(cameras.look_at(e)) for e in eyes])
    path = cameras.orbit_cameras(c2w, 4)
    e = math.radians(35)
    np.testing.assert_allclose(path[0, :3, 3].numpy(), [4 * math.sqrt(2) * math.cos(e), 0,
                                                         4 * math.sqrt(2) * math.sin(e)], atol=1e-9)
    np.testing.assert_allclose(path[0, :3, 2].numpy(), path[0, :3, 3].numpy() / (4 * math.sqrt(2)),
                               atol=1e-9)  # looking at the origin (down -Z)
    around = torch.as_tensor(np.stack([cameras.look_at(3.0 * np.array(d)) for d in
                                       [(1, 0, 0.02), (0, 1, -0.02), (-1, 0, 0.01), (0, -1, -0.01)]]))
    eye = cameras.orbit_cameras(around, 8)[:, :3, 3].numpy()
    np.testing.assert_allclose(np.degrees(np.arcsin(eye[:, 2] / np.linalg.norm(eye, axis=1))), 20.0,
                               atol=1e-6)


def test_photo_views_are_the_cameras_nearest_27_5_degrees_above_the_horizon():
    """The report's pictures: of cameras at elevations -59..80 degrees (shuffled), the ones
    nearest 27.5 degrees up, the nearest first; about another centre and up axis alike."""
    rng = np.random.default_rng()
    degrees = rng.permutation(np.arange(-59.0, 81.0, 7.0))
    azimuths = rng.uniform(0, 2 * np.pi, len(degrees))
    center, up = rng.normal(size=3), np.array([0.0, -1.0, 0.0])
    u, a, b = cameras.orbit_axes(up)
    el = np.radians(degrees)
    eyes = center + 3.0 * (np.cos(el)[:, None] * (np.cos(azimuths)[:, None] * a + np.sin(azimuths)[:, None] * b)
                           + np.sin(el)[:, None] * u)
    c2w = np.stack([cameras.look_at(e, center, up) for e in eyes])
    expected = sorted(range(len(degrees)), key=lambda i: abs(degrees[i] - 27.5))[:3]
    assert cameras.photo_views(c2w, 3, center, up) == expected
    assert list(degrees[expected]) == [25.0, 32.0, 18.0]
    assert cameras.photo_views(c2w, 0, center, up) == []


def write_camera_path(tmp_path, **changes):
    eye = np.array([1.0, -2.0, 0.5])
    m = cameras.look_at(eye, (0.0, 0.0, 0.0))
    meta = {"camera_type": "perspective", "render_height": 30, "render_width": 40, "fps": 24,
            "seconds": 0.125,
            "camera_path": [{"camera_to_world": m.flatten().tolist(), "fov": 50, "aspect": 4 / 3},
                            {"camera_to_world": np.eye(4).flatten().tolist(), "fov": 90.0}]}
    meta.update(changes)
    path = tmp_path / "camera_path.json"
    path.write_text(json.dumps(meta))
    return path, m


def test_nerfstudio_camera_path_is_read_as_its_viewer_writes_it(tmp_path):
    file, m = write_camera_path(tmp_path)
    path = cameras.read_camera_path(file)
    assert len(path) == 2 and (path.height, path.width) == (30, 40) and path.fps == 24
    np.testing.assert_array_equal(path.c2w[0], m)  # row-major 4x4, as given
    np.testing.assert_array_equal(path.c2w[1], np.eye(4))
    # three.js's focal length: half the height over tan(fov / 2), fov vertical in degrees
    f = 15 / math.tan(math.radians(25))
    np.testing.assert_allclose(path.intrinsics[0], [f, f, 20, 15])
    np.testing.assert_allclose(path.intrinsics[1], [15, 15, 20, 15])
    half = path.resized(20)
    assert (half.height, half.width) == (15, 20)
    np.testing.assert_allclose(half.intrinsics[0], [f / 2, f / 2, 10, 7.5])


@pytest.mark.parametrize("changes, message", [
    ({"camera_type": "fisheye"}, "camera_type 'fisheye' is not supported"),
    ({"render_height": 0}, "'render_height' must be a whole number of pixels from 1 to 16384"),
    ({"render_width": 12.5}, "'render_width' must be a whole number of pixels from 1 to 16384"),
    ({"camera_path": []}, "'camera_path' must be a non-empty list"),
    ({"camera_path": [{"fov": 50}]}, "camera_path[0]: missing key 'camera_to_world'"),
    ({"camera_path": [{"camera_to_world": [1] * 15, "fov": 50}]}, "must be 16 numbers"),
    ({"camera_path": [{"camera_to_world": np.eye(4).flatten().tolist()}]}, "'fov' must be a vertical"),
    ({"camera_path": [{"camera_to_world": np.zeros(16).tolist(), "fov": 50}]}, "last row 0 0 0 1"),
    ({"fps": -1}, "'fps' must be a positive number"),
])
def test_malformed_camera_paths_are_one_line_errors(tmp_path, changes, message):
    file, _ = write_camera_path(tmp_path, **changes)
    with pytest.raises(UserError, match=None) as info:
        cameras.read_camera_path(file)
    assert message in str(info.value) and "\n" not in str(info.value)


def test_camera_path_that_is_not_json_is_refused(tmp_path):
    (tmp_path / "p.json").write_text("{not json")
    with pytest.raises(UserError, match="malformed JSON"):
        cameras.read_camera_path(tmp_path / "p.json")
    with pytest.raises(UserError, match="does not exist"):
        cameras.read_camera_path(tmp_path / "none.json")


def frames(n, h=18, w=27):
    """Frames a codec can't confuse: frame k is grey level 40 + 20 k, with a white square."""
    out = []
    for k in range(n):
        f = np.full((h, w, 3), 40 + 20 * k, np.uint8)
        f[2:8, 2:8] = 255
        out.append(f)
    return out


def test_mp4_decodes_to_the_frames_written(tmp_path):
    path = images.write_video(tmp_path / "v.mp4", iter(frames(7)), fps=10)
    assert path == tmp_path / "v.mp4"
    reader = imageio_ffmpeg.read_frames(str(path))
    meta = reader.__next__()
    decoded = [np.frombuffer(b, np.uint8).reshape(meta["size"][1], meta["size"][0], 3) for b in reader]
    assert meta["codec"] == "h264" and meta["pix_fmt"].startswith("yuv420p") and meta["fps"] == 10
    assert meta["size"] == (28, 18)  # padded to an even width
    assert len(decoded) == 7
    levels = [int(np.median(d[10:, 10:26])) for d in decoded]
    assert all(abs(a - (40 + 20 * k)) <= 3 for k, a in enumerate(levels)), levels


def test_without_ffmpeg_an_mp4_becomes_a_gif(tmp_path, monkeypatch):
    monkeypatch.setattr(images, "mp4_available", lambda: False)
    assert images.video_path(tmp_path / "v.mp4") == tmp_path / "v.gif"
    path = images.write_video(tmp_path / "v.mp4", frames(3), fps=5)
    assert path == tmp_path / "v.gif" and not (tmp_path / "v.mp4").exists()
    gif = iio.imread(path, index=None)
    assert gif.shape[:3] == (3, 18, 27)
    gif = iio.imread(images.write_video(tmp_path / "w.gif", frames(2)), index=None)
    assert gif.shape[0] == 2


def test_log_rows_curves_and_an_older_header(tmp_path):
    for step in (25, 50, 75, 100):
        log.append_log(tmp_path, {"stage": 1 if step <= 50 else 2, "step": step, "seconds": step / 10,
                                  "loss": 0.1 / step, "psnr": 10 + step / 10,
                                  "val_psnr": 12 + step / 20 if step % 50 == 0 else ""})
    rows = log.read_log(tmp_path)
    assert [r["step"] for r in rows] == [25, 50, 75, 100]
    assert [r["val_psnr"] for r in rows] == [None, 14.5, None, 17.0]
    assert rows[0]["lr"] is None and rows[3]["loss"] == pytest.approx(0.001)
    path = log.write_curves(tmp_path)
    image = iio.imread(path)
    assert image.ndim == 3 and image.shape[2] == 3 and image.shape[0] > 200
    assert (image != 255).any(axis=2).mean() > 0.01  # something was drawn
    # both series' colours are in it
    for color in plots.COLORS[:2]:
        assert (np.abs(image.astype(int) - color).sum(axis=2) < 30).sum() > 20, color
    # a log begun with fewer columns keeps them
    old = tmp_path / "old"
    old.mkdir()
    (old / log.LOG).write_text("stage,step,loss\n1,25,0.5\n")
    log.append_log(old, {"stage": 1, "step": 50, "loss": 0.25, "val_psnr": 13})
    assert (old / log.LOG).read_text().splitlines() == ["stage,step,loss", "1,25,0.5", "1,50,0.25"]
    assert log.write_curves(tmp_path / "nothing") is None


def test_nice_ticks_are_round_and_span_the_range():
    assert plots.nice_ticks(0.0, 1.0, 5) == pytest.approx([0.0, 0.2, 0.4, 0.6, 0.8, 1.0])
    assert plots.nice_ticks(13, 87, 4) == pytest.approx([20, 40, 60, 80])
    ticks = plots.log_ticks(-3.2, -1.1)
    assert 10 ** ticks[0] == pytest.approx(0.001) and len(ticks) >= 3


def test_tensorboard_without_the_package_is_a_one_line_error(monkeypatch):
    import builtins

    real = builtins.__import__

    def no_tensorboard(name, *args, **kwargs):
        if name.startswith("torch.utils.tensorboard") or name == "tensorboard":
            raise ModuleNotFoundError("No module named 'tensorboard'")
        return real(name, *args, **kwargs)

    import importlib
    monkeypatch.setattr(importlib, "import_module",
                        lambda name, *a: no_tensorboard(name) if "tensorboard" in name else real(name))
    with pytest.raises(UserError, match="--tensorboard needs the tensorboard package"):
        log.check_tensorboard()


def test_camera_positions_are_the_translation_column_of_numpy_and_torch_cameras():
    from picawarp.data.cameras import camera_positions

    rng = np.random.default_rng()
    c2w = np.tile(np.eye(4), (5, 1, 1))
    c2w[:, :3, :3] = np.linalg.qr(rng.normal(size=(5, 3, 3)))[0]
    c2w[:, :3, 3] = rng.normal(size=(5, 3))
    for given in (c2w, torch.from_numpy(c2w).float().requires_grad_(True)):
        got = camera_positions(given)
        assert got.dtype == np.float64 and got.shape == (5, 3)
        np.testing.assert_allclose(got, c2w[:, :3, 3], rtol=1e-6, atol=1e-6)
    # the camera's origin mapped to the world: c2w @ (0, 0, 0, 1)
    np.testing.assert_allclose(camera_positions(c2w), (c2w @ np.array([0, 0, 0, 1.0]))[:, :3])
