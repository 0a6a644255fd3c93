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
    _png16(tmp_path / "train" / "r_0.png", img)
    s = nerf_synthetic.load_split(tmp_path, "train", background=(0, 0, 0))
    x = img.astype(np.float64) / 65535.0
    # Pillow reads 16-bit colour at 8-bit precision: within 1/255 (premultiplied, so 2/255)
    np.testing.assert_allclose(s.alpha[0].numpy(), x[..., 3], atol=1 / 255)
    np.testing.assert_allclose(s.images[0].numpy(), x[..., :3] * x[..., 3:], atol=2 / 255)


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


# ---- image kinds: every file Pillow reads comes out as RGB (and alpha where it has one) ------

def _png(path, array, bits=8):
    """A PNG of ``array`` (H, W, C) with C = 1 grey, 2 grey + alpha, 3 RGB, 4 RGBA, 8- or 16-bit
    (written by hand: Pillow cannot write 16-bit colour)."""
    h, w, c = array.shape
    raw = b"".join(b"\x00" + array[y].astype(">u2" if bits == 16 else "u1").tobytes() for y in range(h))

    def chunk(kind, body):
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    colour_type = {1: 0, 2: 4, 3: 2, 4: 6}[c]
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, bits, colour_type, 0, 0, 0))
                     + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


def _palette(rgba, transparent=False):
    """A palette image of 16 colours: 15 of the picture's, and where ``transparent``, the 16th
    for its pixels of alpha below 1/2, made transparent by the PNG's tRNS chunk."""
    from PIL import Image

    image = Image.fromarray(rgba[..., :3]).quantize(15)
    indices = np.asarray(image).copy()
    if transparent:
        indices[rgba[..., 3] < 128] = 15
    out = Image.fromarray(indices, "P")
    out.putpalette(image.getpalette()[:45] + [0, 0, 0])
    return out


def _cmyk(rgba):
    from PIL import Image

    return Image.fromarray(rgba[..., :3]).convert("CMYK")


def _save(path, image, **options):
    from PIL import Image

    if isinstance(image, np.ndarray):
        image = Image.fromarray(image, "LA" if image.ndim == 3 and image.shape[2] == 2 else None)
    image.save(path, **options)
    return path


def _sixteen_bits(rgba):
    """16-bit values whose high byte is the picture's, the low byte something else."""
    return rgba.astype(np.uint16) * 256 + rgba[..., ::-1].astype(np.uint16)


def _png16(path, array):
    _png(path, array, bits=16)
    return path


# kind: (write(path without its extension, (H, W, 4) uint8 RGBA) -> the file written, whether
# the file has alpha): each kind made of the same picture
IMAGE_KINDS = {
    "RGB PNG": (lambda p, rgba: _save(p.with_suffix(".png"), rgba[..., :3]), False),
    "RGB JPEG": (lambda p, rgba: _save(p.with_suffix(".jpg"), rgba[..., :3], quality=95), False),
    "grey": (lambda p, rgba: _save(p.with_suffix(".png"), rgba[..., 1]), False),
    "grey 16-bit": (lambda p, rgba: _save(p.with_suffix(".png"), _sixteen_bits(rgba)[..., 1]), False),
    "RGB 16-bit": (lambda p, rgba: _png16(p.with_suffix(".png"), _sixteen_bits(rgba)[..., :3]), False),
    "palette": (lambda p, rgba: _save(p.with_suffix(".png"), _palette(rgba)), False),
    "palette with tRNS": (lambda p, rgba: _save(p.with_suffix(".png"), _palette(rgba, True),
                                                transparency=15), True),
    "CMYK JPEG": (lambda p, rgba: _save(p.with_suffix(".jpg"), _cmyk(rgba), quality=95), False),
    "grey + alpha": (lambda p, rgba: _save(p.with_suffix(".png"), rgba[..., [1, 3]]), True),
}


def _pillow_reading(path):
    """What Pillow itself makes of a file: (RGB in [0, 1], alpha in [0, 1] or None). 16-bit grey
    is its values over 65535 (Pillow's convert clips them to 8 bits instead of scaling)."""
    from PIL import Image

    with Image.open(path) as image:
        if image.mode == "I;16":
            grey = np.asarray(image, np.float64) / 65535.0
            return np.repeat(grey[..., None], 3, axis=2), None
        has_alpha = image.mode in ("RGBA", "LA", "PA") or "transparency" in image.info
        x = np.asarray(image.convert("RGBA" if has_alpha else "RGB"), np.float64) / 255.0
    return x[..., :3], (x[..., 3] if has_alpha else None)


@pytest.mark.parametrize("kind", list(IMAGE_KINDS))
def test_every_image_kind_reads_as_rgb_and_alpha_where_the_file_has_it(tmp_path, kind):
    from picawarp.data import image_files

    write, has_alpha = IMAGE_KINDS[kind]
    rgba, _ = _random_split(n=1, h=12, w=16)
    path = write(tmp_path / "image", rgba[0])
    rgb, alpha = image_files.read_image(path)
    expected_rgb, expected_alpha = _pillow_reading(path)
    assert rgb.dtype == np.float32 and rgb.shape == (12, 16, 3) and 0 <= rgb.min() and rgb.max() <= 1
    np.testing.assert_allclose(rgb, expected_rgb, atol=1e-6)
    assert (alpha is not None) == has_alpha
    if has_alpha:
        np.testing.assert_allclose(alpha, expected_alpha, atol=1e-6)
        assert alpha.min() < 0.5 < alpha.max()  # the file's transparency, not all ones
    # and against the picture the file was made from (lossless kinds)
    source = rgba[0].astype(np.float64) / 255.0
    if kind in ("RGB PNG", "RGB 16-bit"):  # Pillow reads 16-bit colour at 8 bits: the high byte
        np.testing.assert_allclose(rgb, source[..., :3], atol=1e-6)
    elif kind == "grey 16-bit":  # all 16 bits kept
        grey = _sixteen_bits(rgba[0])[..., 1:2] / 65535.0
        np.testing.assert_allclose(rgb, np.repeat(grey, 3, axis=2), atol=1e-6)
    elif kind in ("grey", "grey + alpha"):
        np.testing.assert_allclose(rgb, np.repeat(source[..., 1:2], 3, axis=2), atol=1e-6)


# a tiny field trained 20 steps, the loss logged every 5 (at each checkpoint)
TRAIN_A_FEW_STEPS = {"iters": 20, "ckpt_every": 5, "lr": 1e-2, "rays": 128, "samples": 8, "warmup": 1,
                     "field": "mlp", "width": 16, "depth": 2, "pos_freqs": 2, "dir_freqs": 1,
                     "sampler": "stratified", "stage2": "off", "test_views": 1, "turntable_frames": 0,
                     "val_every": 1000, "report": False}


def train_a_few_steps(data, out, **settings):
    """picawarp.train on ``data`` for a few steps of a tiny field; checks what a run on any data
    must give (finite losses falling from the first logged to the last, finite test PSNRs, a
    render in [0, 1]) and returns the run."""
    import picawarp

    run = picawarp.train({**TRAIN_A_FEW_STEPS, **settings}, out=out, data=str(data))
    rows = (out / "log.csv").read_text().splitlines()
    losses = [float(row.split(",")[rows[0].split(",").index("loss")]) for row in rows[1:]]
    assert len(losses) >= 2 and all(map(math.isfinite, losses)) and losses[-1] < losses[0], losses
    assert run.metrics["iterations"] == TRAIN_A_FEW_STEPS["iters"]
    assert all(map(math.isfinite, run.metrics["test_psnr_per_view"])), run.metrics
    image = run.render(0)
    assert np.all(np.isfinite(image)) and image.min() >= 0 and image.max() <= 1
    return run


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """A tiny NeRF-synthetic rendering of the built-in scene (RGBA PNGs, 16 x 16)."""
    from picawarp.data import scenes

    root = tmp_path_factory.mktemp("rendered") / "data"
    scenes.builtin_dataset(root, res=16, n_train=6, n_val=1, n_test=1, progress=False)
    return root


def _as_kind(rendered, folder, kind, background=(255, 255, 255)):
    """``rendered`` with each image made into an image of ``kind`` (composited on
    ``background`` first, where the kind has no alpha), in ``folder``."""
    import shutil

    write, has_alpha = IMAGE_KINDS[kind]
    shutil.copytree(rendered, folder)
    for path in folder.glob("transforms_*.json"):
        meta = json.loads(path.read_text())
        for frame in meta["frames"]:
            png = folder / (frame["file_path"] + ".png")
            rgba = iio.imread(png)
            if not has_alpha:
                a = rgba[..., 3:] / 255.0
                rgba = np.round(rgba * a + (1 - a) * np.array([*background, 255])).astype(np.uint8)
            png.unlink()
            frame["file_path"] = str(write(png.with_suffix(""), rgba).relative_to(folder))
        path.write_text(json.dumps(meta))
    return folder


@pytest.mark.slow
@pytest.mark.parametrize("kind", list(IMAGE_KINDS))
def test_a_dataset_of_each_image_kind_trains(rendered, tmp_path, kind):
    data = _as_kind(rendered, tmp_path / "data", kind)
    split = nerf_synthetic.load_split(data, "train")
    first = tmp_path / "data" / json.loads((data / "transforms_train.json").read_text())["frames"][0]["file_path"]
    expected_rgb, expected_alpha = _pillow_reading(first)
    a = np.ones(expected_rgb.shape[:2]) if expected_alpha is None else expected_alpha
    np.testing.assert_allclose(split.images[0].numpy(), expected_rgb * a[..., None] + 1 - a[..., None], atol=1e-6)
    np.testing.assert_allclose(split.alpha[0].numpy(), a, atol=1e-6)
    train_a_few_steps(data, tmp_path / "run")
