"""The viewer (``python -m picawarp.view``): cameras from the browser's convention, frames in
bands, the moving/resting resolutions, the lambda applied again, the command's errors, and the
page in a real headless browser (Debian's chromium driven by playwright)."""

import dataclasses
import math
import shutil
import socket
import sys
import time

import numpy as np
import pytest
import torch

from picawarp import checks
from picawarp.cli import view
from picawarp.geometry import extraction
from picawarp.nerf.field import FieldConfig, RadianceField
from picawarp.stylize import guided
from picawarp.stylize.deformed import StylizedField, deformation_state
from picawarp.train import viewing
from picawarp.train.config import TrainConfig
from picawarp.warp_ops import ops

BOX = ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))
RADIUS = 0.6  # the sphere the tiny run's stage 1 holds
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


# ---- cameras -----------------------------------------------------------------------------

def opencv_look_at(eye, target, up=(0.0, 0.0, 1.0)):
    """(wxyz, position) of a camera at ``eye`` looking at ``target`` in OpenCV axes (x right,
    y down, z forward), the quaternion by scipy: an independent reference of the conversion."""
    from scipy.spatial.transform import Rotation

    forward = np.subtract(target, eye) / np.linalg.norm(np.subtract(target, eye))
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    x, y, z, w = Rotation.from_matrix(np.stack([right, down, forward], 1)).as_quat()
    return np.array([w, x, y, z]), np.asarray(eye, np.float64)


def test_a_camera_on_plus_x_looking_at_the_origin_looks_down_its_minus_z():
    wxyz, position = opencv_look_at((3.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    c2w = viewing.c2w_from_opencv(wxyz, position)
    np.testing.assert_allclose(-c2w[:3, 2], [-1.0, 0.0, 0.0], atol=1e-12)  # looking at the origin
    np.testing.assert_allclose(c2w[:3, 1], [0.0, 0.0, 1.0], atol=1e-12)  # image up = world up
    np.testing.assert_allclose(c2w[:3, 0], [0.0, 1.0, 0.0], atol=1e-12)  # right: +Y seen from +X
    np.testing.assert_allclose(c2w[:3, 3], [3.0, 0.0, 0.0])
    np.testing.assert_allclose(c2w[3], [0, 0, 0, 1])
    back = viewing.opencv_from_c2w(c2w)
    np.testing.assert_allclose(abs(back[0] @ wxyz), 1.0, atol=1e-12)  # the same rotation (+-q)
    np.testing.assert_allclose(back[1], position)


def test_fov_gives_intrinsics_whose_edge_rows_see_half_the_fov():
    K = viewing.intrinsics_from_fov(math.radians(90), 200, 300)
    np.testing.assert_allclose(K, [100.0, 100.0, 150.0, 100.0])  # tan(45 deg) = 1: f = H / 2
    K = viewing.intrinsics_from_fov(math.radians(40), 90, 160)
    assert math.atan(0.5 * 90 / K[1]) == pytest.approx(math.radians(20))
    with pytest.raises(ValueError):
        viewing.intrinsics_from_fov(0.0, 10, 10)
    assert viewing.frame_size(320, 16 / 9) == (180, 320)
    assert viewing.frame_size(320, 0.5) == (320, 160)


def test_picawarp_rays_pass_through_the_points_an_opencv_camera_projects(rng):
    """A random camera and world points in front of it: each point's pixel by the OpenCV pinhole
    model (float64 numpy), K R^T (X - t); picawarp's ray through that pixel from the converted
    camera and intrinsics (``ops.camera_rays``) passes through the point."""
    eye = (torch.rand(3, generator=rng, dtype=torch.float64) * 2 - 1).numpy() * 4
    target = (torch.rand(3, generator=rng, dtype=torch.float64) - 0.5).numpy()
    wxyz, position = opencv_look_at(eye, target, up=(0.3, -0.2, 1.0))
    cam = viewing.Camera.from_opencv(wxyz, position, math.radians(50), 4 / 3)
    c2w, K, H, W = cam.frame(64)
    assert (H, W) == (48, 64)
    R = viewing.quaternion_matrix(wxyz)
    fx, fy, cx, cy = K.double().numpy()
    points = target + (torch.rand(20, 3, generator=rng, dtype=torch.float64).numpy() - 0.5)
    p_cam = (points - position) @ R  # R^T (X - t), row by row
    assert (p_cam[:, 2] > 0).all()
    pixels = np.stack([fx * p_cam[:, 0] / p_cam[:, 2] + cx, fy * p_cam[:, 1] / p_cam[:, 2] + cy], 1)
    rays = ops.camera_rays(c2w[None].double(), K[None].double(), torch.zeros(20, dtype=torch.int32),
                           torch.as_tensor(pixels), ((-10.0,) * 3, (10.0,) * 3))
    to_point = torch.as_tensor(points) - rays.origins.double()
    to_point = to_point / to_point.norm(dim=-1, keepdim=True)
    np.testing.assert_allclose((to_point * rays.dirs.double()).sum(-1).numpy(), 1.0, atol=1e-9)


def test_quaternions_and_matrices_round_trip(rng):
    for _ in range(20):
        q = torch.randn(4, generator=rng, dtype=torch.float64).numpy()
        q /= np.linalg.norm(q)
        R = viewing.quaternion_matrix(q)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        back = viewing.matrix_quaternion(R)
        np.testing.assert_allclose(back, q if q[0] >= 0 else -q, atol=1e-12)


def test_the_home_camera_sees_the_box_centre_from_above():
    eye, target = viewing.home_camera(((0.0, 0.0, 0.0), (2.0, 4.0, 2.0)))
    np.testing.assert_allclose(target, [1.0, 2.0, 1.0])
    offset = eye - target
    assert math.degrees(math.asin(offset[2] / np.linalg.norm(offset))) == pytest.approx(30.0)


# ---- a tiny run: a sphere of density fitted directly, and its guided stylization ---------

def fitted_sphere_field(steps: int = 300) -> RadianceField:
    """A small field fitted (no rendering) to sigma = 30 inside the sphere |x| < RADIUS and the
    colour (x + 1) / 2: a stage-1 field with a surface, in seconds."""
    torch.manual_seed(0)
    field = RadianceField(FieldConfig(width=32, depth=4, pos_freqs=4, dir_freqs=2))
    opt = torch.optim.Adam(field.parameters(), lr=5e-3)
    for _ in range(steps):
        x = torch.rand(2048, 3) * 2 - 1
        d = torch.nn.functional.normalize(torch.randn(2048, 3), dim=-1)
        sigma, rgb = field(x, d)
        target = 30.0 * (x.norm(dim=-1) < RADIUS).float()
        loss = ((sigma - target) ** 2).mean() / 100 + ((rgb - (x + 1) / 2) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return field.eval()


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """RUN/stage1.pt (the fitted sphere) and RUN/checkpoint.pt (its guided stylization at lambda
    1 on a 32^3 lattice), checkpoints as the trainer writes them, the background black."""
    run = tmp_path_factory.mktemp("viewer") / "run"
    run.mkdir()
    field = fitted_sphere_field()
    config = TrainConfig(background="black", samples=48)
    state = {"field": field.state_dict(), "field_config": field.config.to_dict(), "box": [list(c) for c in BOX],
             "config": config.to_dict(), "step": 300, "stage": 1}
    torch.save(state, run / "stage1.pt")
    cfg = guided.GuidedConfig(lam=1.0, res=32, max_cubify_iters=100, denoise_iters=2)
    threshold = extraction.default_threshold(BOX, config.samples)
    styl = guided.guided_stylization(field, BOX, threshold, cfg).field
    torch.save({**state, "stage": 2, "stylization": deformation_state(styl, cfg)}, run / "checkpoint.pt")
    return run


def front_camera(aspect=1.0):
    wxyz, position = opencv_look_at((0.0, -3.0, 0.8), (0.0, 0.0, 0.0))
    return viewing.Camera.from_opencv(wxyz, position, math.radians(45), aspect)


def test_the_run_shows_stage_1_and_its_stylization_and_bands_make_the_same_frame(tiny_run):
    fields = viewing.RunFields.from_run(tiny_run)
    assert fields.names == [viewing.STAGE1, viewing.STYLIZED]
    assert isinstance(fields.field(viewing.STYLIZED).field, StylizedField)
    cam = front_camera(aspect=1.5)
    whole = fields.render(viewing.STAGE1, cam, 48, band_pixels=1 << 20)
    banded = fields.render(viewing.STAGE1, cam, 48, band_pixels=48 * 5)  # bands of 5 rows
    assert whole.shape == (32, 48, 3) and whole.dtype == np.uint8
    assert np.abs(whole.astype(int) - banded.astype(int)).max() <= 1
    # the sphere fills the middle, the black background the corners
    assert whole[16, 24].max() > 60 and whole[0, 0].max() < 10
    stylized = fields.render(viewing.STYLIZED, cam, 48)
    assert np.abs(stylized.astype(int) - whole.astype(int)).mean() > 2  # the cube is not the sphere
    assert fields.render(viewing.STAGE1, cam, 48, cancelled=lambda: True) is None


def test_a_stage_1_run_has_no_stylized_field_and_a_bad_folder_is_one_line(tiny_run, tmp_path, capsys):
    lone = tmp_path / "lone"
    lone.mkdir()
    shutil.copy(tiny_run / "stage1.pt", lone / "checkpoint.pt")
    assert viewing.RunFields.from_run(lone).names == [viewing.STAGE1]
    with pytest.raises(checks.UserError, match="stage-1 checkpoint"):
        viewing.RunFields.from_run(tiny_run, stylized=lone / "checkpoint.pt")
    shown = viewing.RunFields.from_run(lone, stylized=tiny_run / "checkpoint.pt")
    assert shown.names == [viewing.STAGE1, viewing.STYLIZED]
    with pytest.raises(SystemExit) as e:
        view.main([str(tmp_path / "nowhere"), "--port", "0"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "does not exist" in err and len(err.strip().splitlines()) == 1


def test_a_missing_viser_names_the_viewer_extra(tiny_run, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "viser", None)  # `import viser` raises ImportError
    with pytest.raises(SystemExit) as e:
        view.main([str(tiny_run)])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and 'pip install -e ".[viewer]"' in err


def test_lambda_applied_again_keeps_the_run_settings_and_replaces_the_stylized_field(tiny_run):
    fields = viewing.RunFields.from_run(tiny_run)
    before = fields.field(viewing.STYLIZED)
    cfg = fields.guided_config(0.25)
    assert (cfg.lam, cfg.res, cfg.max_cubify_iters, cfg.denoise_iters) == (0.25, 32, 100, 2)
    assert fields.threshold(cfg) == pytest.approx(before.field.profile.threshold)
    calls = []
    summary = fields.restylize(3.0, progress=lambda it, total: calls.append((it, total)))
    after = fields.field(viewing.STYLIZED)
    assert after is not before and after.stylize_config["lam"] == 3.0 and summary["lambda"] == 3.0
    assert calls and calls[-1][1] == 100
    # a stronger lambda: a more cubic mesh than at lambda 1
    assert summary["cubeness_stylized_mesh"] < summary["cubeness_denoised"]
    with pytest.raises(Exception, match="from 0 to 1000"):
        fields.restylize(-1.0)


# ---- when frames are rendered ------------------------------------------------------------

class SlowFields:
    """RunFields' render() as the loop sees it: a frame of ``res`` after ``seconds`` (per band
    of 10 rows, checking ``cancelled`` between bands), each call recorded."""

    def __init__(self, seconds=0.01):
        self.seconds, self.calls = seconds, []
        self.hold = False  # while True (up to 5 s), a frame waits to be cancelled

    def render(self, which, camera, res, cancelled=None):
        self.calls.append((which, res))
        deadline = time.monotonic() + 5
        while self.hold and not (cancelled and cancelled()) and time.monotonic() < deadline:
            time.sleep(0.002)
        for _ in range(max(1, res // 10)):
            if cancelled is not None and cancelled():
                return None
            time.sleep(self.seconds)
        return np.full((res, res, 3), res % 256, np.uint8)


def wait_for(condition, timeout=10.0):
    t0 = time.monotonic()
    while not condition():
        if time.monotonic() - t0 > timeout:
            raise AssertionError("timed out")
        time.sleep(0.005)


def test_a_moving_camera_gets_low_frames_and_a_resting_one_a_full_frame():
    fields, sent = SlowFields(), []
    loop = viewing.FrameLoop(fields, lambda frame, rest: sent.append((frame.shape[0], rest)),
                             move_res=20, rest_res=200, rest_seconds=0.1)
    try:
        loop.update(front_camera())
        wait_for(lambda: loop.rest_frames == 1)
        assert sent == [(20, False), (200, True)]
        # moving again during the full frame abandons it
        loop.update(front_camera())
        wait_for(lambda: len(fields.calls) == 3)
        fields.hold = True  # the full frame (the 4th call) waits to be cancelled
        wait_for(lambda: len(fields.calls) == 4)
        loop.update(front_camera())
        fields.hold = False
        wait_for(lambda: loop.rest_frames == 2)
        assert sent[2:] == [(20, False), (20, False), (200, True)]
        assert fields.calls[2:] == [(viewing.STAGE1, 20), (viewing.STAGE1, 200), (viewing.STAGE1, 20),
                                    (viewing.STAGE1, 200)]
        # another field: a low frame of it at once, then the full one
        loop.update(which=viewing.STYLIZED)
        wait_for(lambda: loop.rest_frames == 3)
        assert fields.calls[-2:] == [(viewing.STYLIZED, 20), (viewing.STYLIZED, 200)]
        time.sleep(0.2)
        assert loop.frames == 7  # nothing more once at rest
    finally:
        loop.stop()


def test_a_failed_frame_is_said_and_the_next_camera_renders_again(capsys):
    class Failing(SlowFields):
        def render(self, which, camera, res, cancelled=None):
            if camera.fov_y > 3:
                raise ValueError("bad field of view")
            return super().render(which, camera, res, cancelled)

    fields, sent = Failing(), []
    loop = viewing.FrameLoop(fields, lambda frame, rest: sent.append(rest), move_res=20, rest_res=40,
                             rest_seconds=0.05)
    try:
        loop.update(dataclasses.replace(front_camera(), fov_y=3.5))
        wait_for(lambda: loop.error is not None)
        assert "bad field of view" in capsys.readouterr().err
        loop.update(front_camera())
        wait_for(lambda: loop.rest_frames == 1)
        assert sent == [False, True]
    finally:
        loop.stop()


# ---- the page in a browser ---------------------------------------------------------------

def browser_missing() -> str | None:
    if CHROMIUM is None:
        return "no chromium on PATH (Debian: apt-get install chromium)"
    for module, hint in (("viser", 'pip install -e ".[viewer]"'), ("playwright", "pip install playwright")):
        try:
            __import__(module)
        except ImportError:
            return f"{module} is not installed ({hint})"
    return None


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
@pytest.mark.skipif(browser_missing() is not None, reason=str(browser_missing()))
def test_the_page_loads_shows_frames_and_the_toggle_changes_them(tiny_run):
    """The viewer on the tiny run, opened in headless chromium: a frame arrives at rest
    resolution and shows on the page; unticking "stylized" in the page shows stage 1; Apply
    lambda stylizes stage 1 again and shows the result, the box ticked again."""
    from playwright.sync_api import sync_playwright

    viewer = view.start_viewer(tiny_run, port=free_port(), res=128, move_res=32, device="cpu")
    try:
        assert viewer.url.startswith("http://127.0.0.1:") and viewer.which == viewing.STYLIZED
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM,
                                        args=["--no-sandbox", "--use-gl=swiftshader",
                                              "--enable-unsafe-swiftshader"])
            page = browser.new_page(viewport={"width": 640, "height": 480})
            page.goto(viewer.url)
            wait_for(lambda: viewer.loops, timeout=30)
            (loop,) = viewer.loops.values()
            wait_for(lambda: loop.shown == (viewing.STYLIZED, True), timeout=30)
            time.sleep(0.5)  # the frame's way to the canvas
            stylized = page.screenshot()
            page.get_by_role("checkbox").click()
            wait_for(lambda: loop.shown == (viewing.STAGE1, True), timeout=30)
            time.sleep(0.5)
            stage1 = page.screenshot()
            # Apply lambda: stage 1 stylized again in the background, then shown, ticked, said
            viewer.apply_lambda(2.0, wait=True)
            assert viewer.which == viewing.STYLIZED
            assert viewer.fields.field(viewing.STYLIZED).stylize_config["lam"] == 2.0
            page.get_by_text("lambda 2 applied").wait_for(timeout=10_000)
            assert page.get_by_role("checkbox").is_checked()
            browser.close()
    finally:
        viewer.stop()
    import imageio.v3 as iio

    a, b = (iio.imread(s)[..., :3].astype(int) for s in (stylized, stage1))
    centre = (slice(200, 280), slice(80, 400))  # the middle of the page, left of the controls
    assert a[centre].mean() < 200  # the black background and the field, not the empty white page
    assert np.abs(a[centre] - b[centre]).mean() > 2  # the cube, then the sphere
