"""Every user-facing path on CUDA, end to end, on a small run trained there: the guided stage 2
and the report inside ``train``, ``extract``, ``stylize``, ``render``, ``report``, the viewer's
frames and the Python API; each result compared with the CPU's where both can be made.
Marked ``cuda``: skipped where no CUDA device is seen (``pytest -m cuda tests`` runs them)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import picawarp
from picawarp.cli import extract as extract_cli
from picawarp.cli import render as render_cli
from picawarp.cli import report as report_cli
from picawarp.cli import stylize as stylize_cli
from picawarp.train import viewing
from picawarp.train.checkpoint import load_field

pytestmark = pytest.mark.cuda

SETTINGS = {"res": 32, "iters": 300, "stylize_res": 48, "turntable_frames": 4, "test_views": 2,
            "device": "cuda"}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """The default run (both stages and the report) on CUDA, at 32 px and 300 steps."""
    return picawarp.train(SETTINGS, out=tmp_path_factory.mktemp("cuda") / "run")


def test_train_both_stages_and_report_on_cuda(run):
    m = run.metrics
    assert m["device"].startswith("cuda")
    assert m["test_psnr"] > 18.0  # 32 px, 300 steps: the built-in scene, not the empty field (~11 dB)
    guided = m["stages"]["guided"]
    assert guided["cubeness_after"] < guided["cubeness_before"] - 0.02
    report = run.path / "report"
    for name in ("views_0.png", "metrics.json", "before.ply", "after.ply", "lambda_strip.png"):
        assert (report / name).is_file(), name


def test_fields_load_and_render_on_cuda(run):
    stage1 = load_field(run.path / "stage1.pt", "cuda")
    assert stage1.device.type == "cuda" and stage1.sampler().grid.device.type == "cuda"
    cams = run.cameras("test")
    out = stage1.render(cams.c2w[0], cams.intrinsics[0], cams.height, cams.width)
    assert out.color.device.type == "cuda" and torch.isfinite(out.color).all()
    on_cpu = load_field(run.path / "stage1.pt", "cpu")
    ref = on_cpu.render(cams.c2w[0], cams.intrinsics[0], cams.height, cams.width)
    assert (out.color.cpu() - ref.color).abs().mean() < 0.01  # one field, two devices


def test_extract_on_cuda(run, tmp_path):
    out = tmp_path / "mesh.ply"
    assert extract_cli.main([str(run.path), "--res", "64", "--colors", "--device", "cuda",
                             "--out", str(out)]) in (0, None)
    import trimesh
    mesh = trimesh.load(out, process=False)
    assert len(mesh.faces) > 100 and mesh.is_watertight


def test_stylize_and_report_on_cuda(run, tmp_path):
    assert stylize_cli.main([str(run.path), "--lambda", "1", "--res", "48", "--device", "cuda",
                             "--overwrite"]) in (0, None)
    m = json.loads((run.path / "stylized" / "metrics.json").read_text())
    assert m["cubeness_after"] < m["cubeness_before"] - 0.03
    out = tmp_path / "report"
    assert report_cli.main([str(run.path), "--after", str(run.path / "stylized" / "checkpoint.pt"),
                            "--out", str(out), "--turntable-frames", "2", "--res", "48",
                            "--device", "cuda"]) in (0, None)
    assert json.loads((out / "metrics.json").read_text())["after"]["appearance"]["psnr"] > 15.0


def test_render_video_on_cuda(run, tmp_path):
    out = tmp_path / "orbit.gif"
    assert render_cli.main([str(run.path), "--compare", "--frames", "3", "--res", "32",
                            "--device", "cuda", "--out", str(out)]) in (0, None)
    import imageio.v3 as iio
    frames = iio.imread(out, index=None)
    assert frames.shape[0] == 3 and frames.std() > 5


def test_viewer_frames_on_cuda(run):
    fields = viewing.RunFields.from_run(run.path, device="cuda")
    assert fields.device.type == "cuda" and len(fields.names) == 2
    eye, target = viewing.home_camera(fields.box)
    from picawarp.data import cameras
    cam = viewing.Camera(cameras.look_at(eye, target), np.radians(40), 16 / 9)
    for which in fields.names:
        frame = fields.render(which, cam, 64)
        assert frame.dtype == np.uint8 and frame.shape[1] == 64 and frame.std() > 5
    summary = fields.restylize(1.0)  # Apply lambda, on the device
    assert summary["cubeness_stylized_mesh"] < summary["cubeness_denoised"]


def test_python_api_on_cuda(run, tmp_path):
    loaded = picawarp.load(run.path, device="cuda")
    image = loaded.render(0)
    assert image.shape == (32, 32, 3) and np.isfinite(image).all()
    mesh = loaded.extract(res=48)
    assert len(mesh.faces) > 100
    video = loaded.video(tmp_path / "v.gif", frames=2, overwrite=True)
    assert video.is_file()
