"""NeRF-synthetic loading and writing (picawarp.data), on small datasets written here."""

import json
import math
import struct
import zlib

import imageio.v3 as iio
import numpy as np
import pytest
import torch
from reference import look_at

from picawarp.checks import UserError
from picawarp.data import nerf_synthetic

H, W, N = 6, 8, 3
ANGLE = 0.7


def _random_split(seed=0, n=N, h=H, w=W):
    """(rgba uint8 with fully opaque, fully clear and partial pixels, c2w (n, 4, 4))."""
    g = np.random.default_rng(seed)
    rgba = g.integers(0, 256, size=(n, h, w, 4), dtype=np.uint8)
    rgba[:, 0, :, 3] = 255
    rgba[:, 1, :, 3] = 0
    c2w = np.stack([look_at(g.normal(size=3) * 3 + 0.1).numpy() for _ in range(n)])
    return rgba, c2w


def _write(root, split="train", seed=0, **kw):
    rgba, c2w = _random_split(seed, **kw)
    nerf_synthetic.write_split(root, split, rgba, c2w, ANGLE)
    return rgba, c2w


def _edit_json(path, edit):
    meta = json.loads(path.read_text())
    edit(meta)
    path.write_text(json.dumps(meta))


def _composite(rgba, bg):
    x = rgba.astype(np.float64) / 255.0
    return x[..., :3] * x[..., 3:] + (1.0 - x[..., 3:]) * np.asarray(bg)


@pytest.mark.parametrize("bg", [(1.0, 1.0, 1.0), (0.0, 0.0, 0.0), (0.2, 0.5, 0.9)])
def test_rgba_composited_on_background_and_cameras_read_back(tmp_path, bg):
    rgba, c2w = _write(tmp_path)
    s = nerf_synthetic.load_split(tmp_path, "train", background=bg)
    assert (s.H, s.W, len(s)) == (H, W, N)
    assert s.images.dtype == s.alpha.dtype == s.c2w.dtype == s.intrinsics.dtype == torch.float32
    np.testing.assert_allclose(s.images.numpy(), _composite(rgba, bg), atol=1e-6)
    np.testing.assert_allclose(s.alpha.numpy(), rgba[..., 3] / 255.0, atol=1e-7)
    np.testing.assert_allclose(s.c2w.numpy(), c2w, atol=1e-6)
    f = 0.5 * W / math.tan(0.5 * ANGLE)
    np.testing.assert_allclose(s.intrinsics.numpy(), [[f, f, W / 2, H / 2]] * N, rtol=1e-6)
    # opaque rows keep their colour, clear rows are the background exactly
    np.testing.assert_allclose(s.images[:, 0].numpy(), rgba[:, 0, :, :3] / 255.0, atol=1e-6)
    np.testing.assert_allclose(s.images[:, 1].numpy(), np.broadcast_to(bg, (N, W, 3)), atol=1e-7)
    assert s.file_names == [str(tmp_path / f"./train/r_{i}.png") for i in range(N)]
    torch.testing.assert_close(s.box, torch.tensor(nerf_synthetic.DEFAULT_BOX))
    assert s.normalization is None


def test_written_json_is_nerf_synthetic(tmp_path):
    _write(tmp_path, "test")
    meta = json.loads((tmp_path / "transforms_test.json").read_text())
    assert meta["camera_angle_x"] == ANGLE
    assert [f["file_path"] for f in meta["frames"]] == [f"./test/r_{i}" for i in range(N)]
    assert np.asarray(meta["frames"][0]["transform_matrix"]).shape == (4, 4)
    img = iio.imread(tmp_path / "test" / "r_0.png")
    assert img.shape == (H, W, 4) and img.dtype == np.uint8


def test_file_paths_with_extension_and_rgb_images(tmp_path):
    rgba, _ = _write(tmp_path)
    for i in range(N):  # replace the PNGs by RGB JPEG-free PNGs named with their extension
        iio.imwrite(tmp_path / "train" / f"rgb_{i}.png", rgba[i, ..., :3])
    _edit_json(tmp_path / "transforms_train.json",
               lambda m: [f.update(file_path=f"./train/rgb_{i}.png") for i, f in enumerate(m["frames"])])
    s = nerf_synthetic.load_split(tmp_path, "train")
    np.testing.assert_allclose(s.images.numpy(), rgba[..., :3] / 255.0, atol=1e-6)
    assert torch.all(s.alpha == 1)


def test_downscale_averages_premultiplied_colour_and_alpha(tmp_path):
    rgba, _ = _write(tmp_path, h=7, w=9)  # 7x9 -> 3x4, the last row and column cropped
    bg = (1.0, 0.0, 0.5)
    s = nerf_synthetic.load_split(tmp_path, "train", background=bg, downscale=2)
    x = rgba[:, :6, :8].astype(np.float64) / 255.0
    a = x[..., 3].reshape(N, 3, 2, 4, 2).mean((2, 4))
    premult = (x[..., :3] * x[..., 3:]).reshape(N, 3, 2, 4, 2, 3).mean((2, 4))
    np.testing.assert_allclose(s.alpha.numpy(), a, atol=1e-6)
    np.testing.assert_allclose(s.images.numpy(), premult + (1 - a[..., None]) * np.asarray(bg), atol=1e-6)
    assert (s.H, s.W) == (3, 4)
    f = 0.5 * 9 / math.tan(0.5 * ANGLE)
    np.testing.assert_allclose(s.intrinsics[0].numpy(), np.array([f, f, 4.5, 3.5]) / 2, rtol=1e-6)


def test_instant_ngp_intrinsics_per_file_and_per_frame(tmp_path):
    _write(tmp_path)

    def to_ngp(meta):
        del meta["camera_angle_x"]
        # intrinsics given for a 2x larger image: scaled to the real size
        meta.update(fl_x=30.0, fl_y=32.0, cx=7.0, cy=5.0, w=2 * W, h=2 * H)
        meta["frames"][1].update(fl_x=50.0, cx=9.0)  # a frame's own keys win

    _edit_json(tmp_path / "transforms_train.json", to_ngp)
    s = nerf_synthetic.load_split(tmp_path, "train")
    np.testing.assert_allclose(s.intrinsics.numpy(), [[15, 16, 3.5, 2.5], [25, 16, 4.5, 2.5], [15, 16, 3.5, 2.5]])


def test_16_bit_rgba_png(tmp_path):
    _write(tmp_path, n=1)
    g = np.random.default_rng(3)
    img = g.integers(0, 65536, size=(H, W, 4), dtype=np.uint16)
    _write_png16(tmp_path / "train" / "r_0.png", img)
    s = nerf_synthetic.load_split(tmp_path, "train", background=(0, 0, 0))
    x = img.astype(np.float64) / 65535.0
    # Pillow reads 16-bit colour at 8-bit precision: within 1/255 (premultiplied, so 2/255)
    np.testing.assert_allclose(s.alpha[0].numpy(), x[..., 3], atol=1 / 255)
    np.testing.assert_allclose(s.images[0].numpy(), x[..., :3] * x[..., 3:], atol=2 / 255)


def _write_png16(path, img):
    """A 16-bit RGBA PNG (imageio/Pillow cannot write one)."""
    h, w, _ = img.shape
    raw = b"".join(b"\x00" + img[y].astype(">u2").tobytes() for y in range(h))

    def chunk(kind, body):
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 16, 6, 0, 0, 0))
                     + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


def test_missing_val_falls_back_to_test(tmp_path):
    _, c2w = _write(tmp_path, "test", seed=4)
    s = nerf_synthetic.load_split(tmp_path, "val")
    assert s.transforms_path.name == "transforms_test.json" and s.split == "val"
    np.testing.assert_allclose(s.c2w.numpy(), c2w, atol=1e-6)
    with pytest.raises(UserError, match="transforms_train.json"):
        nerf_synthetic.load_split(tmp_path, "train")


def test_picawarp_keys_are_read(tmp_path):
    rgba, c2w = _random_split()
    box = [[-1.0, -0.5, -0.25], [1.0, 0.5, 0.25]]
    norm = {"scale": 2.0, "offset": [1.0, 2.0, 3.0]}
    nerf_synthetic.write_split(tmp_path, "train", rgba, c2w, ANGLE,
                     extra={nerf_synthetic.BOX_KEY: box, nerf_synthetic.NORMALIZATION_KEY: norm})
    s = nerf_synthetic.load_split(tmp_path, "train")
    torch.testing.assert_close(s.box, torch.tensor(box))
    assert s.normalization == norm


# ---- bad input: one-line UserError naming the file ------------------------------------------

def _frames(m):
    return m["frames"]


BAD_JSON = {
    "malformed JSON": (lambda p: p.write_text('{"frames": [,]}'), "malformed JSON"),
    "not an object": (lambda p: p.write_text("[1, 2]"), "JSON object"),
    "no frames": (lambda p: _edit_json(p, lambda m: m.pop("frames")), "'frames'"),
    "empty frames": (lambda p: _edit_json(p, lambda m: m.update(frames=[])), "empty"),
    "no transform_matrix": (lambda p: _edit_json(p, lambda m: _frames(m)[1].pop("transform_matrix")),
                            "frames\\[1\\]: missing key 'transform_matrix'"),
    "no file_path": (lambda p: _edit_json(p, lambda m: _frames(m)[2].pop("file_path")), "'file_path'"),
    "no camera_angle_x": (lambda p: _edit_json(p, lambda m: m.pop("camera_angle_x")), "'camera_angle_x'"),
    "bad angle": (lambda p: _edit_json(p, lambda m: m.update(camera_angle_x="wide")), "finite number"),
    "3x3 matrix": (lambda p: _edit_json(p, lambda m: _frames(m)[0].update(transform_matrix=np.eye(3).tolist())),
                   "shape \\(3, 3\\), expected 4x4"),
    "ragged matrix": (lambda p: _edit_json(p, lambda m: _frames(m)[0].update(transform_matrix=[[1, 2], [3]])),
                      "not a matrix"),
    "bad last row": (lambda p: _edit_json(p, lambda m: _frames(m)[0]["transform_matrix"][3].__setitem__(0, 2.0)),
                     "last row"),
    "zero rotation": (lambda p: _edit_json(p, lambda m: _frames(m)[0].update(
        transform_matrix=[[0, 0, 0, 1], [0, 0, 0, 2], [0, 0, 0, 3], [0, 0, 0, 1]])), "rotation is singular"),
    "flat rotation": (lambda p: _edit_json(p, lambda m: _frames(m)[0].update(
        transform_matrix=[[1, 0, 1, 0], [0, 1, 0, 0], [0, 0, 0, 4], [0, 0, 0, 1]])), "rotation is singular"),
    "float32 overflow": (lambda p: _edit_json(p, lambda m: _frames(m)[0]["transform_matrix"][0].__setitem__(3, 1e39)),
                         "float32"),
    "zero width": (lambda p: _edit_json(p, lambda m: m.update(w=0)), "'w' = 0 must be positive"),
    "negative focal": (lambda p: _edit_json(p, lambda m: _frames(m)[0].update(fl_x=-100.0)), "'fl_x' = -100 must be positive"),
    "missing image": (lambda p: _edit_json(p, lambda m: _frames(m)[1].update(file_path="./train/nope")),
                      "image .*nope not found"),
    "bad box": (lambda p: _edit_json(p, lambda m: m.update(picawarp_box=[[0, 0, 0], [0, 1, 1]])), "picawarp_box"),
}


@pytest.mark.parametrize("case", list(BAD_JSON))
def test_bad_transforms_raise_one_line_user_error(tmp_path, case):
    _write(tmp_path)
    path = tmp_path / "transforms_train.json"
    spoil, message = BAD_JSON[case]
    spoil(path)
    with pytest.raises(UserError, match=message) as e:
        nerf_synthetic.load_split(tmp_path, "train")
    assert "\n" not in str(e.value)
    assert str(path) in str(e.value) or "nope" in str(e.value)


def test_bad_images_and_folders_raise_user_error(tmp_path):
    with pytest.raises(UserError, match="does not exist"):
        nerf_synthetic.load_split(tmp_path / "nowhere", "train")
    with pytest.raises(UserError, match="transforms_train.json: transforms file not found"):
        nerf_synthetic.load_split(tmp_path, "train")
    _write(tmp_path)
    iio.imwrite(tmp_path / "train" / "r_2.png", np.zeros((H + 1, W, 4), np.uint8))
    with pytest.raises(UserError, match=f"r_2.png: image is {W}x{H + 1}, but .*r_0.png is {W}x{H}"):
        nerf_synthetic.load_split(tmp_path, "train")
    (tmp_path / "train" / "r_1.png").write_bytes(b"not a png")
    with pytest.raises(UserError, match="r_1.png: cannot read image"):
        nerf_synthetic.load_split(tmp_path, "train")
    with pytest.raises(UserError, match="downscale"):
        nerf_synthetic.load_split(tmp_path, "train", downscale=0)
