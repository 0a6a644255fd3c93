"""The before/after report and the extract CLI on a tiny real run of the built-in scene."""

import json
import shutil

import imageio.v3 as iio
import numpy as np
import pytest
import torch
import trimesh
from commands import run_command

from picawarp.checks import UserError
from picawarp.cli import train
from picawarp.data import scenes
from picawarp.geometry import metrics
from picawarp.train import report

pytestmark = pytest.mark.slow  # trains fields or runs the commands

TINY = ["--res", "16", "--field", "mlp", "--width", "32", "--depth", "4", "--lr", "1e-2", "--test-views", "1",
        "--turntable-frames", "0"]
TINY_SETTINGS = {"pos_freqs": 6, "dir_freqs": 2, "rays": 256, "samples": 8, "warmup": 5}


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """Tiny MLP batches: a second thread only adds hand-off time on a busy 2-core machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory, one_torch_thread):
    """A two-stage built-in-scene run: stage1.pt (100 steps) and checkpoint.pt (100 + 20 of L_n)."""
    run = tmp_path_factory.mktemp("report") / "run"
    settings = run.parent / "settings.json"
    settings.write_text(json.dumps({**TINY_SETTINGS, "grid": 8, "pica_weight": 1e-2}))
    train.main(["--out", str(run), "--iters", "100", "--stage2-iters", "20",
                "--stage2", "original", "--report", "no", *TINY, "--config", str(settings)])
    return run


def test_report_writes_every_file_it_promises(tiny_run):
    r = report.write_report(tiny_run, res=32, views=2, pictures=2, turntable_frames=3, samples=5000,
                            render_size=64, progress=False)
    out = tiny_run / "report"
    promised = ["before.ply", "after.ply", "metrics.json", "metrics.md", "views_0.png", "views_1.png",
                "normals_0.png", "normals_1.png", "grad_normals_0.png", "grad_normals_1.png",
                "turntable.gif", "turntable.mp4", "mesh_turntable.gif"]  # (no strip: not guided)
    assert sorted(p.name for p in out.iterdir()) == sorted(promised)
    assert sorted(r["files"]) == sorted(str(out / name) for name in promised)
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["before"]["step"] == 100 and saved["after"]["step"] == 120
    for w in ("before", "after"):
        g, a, ref = saved[w]["geometry"], saved[w]["appearance"], saved[w]["vs_reference"]
        # the written surface's own cubeness (area-weighted ||n||_1 of its faces, by trimesh),
        # and the density gradient's at that surface close to it (one surface, two normals)
        mesh = trimesh.load(out / f"{w}.ply", process=False)
        by_faces = float((mesh.area_faces * np.abs(mesh.face_normals).sum(1)).sum() / mesh.area)
        assert g["mesh_cubeness"] == pytest.approx(by_faces, abs=1e-4)
        assert abs(g["field_cubeness"] - g["mesh_cubeness"]) < 0.1, g
        assert g["faces"] > 0 and g["components"] >= 1
        assert len(a["psnr_per_view"]) == 2 and np.isfinite(a["psnr"]) and 0 < a["ssim"] <= 1
        assert 0 < a["mean_opacity"] <= 1
        # the mesh is in the source mesh's coordinates: it lies on the reference
        assert ref["chamfer"] < 0.15, ref
    assert set(saved["after_vs_before"]) >= {"chamfer", "hausdorff", "volume_ratio", "area_ratio"}
    assert "denormalized" in saved["reference"]
    md = (out / "metrics.md").read_text()
    assert "| mesh cubeness |" in md and "| test PSNR (dB) |" in md and "Chamfer to reference" in md
    # pictures: ground truth (enlarged) | before | after rendered at render_size; normals: 16 px
    # panels enlarged 12 times, 2 px gaps; turntable frames of the two fields, and of the two
    # meshes, side by side
    assert iio.imread(out / "views_0.png").shape == (64, 3 * 64 + 4, 3)
    assert iio.imread(out / "normals_1.png").shape == (192, 2 * 192 + 2, 3)
    assert iio.imread(out / "grad_normals_0.png").shape == (192, 2 * 192 + 2, 3)
    frames = iio.imread(out / "turntable.gif", index=None)
    assert frames.shape[0] == 3 and frames.shape[1:3] == (64, 2 * 64 + 2)
    frames = iio.imread(out / "mesh_turntable.gif", index=None)
    assert frames.shape[0] == 3 and frames.shape[2] == 2 * report.TURNTABLE_WIDTH + 2
    assert scenes.load_mesh(out / "before.ply").visual.kind == "vertex"  # field colours


def test_stylize_command_restylizes_a_run_and_the_report_reads_it(tiny_run, capsys):
    """`python -m picawarp.stylize RUN --lambda 1`: RUN/stylized/ holds a checkpoint of the
    stylized field, its mesh and metrics; the report compares it with stage 1 and draws the
    lambda strip (a guided stylization)."""
    r = run_command(capsys, "picawarp.stylize", tiny_run, "--lambda", "1", "--res", "32", "--iters", "30")
    assert r.returncode == 0, r.stderr
    out = tiny_run / "stylized"
    m = json.loads((out / "metrics.json").read_text())
    assert m["method"] == "guided" and m["config"]["lam"] == 1.0 and (out / "mesh.ply").is_file()
    r = run_command(capsys, "picawarp.stylize", tiny_run, "--lambda", "1")
    assert r.returncode == 2 and "already holds" in r.stderr
    rep = report.write_report(tiny_run, after=out / "checkpoint.pt", out=tiny_run / "rep2", res=24,
                              views=1, pictures=1, turntable_frames=0, render_size=32,
                              samples=2000, progress=False)
    assert any(f.endswith("lambda_strip.png") for f in rep["files"])
    assert iio.imread(tiny_run / "rep2" / "lambda_strip.png").shape[1] == 5 * 32 + 4 * 2


def test_report_refuses_to_overwrite_and_needs_both_checkpoints(tiny_run, tmp_path):
    out = tmp_path / "rep"
    (out).mkdir()
    (out / "old.txt").write_text("x")
    with pytest.raises(UserError, match="already holds a report"):
        report.write_report(tiny_run, out=out, res=8, progress=False)
    with pytest.raises(UserError, match="before checkpoint .* does not exist"):
        report.write_report(tiny_run, before=tmp_path / "none.pt", out=tmp_path / "r2", progress=False)


def test_report_without_a_dataset_is_a_user_error(tiny_run, tmp_path):
    lone = tmp_path / "lone"
    lone.mkdir()
    for name in ("stage1.pt", "checkpoint.pt"):
        shutil.copy(tiny_run / name, lone / name)
    with pytest.raises(UserError, match="has no dataset"):
        report.write_report(lone, res=8, progress=False)


def test_report_cli_bad_input_is_one_line(tmp_path, capsys):
    r = run_command(capsys, "picawarp.report", tmp_path / "missing", "--res", "16")
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and "does not exist" in lines[0]


def test_extract_cli_writes_a_mesh_once(tiny_run, capsys):
    out = tiny_run / "m.obj"
    r = run_command(capsys, "picawarp.extract", tiny_run, "--res", "24", "--out", out, "--largest", "--colors")
    assert r.returncode == 0, r.stderr
    assert "vertices" in r.stdout and "cubeness" in r.stdout and "the source's own coordinates" in r.stdout
    mesh = scenes.load_mesh(out)
    assert metrics.connected_components(mesh)[0] == 1
    again = run_command(capsys, "picawarp.extract", tiny_run, "--res", "24", "--out", out)
    assert again.returncode == 2 and "--overwrite" in again.stderr
    assert len(again.stderr.strip().splitlines()) == 1


def test_report_without_a_reference_leaves_the_reference_rows_out(tiny_run, tmp_path):
    """A dataset with no source mesh (as a --data folder from elsewhere): no shape-vs-reference
    metrics, everything else as usual."""
    lone = tmp_path / "run"
    shutil.copytree(tiny_run / "dataset", lone / "dataset", ignore=shutil.ignore_patterns("*.ply"))
    for name in ("stage1.pt", "checkpoint.pt"):
        shutil.copy(tiny_run / name, lone / name)
    r = report.write_report(lone, res=16, views=1, pictures=1, turntable_frames=0, samples=2000,
                            progress=False)
    assert r["reference"] is None and r["before"]["vs_reference"] is None
    md = (lone / "report" / "metrics.md").read_text()
    assert "Chamfer to reference" not in md and "| mesh cubeness |" in md
    assert not (lone / "report" / "turntable.gif").exists()


def test_stylize_at_the_runs_settings_reproduces_the_runs_stylized_field(tmp_path):
    """`stylize RUN` with no settings redoes the run's own guided stage 2 (its lambda, lattice,
    denoising and smoothing, none of them the defaults): the same settings, the same surface."""
    from picawarp.train import restylize
    from picawarp.train.checkpoint import load_checkpoint

    run = tmp_path / "run"
    settings = tmp_path / "settings.json"
    settings.write_text(json.dumps({**TINY_SETTINGS, "stylize_res": 32, "denoise_iters": 3,
                                    "smooth_steps": 0.5}))
    train.main(["--out", str(run), "--iters", "100", "--lambda", "0.5", "--report", "no", *TINY,
                "--config", str(settings)])
    trained = load_checkpoint(run / "checkpoint.pt")["stylization"]
    out, summary = restylize.stylize_run(run, device="cpu")
    again = load_checkpoint(out / "checkpoint.pt")["stylization"]
    assert again["stylize_config"] == trained["stylize_config"]
    assert trained["stylize_config"]["denoise_iters"] == 3 and trained["stylize_config"]["smooth"] == 0.5
    assert trained["stylize_config"]["lam"] == 0.5 and trained["stylize_config"]["res"] == 32
    d0, d1 = trained["surface"]["distance"], again["surface"]["distance"]
    assert d0.shape == (32, 32, 32) and torch.allclose(d0, d1, atol=1e-5)
    other, _ = restylize.stylize_run(run, lam=2.0, out=tmp_path / "strong", device="cpu")
    strong = load_checkpoint(other / "checkpoint.pt")["stylization"]["stylize_config"]
    assert strong == {**trained["stylize_config"], "lam": 2.0}  # the lambda alone changed
