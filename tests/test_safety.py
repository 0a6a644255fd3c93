"""Checkpoints are data only: a crafted checkpoint whose pickle would run code is refused with a
one-line error by every command that reads one, and its code never runs."""

import json
import os
import pickle

import pytest
import torch
from commands import error_lines, run_command

pytestmark = pytest.mark.slow  # trains fields or runs the commands


class _RunsCode:
    """Unpickling this calls os.system (what a malicious checkpoint would do)."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.fixture
def malicious_run(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    marker = tmp_path / "code_ran"
    state = {"config": {}, "step": 1, "field": {}, "payload": _RunsCode(marker)}
    torch.save(state, run / "checkpoint.pt")
    torch.save(state, run / "stage1.pt")  # report reads the stage-1 checkpoint first
    with open(run / "checkpoint.pt", "rb") as f:  # the file really carries the call
        assert b"system" in f.read()
    return run, marker


@pytest.mark.parametrize("command", [
    ["picawarp.train", "--resume", "--out", "{run}"],
    ["picawarp.train", "--init", "{run}/checkpoint.pt", "--stage2-iters", "5", "--out", "{tmp}/s2"],
    ["picawarp.extract", "{run}"],
    ["picawarp.report", "{run}"],
])
def test_a_checkpoint_that_would_run_code_is_refused(malicious_run, command, tmp_path, capsys):
    run, marker = malicious_run
    r = run_command(capsys, *[a.format(run=run, tmp=tmp_path) for a in command])
    assert not marker.exists(), "the checkpoint's code ran"
    assert r.returncode == 2, r.stderr
    lines = error_lines(r)
    assert len(lines) == 1 and "refused" in lines[0], r.stderr


def test_the_same_pickle_does_run_code_without_the_safe_loader(malicious_run):
    """The fixture is a real attack: an unsafe load runs its code (so the test above can fail)."""
    run, marker = malicious_run
    with open(run / "checkpoint.pt", "rb"):
        torch.load(run / "checkpoint.pt", weights_only=False)
    assert marker.exists()
    with pytest.raises(pickle.UnpicklingError):
        torch.load(run / "checkpoint.pt", weights_only=True)


# ---- outputs ---------------------------------------------------------------------------------

@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_outputs_are_written_with_the_users_umask(tmp_path, umask, mode):
    """Atomic writes go through a temporary file (mkstemp makes it 0600); the result gets the
    mode a plain open() would give it."""
    from picawarp.files import atomic_path

    old = os.umask(umask)
    try:
        with atomic_path(tmp_path / "out.json") as tmp:
            tmp.write_text("{}")
    finally:
        os.umask(old)
    assert (tmp_path / "out.json").stat().st_mode & 0o777 == mode


def test_overwrite_renders_the_new_mesh_not_the_previous_runs(tmp_path):
    """train --mesh A --out R, then --mesh B --out R --overwrite trains on B's renders."""
    import trimesh

    from picawarp.cli import train

    a, b = tmp_path / "a.ply", tmp_path / "b.ply"
    trimesh.creation.box(extents=(1.0, 0.6, 0.4)).export(a)
    trimesh.creation.icosphere(subdivisions=2).export(b)
    out = tmp_path / "run"
    tiny = ["--out", str(out), "--iters", "2", "--res", "8", "--field", "mlp", "--width", "16", "--depth", "2",
            "--device", "cpu", "--turntable-frames", "0", "--test-views", "1", "--stage2", "off"]
    train.main(["--mesh", str(a), *tiny])
    first = trimesh.load(out / "dataset" / "scene_mesh.ply")
    train.main(["--mesh", str(b), "--overwrite", *tiny])
    second = trimesh.load(out / "dataset" / "scene_mesh.ply")
    assert len(first.vertices) == 8 and len(second.vertices) == 162  # the box, then the sphere
    source = json.loads((out / "dataset" / "source.json").read_text())
    assert source["mesh"] == str(b.resolve())


def test_overwrite_leaves_nothing_of_the_old_run_but_the_users_own_files(tmp_path, capsys):
    """What a two-stage run wrote (stage1.pt, test/, compare_*, report/, stylized/, a kill -9's
    temporary file) is gone after --overwrite with --stage2 off, so no command can take the old
    stage-1 field for the new one; a file of the user's own in the folder stays; an --init
    checkpoint inside what would be removed is refused before anything is."""
    from picawarp.cli import train

    out = tmp_path / "run"
    tiny = ["--out", str(out), "--iters", "2", "--res", "8", "--field", "mlp", "--width", "16",
            "--depth", "2", "--device", "cpu", "--turntable-frames", "0", "--test-views", "1"]
    train.main([*tiny, "--stage2", "off"])
    old = {"stage1.pt": (out / "checkpoint.pt").read_bytes(), "compare_2.png": b"old", ".curves.png.x1.png.tmp": b"",
           "report/views_0.png": b"old", "stylized/checkpoint.pt": b"old", "notes.txt": b"mine"}
    for name, data in old.items():
        (out / name).parent.mkdir(parents=True, exist_ok=True)
        (out / name).write_bytes(data)
    (out / "test" / "r_9.png").write_bytes(b"old")
    with pytest.raises(SystemExit) as e:
        train.main([*tiny, "--overwrite", "--init", str(out / "stage1.pt")])
    assert e.value.code == 2 and "--init" in capsys.readouterr().err
    assert (out / "stage1.pt").read_bytes() == old["stage1.pt"]  # refused before anything went
    train.main([*tiny, "--stage2", "off", "--overwrite"])
    left = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())
    assert "notes.txt" in left and (out / "notes.txt").read_bytes() == b"mine"
    for name in (*old, "test/r_9.png"):
        if name != "notes.txt":
            assert name not in left, name
    assert (out / "checkpoint.pt").is_file() and (out / "test" / "r_0.png").is_file()


def test_a_failed_start_leaves_no_empty_run_folder(tmp_path):
    """A run whose data can't be read fails with one line, and its new folder is gone."""
    from picawarp.cli import train

    out = tmp_path / "run"
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "transforms_train.json").write_text("{}")
    with pytest.raises(SystemExit) as e:
        train.main(["--data", str(tmp_path / "data"), "--out", str(out), "--device", "cpu"])
    assert e.value.code == 2 and not out.exists()


def test_a_run_that_diverges_before_any_checkpoint_says_so(tmp_path, monkeypatch, capsys):
    from picawarp.cli import train
    from picawarp.data import scenes
    from picawarp.train.trainer import Trainer

    data = tmp_path / "data"
    scenes.builtin_dataset(data, res=8, n_train=3, n_val=1, n_test=1, progress=False)
    monkeypatch.setattr(Trainer, "train_step", lambda self: torch.tensor(float("nan")))
    with pytest.raises(SystemExit) as exit_info:
        train.main(["--data", str(data), "--out", str(tmp_path / "run"), "--iters", "5",
                    "--device", "cpu", "--field", "mlp", "--width", "16", "--stage2", "off"])
    assert exit_info.value.code == 1
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "non-finite" in err and "no checkpoint was written before it" in err
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    """A real (tiny) run folder: 8 px, 2 steps, stage 1 alone."""
    from picawarp.cli import train
    from picawarp.data import scenes

    root = tmp_path_factory.mktemp("ckpt")
    scenes.builtin_dataset(root / "data", res=8, n_train=3, n_val=1, n_test=1, progress=False)
    train.main(["--data", str(root / "data"), "--out", str(root / "run"), "--iters", "2",
                "--field", "mlp", "--width", "16", "--depth", "2", "--device", "cpu", "--turntable-frames", "0",
                "--test-views", "1", "--stage2", "off"])
    return root / "run"


@pytest.fixture(scope="module")
def good_checkpoint(small_run):
    """A real (tiny) run's checkpoint to spoil."""
    return torch.load(small_run / "checkpoint.pt", weights_only=True)


MALFORMED = {
    "no config": lambda s: s.pop("config"),
    "width mismatch": lambda s: s["field_config"].update(width=32),
    "unknown field setting": lambda s: s["field_config"].update(wings=2),
    "no step": lambda s: s.pop("step"),
}


@pytest.mark.parametrize("case", list(MALFORMED))
@pytest.mark.parametrize("command", [["picawarp.extract", "{run}"], ["picawarp.train", "--resume", "--out", "{run}"]])
def test_malformed_checkpoints_are_one_line_errors(good_checkpoint, case, command, tmp_path, capsys):
    import copy

    state = copy.deepcopy(good_checkpoint)
    MALFORMED[case](state)
    run = tmp_path / "run"
    run.mkdir()
    torch.save(state, run / "checkpoint.pt")
    r = run_command(capsys, *[a.format(run=run) for a in command])
    lines = error_lines(r)
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert "checkpoint" in lines[0]


def _transforms(root, file_path):
    frame = {"file_path": file_path,
             "transform_matrix": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 4], [0, 0, 0, 1]]}
    for split in ("train", "test"):
        (root / f"transforms_{split}.json").write_text(json.dumps({"camera_angle_x": 0.7, "frames": [frame]}))


def png_bomb(path, width: int, height: int, level: int = 6) -> None:
    """A grey 8-bit PNG of zeros, written a few rows at a time: a small file (140 KB for 12000 x
    12000 at zlib level 6, 0.6 MB at the faster level 1) of a huge image."""
    import struct
    import zlib

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    z = zlib.compressobj(level)
    rows = bytes(width + 1) * 100  # each row: filter byte 0, then the pixels
    idat = b"".join(z.compress(rows) for _ in range(height // 100)) + z.compress(
        bytes(width + 1) * (height % 100)) + z.flush()
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0))
                     + chunk(b"IDAT", idat) + chunk(b"IEND", b""))


def _views_of(root, image, n):
    """A dataset of n frames that all show ``image`` (a PNG in ``root``)."""
    frames = [{"file_path": image, "transform_matrix": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 4], [0, 0, 0, 1]]}] * n
    for split in ("train", "test"):
        (root / f"transforms_{split}.json").write_text(json.dumps({"camera_angle_x": 0.7, "frames": frames}))


def test_a_small_png_of_a_huge_image_is_refused_before_decoding(tmp_path, monkeypatch):
    from PIL import Image

    from picawarp.checks import UserError
    from picawarp.data import nerf_synthetic

    png_bomb(tmp_path / "bomb.png", 12000, 12000)
    assert (tmp_path / "bomb.png").stat().st_size < 200_000
    with pytest.warns(Image.DecompressionBombWarning):  # Pillow itself only warns at this size
        assert Image.open(tmp_path / "bomb.png").size == (12000, 12000)
    _views_of(tmp_path, "bomb.png", 1)
    decoded = []
    load = Image.Image.load
    monkeypatch.setattr(Image.Image, "load", lambda self: decoded.append(self) or load(self))
    with pytest.raises(UserError) as e:
        nerf_synthetic.load_split(tmp_path, "train")
    assert "image is 12000x12000 (144,000,000 pixels), more than the 89,478,485" in str(e.value)
    assert "refused before decoding" in str(e.value) and decoded == []


HOSTILE = {  # name: (set-up(tmp) -> argv, words the one-line error must hold)
    "file_path outside the dataset": (
        lambda t: (_transforms(t, "../outside"), ["picawarp.train", "--data", str(t), "--out", str(t / "r")])[1],
        "leaves the dataset folder"),
    "absolute file_path": (
        lambda t: (_transforms(t, "/etc/passwd"), ["picawarp.train", "--data", str(t), "--out", str(t / "r")])[1],
        "leaves the dataset folder"),
    "deeply nested config": (
        lambda t: ((t / "c.json").write_text("[" * 100000), ["picawarp.train", "--config", str(t / "c.json"),
                                                             "--out", str(t / "r")])[1],
        "nested too deeply"),
    "garbage obj": (
        lambda t: ((t / "g.obj").write_bytes(os.urandom(300)), ["picawarp.cubify_mesh", str(t / "g.obj"),
                                                                str(t / "o.obj")])[1],
        "cannot read mesh"),
    "NaN vertex": (
        lambda t: ((t / "n.obj").write_text("v 0 0 0\nv 1 0 0\nv nan 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n"),
                   ["picawarp.make_dataset", str(t / "n.obj"), str(t / "d"), "--res", "8"])[1],
        "non-finite vertex"),
    "mesh beyond float32": (
        lambda t: ((t / "h.obj").write_text("v 0 0 0\nv 1e300 0 0\nv 0 1e300 0\nv 0 0 1e300\nf 1 2 3\n"
                                            "f 1 2 4\nf 1 3 4\nf 2 3 4\n"),
                   ["picawarp.make_dataset", str(t / "h.obj"), str(t / "d"), "--res", "8"])[1],
        "beyond +-1e+36"),
    "cubify lambda past any use": (
        lambda t: ((t / "s.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"),
                   ["picawarp.cubify_mesh", str(t / "s.obj"), str(t / "o.obj"), "--lambda", "1e30"])[1],
        "the cubeness strength must be a number from 0 to 1000"),
    "only zero-area faces": (
        lambda t: ((t / "z.obj").write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nv 3 0 0\nf 1 2 3\nf 2 3 4\n"),
                   ["picawarp.make_dataset", str(t / "z.obj"), str(t / "d"), "--res", "8"])[1],
        "no area"),
    "huge make_dataset": (lambda t: ["picawarp.make_dataset", "builtin", str(t / "d"), "--res", "100000"],
                          "lower --res"),
    "PNG bomb": (
        lambda t: (png_bomb(t / "b.png", 12000, 12000), _views_of(t, "b.png", 3),
                   ["picawarp.train", "--data", str(t), "--out", str(t / "r")])[-1],
        "image is 12000x12000 (144,000,000 pixels), more than the 89,478,485"),
    "PNG bomb past Pillow's own limit": (
        lambda t: (png_bomb(t / "b.png", 20000, 20000, level=1), _views_of(t, "b.png", 3),
                   ["picawarp.train", "--data", str(t), "--out", str(t / "r")])[-1],
        "image of 400,000,000 pixels, more than the 89,478,485"),
    "views too many for memory": (  # 8000 x 8000 (under the pixel limit) 400 times: 400 GB
        lambda t: (png_bomb(t / "b.png", 8000, 8000, level=1), _views_of(t, "b.png", 400),
                   ["picawarp.train", "--data", str(t), "--out", str(t / "r")])[-1],
        "400 images of 8000x8000 would need about 384.8 GiB"),
    "unwritable run folder": (lambda t: ["picawarp.train", "--out", "/proc/picawarp_run"], "cannot create"),
    "run folder under a file": (
        lambda t: ((t / "f").write_text("x"), ["picawarp.train", "--out", str(t / "f" / "run")])[1],
        "cannot create the output folder"),
}


@pytest.mark.parametrize("case", list(HOSTILE))
def test_hostile_input_is_a_one_line_error(case, tmp_path, capsys, monkeypatch):
    from picawarp import checks

    monkeypatch.setattr(checks, "memory_bytes", lambda: 8 << 30)  # the same on every host
    setup, words = HOSTILE[case]
    r = run_command(capsys, *setup(tmp_path))
    lines = error_lines(r)
    assert r.returncode == 2, r.stderr
    assert len(lines) == 1 and words in lines[0], r.stderr


# numbers a user can give that would overflow, poison a result with NaN or never finish: each a
# one-line error before any work (in-process: the commands' main(argv))
NUMBERS = {  # name: (command, argv after the run folder's options, words the error must hold)
    "seed past 64 bits": ("train", ["--seed", "99999999999999999999"], "a 64-bit integer"),
    "seed past 64 bits in --config": ("train", {"seed": 99999999999999999999}, "a 64-bit integer"),
    "NaN cube rotation": ("train", ["--cube-rotation", "nan", "nan", "nan"], "not a finite number"),
    "infinite cube rotation": ("train", ["--cube-rotation", "inf", "0", "0"], "not a finite number"),
    "NaN lambda region": ("train", ["--lambda-region", "0", "0", "0", "1", "1", "nan", "1"],
                          "not a finite number"),
    "NaN box": ("train", ["--box", "-1", "-1", "-1", "1", "1", "nan"], "not a finite number"),
    "inverted box": ("train", ["--box", "1", "-1", "-1", "-1", "1", "1"], "each lo below its hi"),
    "inverted pin": ("train", ["--pin", "0", "0", "0", "0", "1", "1"], "--pin 0 0 0 0 1 1: a box is"),
    "inverted region in stylize": ("stylize", ["--lambda-region", "1", "0", "0", "0", "1", "1", "1"],
                                   "--lambda-region 1 0 0 0 1 1: a box is"),
    "march steps past any run": ("train", {"march_steps": 100000000}, "--march-steps 100000000: at most"),
    "occupancy grid past memory": ("train", {"occ_res": 100000}, "--occ-res 100000: at most"),
    "image size past any run": ("train", ["--res", "100000"], "--res 100000: at most"),
    "samples per ray past any run": ("train", {"samples": 10**7}, "--samples 10000000: at most"),
    "occupancy grid past this machine": ("train", {"occ_res": 1024}, "occupancy grid would need about"),
    "hash table past this machine": ("train", {"hash_log2_table": 26, "hash_levels": 32},
                                     "hash table of 32 levels of 2^26 entries would need about"),
    "resume with a config file": ("train", ["--resume", "--config", "{config}"], "leave out --config"),
    "lambda past any use": ("train", ["--lambda", "1e30"], "--lambda 1e+30: at most 1,000"),
    "NaN cube rotation in stylize": ("stylize", ["--cube-rotation", "nan", "0", "0"],
                                     "not a finite number"),
}


def _camera_path(tmp_path, n=2, width=64, height=48):
    path = tmp_path / "camera_path.json"
    camera = {"camera_to_world": [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 4, 0, 0, 0, 1], "fov": 40}
    path.write_text(json.dumps({"render_width": width, "render_height": height,
                                "camera_path": [camera] * n}))
    return str(path)


SIZES = {  # name: (command, argv after the run folder, words the error must hold)
    "render past any image": ("render", ["--res", "100000"], "--res: an image of 100000x1 pixels"),
    "render of a billion frames": ("render", ["--frames", "1000000000"], "a video takes 1 to 100,000"),
    "camera path of a huge image": ("render", ["--path", "{path:2:1000000:10}"],
                                    "'render_width' must be a whole number of pixels from 1 to 16384"),
    "camera path of too many frames": ("render", ["--path", "{path:100001:8:8}"],
                                       "100,001 cameras; a video takes at most 100,000"),
    "report past any image": ("report", ["--render-size", "100000"], "--render-size"),
    "report turntable of a billion frames": ("report", ["--turntable-frames", "1000000000"],
                                             "a video takes 1 to 100,000"),
}


@pytest.mark.parametrize("case", list(SIZES))
def test_render_sizes_past_what_fits_are_one_line_errors(case, small_run, tmp_path, capsys):
    from picawarp.cli import render, report

    command, args, words = SIZES[case]
    expanded = []
    for a in args:
        if a.startswith("{path:"):
            n, width, height = map(int, a[6:-1].split(":"))
            a = _camera_path(tmp_path, n, width, height)
        expanded.append(a)
    with pytest.raises(SystemExit) as e:
        {"render": render.main, "report": report.main}[command]([str(small_run), *expanded,
                                                                 "--device", "cpu"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "Traceback" not in err, err
    assert err.strip().splitlines()[-1].startswith("error:") and words in err, err


def test_the_python_api_says_what_is_wrong_in_one_line(small_run):
    """Bad arguments to picawarp's API raise picawarp.UserError, as the commands report them."""
    import picawarp

    run = picawarp.load(small_run, device="cpu")
    cams = run.cameras("test")
    for bad in (dict(c2w=cams.c2w[0], intrinsics=cams.intrinsics[0], height=0, width=8),
                dict(c2w=cams.c2w[0], intrinsics=[10.0, 10.0], height=8, width=8),
                dict(c2w=cams.c2w[0], intrinsics=cams.intrinsics[0], height=8, width=10**6)):
        with pytest.raises(picawarp.UserError):
            run.render(**bad)
    for lam in (-1.0, float("nan"), float("inf")):
        with pytest.raises(picawarp.UserError, match="lambda"):
            run.stylize(lambda_=lam, out=small_run / "never")
    assert not (small_run / "never").exists()


@pytest.mark.parametrize("case", list(NUMBERS))
def test_bad_numbers_are_one_line_errors_before_any_work(case, tmp_path, capsys, monkeypatch):
    from picawarp import checks
    from picawarp.cli import stylize, train

    monkeypatch.setattr(checks, "memory_bytes", lambda: 8 << 30)  # the same on every host

    command, args, words = NUMBERS[case]
    config = tmp_path / "settings.json"
    config.write_text(json.dumps(args if isinstance(args, dict) else {}))
    if isinstance(args, dict):
        args = ["--config", str(config)]
    args = [a.replace("{config}", str(config)) for a in args]
    out = tmp_path / "run"
    argv = [str(out), *args] if command == "stylize" else ["--out", str(out), "--device", "cpu", *args]
    with pytest.raises(SystemExit) as e:
        {"train": train.main, "stylize": stylize.main}[command](argv)
    err = capsys.readouterr().err
    assert e.value.code == 2 and "Traceback" not in err, err
    assert err.strip().splitlines()[-1].startswith("error:") and words in err, err
    assert not (out / "checkpoint.pt").exists() and not (out / "dataset").exists()  # nor rendered


# files a dataset names that lie outside its folder (through "..", an absolute name or a
# symbolic link, the one opened included): each a one-line error naming the file, before any
# work (in-process, as above)

def _outside_png(tmp_path, width, height):
    """A PNG outside the dataset folder (what a hostile dataset would point at)."""
    import imageio.v3 as iio
    import numpy as np

    path = tmp_path / "outside.png"
    iio.imwrite(path, np.full((height, width, 3), 77, np.uint8), extension=".png")
    return path


def _synthetic(root, angle=0.7):
    """A NeRF-synthetic folder of 8 x 8 views (file_path "./train/r_i", no extension)."""
    import numpy as np

    from picawarp.data import nerf_synthetic
    from picawarp.data.cameras import look_at

    c2w = np.stack([look_at(4.0 * np.array([np.cos(a), np.sin(a), 0.5]), np.zeros(3)) for a in (0, 2, 4)])
    rgba = np.full((3, 8, 8, 4), 200, np.uint8)
    for split in ("train", "val", "test"):
        nerf_synthetic.write_split(root, split, rgba, c2w, angle)
    return root


def _symlink(link, target):
    link.parent.mkdir(parents=True, exist_ok=True)
    link.unlink(missing_ok=True)
    link.symlink_to(target)


def _nerfstudio(root, change=None, masks=False):
    """test_captures' nerfstudio capture (16 x 12 photos), its json changed by ``change(meta)``."""
    from test_captures import nerfstudio_capture

    path, _, _ = nerfstudio_capture(root, masks=masks)
    meta = json.loads(path.read_text())
    if change:
        change(meta)
    path.write_text(json.dumps(meta))
    return path


def _colmap(root, rename=None):
    """test_captures' COLMAP capture (sparse/0 binary, 16 x 12 photos in images/), its image
    img_0.png renamed to ``rename`` in images.bin."""
    from test_captures import colmap_capture

    colmap_capture(root)
    if rename is not None:
        images = root / "sparse" / "0" / "images.bin"
        images.write_bytes(images.read_bytes().replace(b"img_0.png\0", rename.encode() + b"\0"))
    return root


def _escape_case(setup, words, *extra):
    return setup, words, list(extra)


ESCAPES = {  # name: (set-up(data folder, tmp) -> --data, words the error must hold, more argv)
    "COLMAP image name through ..": _escape_case(
        lambda d, t: (_outside_png(d, 16, 12), _colmap(d, "../outside.png"))[1],
        "images/../outside.png leaves the dataset folder"),
    "COLMAP image name out of the capture": _escape_case(
        lambda d, t: (_outside_png(t, 16, 12), _colmap(d, "../../outside.png"))[1],
        "images/../../outside.png leaves the dataset folder"),
    "absolute COLMAP image name": _escape_case(
        lambda d, t: _colmap(d, str(_outside_png(t, 16, 12))), "outside.png leaves the dataset folder"),
    "COLMAP mask linked out": _escape_case(
        lambda d, t: (_colmap(d), _symlink(d / "masks" / "img_1.png", _outside_png(t, 16, 12)))[0],
        "masks/img_1.png leaves the dataset folder"),
    "COLMAP points3D linked out": _escape_case(
        lambda d, t: (_colmap(d), (t / "points3D.bin").write_bytes((d / "sparse/0/points3D.bin").read_bytes()),
                      _symlink(d / "sparse" / "0" / "points3D.bin", t / "points3D.bin"))[0],
        "points3D.bin leaves the dataset folder"),
    "NeRF-synthetic image linked out": _escape_case(
        lambda d, t: (_synthetic(d), _symlink(d / "train" / "r_0.png", _outside_png(t, 8, 8)))[0],
        "train/r_0.png leaves the dataset folder"),
    "nerfstudio file_path without extension, linked out": _escape_case(
        lambda d, t: (_nerfstudio(d, lambda m: m["frames"][2].update(file_path="images/frame_006")),
                      _symlink(d / "images" / "frame_006.png", _outside_png(t, 16, 12)))[0],
        "images/frame_006.png leaves the dataset folder"),
    "nerfstudio mask_path linked out": _escape_case(
        lambda d, t: (_nerfstudio(d, masks=True),
                      _symlink(d / "masks" / "frame_004.png", _outside_png(t, 16, 12)))[0],
        "masks/frame_004.png leaves the dataset folder"),
    "images_2 sibling linked out under --downscale 2": _escape_case(
        lambda d, t: (_nerfstudio(d), [_symlink(d / "images_2" / f"frame_{i:03d}.png", _outside_png(t, 8, 6))
                                       for i in range(9)])[0],
        "images_2/frame_000.png leaves the dataset folder", "--downscale", "2"),
    "camera_angle_x of an infinite focal length": _escape_case(
        lambda d, t: _synthetic(d, angle=1e-300), "'camera_angle_x' = 1e-300 gives a focal length"),
}


@pytest.mark.parametrize("case", list(ESCAPES))
def test_dataset_files_outside_the_dataset_are_one_line_errors(case, tmp_path, capsys):
    from picawarp.cli import train
    from picawarp.data import captures

    setup, words, extra = ESCAPES[case]
    data = tmp_path / "data"
    data.mkdir()
    captures._CACHE.clear()
    data = setup(data, tmp_path)
    out = tmp_path / "run"
    tiny = ["--iters", "2", "--field", "mlp", "--width", "16", "--depth", "2", "--turntable-frames", "0",
            "--test-views", "1", "--stage2", "off"]
    with pytest.raises(SystemExit) as e:
        train.main(["--data", str(data), "--out", str(out), "--device", "cpu", *tiny, *extra])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "Traceback" not in err, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("error:") and words in last, err
    assert not (out / "checkpoint.pt").exists()


@pytest.mark.parametrize("command", ["picawarp.report", "picawarp.stylize"])
def test_report_and_stylize_refuse_a_huge_lattice_before_any_work(good_checkpoint, command, tmp_path,
                                                                 capsys):
    run = tmp_path / "run"
    run.mkdir()
    torch.save(good_checkpoint, run / "checkpoint.pt")
    torch.save(good_checkpoint, run / "stage1.pt")
    r = run_command(capsys, command, run, "--res", "100000")
    lines = error_lines(r)
    assert r.returncode == 2, r.stderr
    assert len(lines) == 1 and "a 100000^3 lattice would need" in lines[0] and "lower --res" in lines[0]


def test_extract_refuses_a_huge_lattice_and_an_unwritable_output_before_any_work(good_checkpoint, tmp_path,
                                                                                 capsys):
    run = tmp_path / "run"
    run.mkdir()
    torch.save(good_checkpoint, run / "checkpoint.pt")
    for argv, words in ((["--res", "100000"], "lower --res"),
                        (["--out", str(tmp_path / "file" / "mesh.ply")], "cannot write")):
        (tmp_path / "file").write_text("x")
        r = run_command(capsys, "picawarp.extract", run, *argv)
        lines = error_lines(r)
        assert r.returncode == 2 and len(lines) == 1 and words in lines[-1], r.stderr


def test_cubify_mesh_of_a_single_open_triangle_ends_in_a_result(tmp_path):
    """An open surface encloses no volume: its volume ratio is None, not a ZeroDivisionError
    after the output was written."""
    from picawarp.cli import cubify_mesh

    (tmp_path / "t.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    table = cubify_mesh.run([str(tmp_path / "t.obj"), str(tmp_path / "o.obj")])
    saved = json.loads((tmp_path / "o.json").read_text())
    assert table["volume_ratio"] is None and saved["volume_ratio"] is None
    assert saved["cubeness_after"] == pytest.approx(1.0)  # a flat triangle is as cubic as can be
