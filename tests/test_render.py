"""Videos, logs and the Python API on tiny real runs: `python -m picawarp.train` piped (its
progress lines, log.csv with val_psnr, curves.png), `python -m picawarp.render` (MP4s read
back, camera_path.json, refusals) and picawarp.load / picawarp.train."""

import json
import subprocess
import sys

import imageio.v3 as iio
import imageio_ffmpeg
import numpy as np
import pytest
import trimesh
from commands import run_command

import picawarp
from picawarp.cli import render

pytestmark = pytest.mark.slow  # trains fields or runs the commands

TINY = ["--res", "16", "--field", "mlp", "--width", "32", "--depth", "4", "--lr", "1e-2", "--test-views", "2",
        "--turntable-frames", "0"]
TINY_SETTINGS = {"field": "mlp", "pos_freqs": 6, "dir_freqs": 2, "rays": 256, "samples": 8, "warmup": 5,
                 "stylize_res": 32, "val_every": 40, "val_views": 2,
                 "occ_res": 16, "batch_samples": 4096}  # a grid and batches the 16-pixel views fill


def run_module(module, *args):
    return subprocess.run([sys.executable, "-m", module, *map(str, args)], capture_output=True,
                          text=True, timeout=600)


@pytest.fixture(scope="module")
def piped_run(tmp_path_factory):
    """A two-stage (guided) run of the built-in scene, its output piped as under `> log`."""
    run = tmp_path_factory.mktemp("render") / "run"
    settings = run.parent / "settings.json"
    settings.write_text(json.dumps(TINY_SETTINGS))
    r = run_module("picawarp.train", "--out", run, "--iters", "100", "--report", "no", *TINY,
                   "--config", settings)
    assert r.returncode == 0, r.stderr
    return run, r.stderr


def video_frames(path):
    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    w, h = meta["size"]
    return meta, [np.frombuffer(b, np.uint8).reshape(h, w, 3) for b in reader]


def test_piped_training_and_report_print_progress_lines_of_every_stage(piped_run, tmp_path, capsys):
    run, stderr = piped_run
    lines = stderr.splitlines()
    assert any(line.startswith("stage 1: 100/100 it (100%)") and "val_psnr=" in line
               for line in lines), stderr
    assert any(line.startswith("stage 2 (Liu & Jacobson on the stage-1 surface): ") and "(100%)" in line
               for line in lines), stderr  # (it ends where Liu & Jacobson converged)
    assert any(line.startswith("test views: 2/2 view (100%)") for line in lines)
    assert "\r" not in stderr  # lines, not a bar redrawn in place
    # the report (what a two-stage run ends with), small
    r = run_command(capsys, "picawarp.report", run, "--res", "32", "--render-size", "16",
                    "--pictures", "1", "--views", "1", "--turntable-frames", "2", "--strip", "no",
                    "--samples", "2000", "--out", tmp_path / "report")
    assert r.returncode == 0, r.stderr
    lines = r.stderr.splitlines()
    for field in ("before", "after"):
        assert any(line.startswith(f"{field}: density: ") and "(100%)" in line for line in lines), r.stderr
    for bar in ("before: test views: 1/1 view", "after: test views: 1/1 view", "turntable: 2/2 frame",
                "mesh turntable: 2/2 frame"):
        assert any(line.startswith(f"{bar} (100%)") for line in lines), (bar, r.stderr)


def test_log_csv_has_validation_psnr_and_curves_png_is_drawn(piped_run):
    run, _ = piped_run
    text = (run / "log.csv").read_text().splitlines()
    header = text[0].split(",")
    assert header[-1] == "val_psnr" and header[:2] == ["stage", "step"]
    rows = [dict(zip(header, line.split(","))) for line in text[1:]]
    stage1 = [r for r in rows if r["stage"] == "1"]
    assert [int(r["step"]) for r in stage1] == [25, 50, 75, 100]
    # every 40 steps (in the window that crosses a multiple) and at the stage's end
    assert [r["step"] for r in stage1 if r["val_psnr"]] == ["50", "100"]
    assert all(5 < float(r["val_psnr"]) < 60 for r in stage1 if r["val_psnr"])
    stage2 = [r for r in rows if r["stage"] == "2"]  # the stylized field against the val views
    assert len(stage2) == 1 and float(stage2[0]["val_psnr"]) > 5
    # the validation PSNR is that of the first two val views rendered by the checkpoint
    image = iio.imread(run / "curves.png")
    assert image.ndim == 3 and image.shape[2] == 3 and image.shape[0] >= 400
    assert (image < 250).any(axis=2).mean() > 0.01


def test_render_writes_a_decodable_mp4_of_the_frames_asked(piped_run, tmp_path, capsys):
    run, _ = piped_run
    out = tmp_path / "orbit.mp4"
    r = run_command(capsys, "picawarp.render", run, "--frames", "5", "--res", "24", "--compare", "--out", out)
    assert r.returncode == 0, r.stderr
    meta, frames = video_frames(out)
    assert meta["codec"] == "h264" and meta["fps"] == 30
    assert len(frames) == 5 and frames[0].shape == (24, 2 * 24 + 2, 3)  # stage 1 | stylized
    assert not np.array_equal(frames[0], frames[2])  # the camera moves
    # the two panels differ (the stylization changed the field) but show one scene
    left, right = frames[0][:, :24].astype(float), frames[0][:, 26:].astype(float)
    assert 0 < np.abs(left - right).mean() < 60
    # an existing output is refused in one line; --overwrite replaces it
    with pytest.raises(SystemExit) as exit_info:
        render.main([str(run), "--frames", "2", "--out", str(out)])
    assert exit_info.value.code == 2 and capsys.readouterr().err.strip().splitlines() == \
        [f"error: {out} exists; choose another output or pass --overwrite"]
    assert render.main([str(run), "--frames", "2", "--res", "16", "--which", "stage1", "--out",
                        str(out), "--overwrite"]) == 0
    assert len(video_frames(out)[1]) == 2


def test_render_along_a_nerfstudio_camera_path_and_the_test_cameras(piped_run, tmp_path):
    run, _ = piped_run
    test = picawarp.load(run).cameras("test")
    entries = [{"camera_to_world": m.flatten().tolist(), "fov": 40} for m in test.c2w[:3]]
    file = tmp_path / "camera_path.json"
    file.write_text(json.dumps({"render_height": 12, "render_width": 20, "fps": 8,
                                "camera_path": entries}))
    assert render.main([str(run), "--path", str(file), "--which", "stage1", "--out",
                        str(tmp_path / "path.gif")]) == 0
    gif = iio.imread(tmp_path / "path.gif", index=None)
    assert gif.shape[:3] == (3, 12, 20)
    assert render.main([str(run), "--path", "test", "--frames", "2"]) == 0
    meta, frames = video_frames(run / "renders" / "test_stylized.mp4")
    assert len(frames) == 2 and meta["size"] == (16, 16)
    # frame 0 is test view 0, as the run rendered it (RUN/test/r_0.png), up to the codec's loss
    reference = iio.imread(run / "test" / "r_0.png")[..., :3].astype(float)
    assert np.abs(frames[0].astype(float) - reference).mean() < 12


@pytest.mark.parametrize("args, message", [
    (["{tmp}/none"], "run folder {tmp}/none does not exist"),
    (["{tmp}"], "has no checkpoint.pt: not a run folder"),
    (["{run}", "--path", "helix"], "not orbit, spiral, test or a nerfstudio camera_path.json"),
    (["{run}", "--out", "{tmp}/v.avi"], "unknown video format '.avi'"),
    (["{run}", "--compare", "--which", "stage1"], "--compare renders both fields"),
    (["{run}", "--path", "{tmp}/p.json", "--frames", "3"], "has its own frames"),
    (["{run}", "--up", "0", "0", "0"], "up 0 0 0 is not a direction"),
])
def test_render_refusals_are_one_line_errors(piped_run, tmp_path, capsys, args, message):
    run, _ = piped_run
    (tmp_path / "p.json").write_text("{}")
    with pytest.raises(SystemExit) as exit_info:
        render.main([a.format(tmp=tmp_path, run=run) for a in args])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and err.count("\n") == 1, err
    assert message.format(tmp=tmp_path) in err


def test_api_load_render_extract_round_trip(piped_run, tmp_path):
    run, _ = piped_run
    loaded = picawarp.load(run)
    assert loaded.metrics["stages"]["stage2_method"] == "guided"
    # render(i): test view i with the run's own sampler, as the run rendered it at its end
    image = loaded.render(1)
    reference = iio.imread(run / "test" / "r_1.png")[..., :3].astype(np.float32) / 255
    assert image.shape == (16, 16, 3) and np.abs(image - reference).max() <= 1 / 255 + 1e-6
    # a pose and intrinsics of one's own: the same camera at twice the size, averaged down
    test = loaded.cameras("test")
    big = loaded.render(c2w=test.c2w[1], intrinsics=test.intrinsics[1] * 2, height=32, width=32)
    small = big.reshape(16, 2, 16, 2, 3).mean(axis=(1, 3))
    assert np.abs(small - image).mean() < 0.05
    color, depth, opacity = loaded.render(1, which="stage1", depth=True)
    assert depth.shape == opacity.shape == (16, 16) and 0 <= opacity.min() and opacity.max() <= 1 + 1e-6
    # extract: the mesh in the source's coordinates, written where asked, refused twice
    mesh = loaded.extract(res=32, out=tmp_path / "m.ply")
    assert isinstance(mesh, trimesh.Trimesh) and len(mesh.faces) > 0
    back = trimesh.load(tmp_path / "m.ply", process=False)
    np.testing.assert_allclose(back.vertices, mesh.vertices, atol=1e-5)
    with pytest.raises(picawarp.UserError, match="exists"):
        loaded.extract(res=32, out=tmp_path / "m.ply")
    with pytest.raises(picawarp.UserError, match="test cameras 0 to"):
        loaded.render(99)
    with pytest.raises(picawarp.UserError, match="does not exist"):
        picawarp.load(tmp_path / "none")


def test_api_stylizes_a_run_and_renders_a_video(piped_run, tmp_path):
    run, _ = piped_run
    loaded = picawarp.load(run)
    cubic = loaded.stylize(lambda_=1.0, res=32, iters=20, out=tmp_path / "cubic")
    assert cubic.checkpoint == tmp_path / "cubic" / "checkpoint.pt" and cubic.path == run
    assert cubic.metrics["cubeness_after"] < cubic.metrics["cubeness_before"]
    assert (tmp_path / "cubic" / "mesh.ply").is_file()
    with pytest.raises(picawarp.UserError, match="already holds a stylization"):
        loaded.stylize(lambda_=1.0, res=32, out=tmp_path / "cubic")
    before, after = cubic.render(0, which="stage1"), cubic.render(0)
    assert before.shape == after.shape == (16, 16, 3) and not np.allclose(before, after)
    np.testing.assert_array_equal(before, loaded.render(0, which="stage1"))
    video = cubic.video(tmp_path / "cmp.gif", frames=3, width=12, compare=True, progress=False)
    assert iio.imread(video, index=None).shape[:3] == (3, 12, 26)


def test_api_trains_and_resumes_a_run(tmp_path):
    settings = {**TINY_SETTINGS, "res": 16, "width": 32, "depth": 4, "lr": 1e-2, "test_views": 1,
                "turntable_frames": 0, "stage2": "off", "box": (-1.5, -1.5, -1.5, 1.5, 1.5, 1.5)}
    run = picawarp.train(settings, out=tmp_path / "run", iters=30)
    assert isinstance(run, picawarp.Run)
    assert run.metrics["iterations"] == 30 and run.config.stage2 == "off"
    assert (tmp_path / "run" / "curves.png").is_file()
    with pytest.raises(picawarp.UserError, match="already holds a run"):
        picawarp.train({"iters": 10}, out=tmp_path / "run")
    with pytest.raises(picawarp.UserError, match="unknown setting 'iterz'"):
        picawarp.train({"iterz": 10}, out=tmp_path / "other")
    with pytest.raises(picawarp.UserError, match="settings: lr: '-1' must be zero or positive"):
        picawarp.train(out=tmp_path / "other", lr=-1)
    with pytest.raises(picawarp.UserError, match="has no stylized field"):
        run.render(0, which="stylized")
    resumed = picawarp.train(out=tmp_path / "run", resume=True, iters=55)
    assert resumed.metrics["iterations"] == 55
    steps = [int(line.split(",")[1]) for line in (tmp_path / "run" / "log.csv").read_text().splitlines()[1:]]
    assert steps == [25, 30, 55]
