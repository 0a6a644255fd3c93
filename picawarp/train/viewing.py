"""What ``python -m picawarp.view RUN`` shows, without the web server: a run's fields, cameras
in a browser's convention turned into picawarp's, frames at a resolution that follows the camera,
and the guided stylization redone at another lambda.

Cameras. The browser (viser) gives a camera's orientation as the rotation R of
``P_world = R p_camera + t`` in OpenCV axes (+X right, +Y down, looking down +Z), its position
t and its vertical field of view. picawarp's cameras are OpenGL's (+X right, +Y up, looking down
-Z, ``kernels/rays.py``), so

    c2w = [[R diag(1, -1, -1), t], [0, 0, 0, 1]],

and a frame H pixels high and W wide has fx = fy = (H / 2) / tan(fov / 2), cx = W / 2,
cy = H / 2 (square pixels, the principal point at the centre).

Frames. While the camera moves, each frame is rendered at ``move_res`` pixels across its long
side; once the camera has rested ``rest_seconds``, one frame at ``rest_res``, rendered in bands of
rows (band k of an H-row image is the image of the same camera with cy - k rows) so that a camera
that moves again abandons it between two bands.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import threading
import time
from pathlib import Path

import numpy as np
import torch

from picawarp import checks
from picawarp.data import images
from picawarp.geometry import extraction
from picawarp.nerf.render import render_image
from picawarp.stylize import guided
from picawarp.stylize.deformed import StylizedField
from picawarp.train import stylization
from picawarp.train.checkpoint import (CHECKPOINT, STAGE1_CHECKPOINT, TrainedField,
                                       field_from_state, load_checkpoint, resolve_device)

STAGE1 = "stage 1"
STYLIZED = "stylized"
OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0])  # camera axes: flip y (down -> up) and z (look)


# ---- cameras -----------------------------------------------------------------------------

def quaternion_matrix(wxyz) -> np.ndarray:
    """(3, 3) rotation of the unit quaternion (w, x, y, z) (normalized first)."""
    w, x, y, z = np.asarray(wxyz, np.float64) / np.linalg.norm(wxyz)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def matrix_quaternion(R) -> np.ndarray:
    """The unit quaternion (w, x, y, z), w >= 0, of the (3, 3) rotation R."""
    R = np.asarray(R, np.float64)
    # Shepperd: from the largest of the four squared components, the others by the off-diagonals
    tr = np.trace(R)
    squares = np.array([1 + tr, 1 + 2 * R[0, 0] - tr, 1 + 2 * R[1, 1] - tr, 1 + 2 * R[2, 2] - tr])
    k = int(np.argmax(squares))
    q = np.empty(4)
    q[k] = 0.5 * math.sqrt(squares[k])
    s = 0.25 / q[k]
    if k == 0:
        q[1:] = s * (R[2, 1] - R[1, 2]), s * (R[0, 2] - R[2, 0]), s * (R[1, 0] - R[0, 1])
    elif k == 1:
        q[0], q[2], q[3] = s * (R[2, 1] - R[1, 2]), s * (R[0, 1] + R[1, 0]), s * (R[0, 2] + R[2, 0])
    elif k == 2:
        q[0], q[1], q[3] = s * (R[0, 2] - R[2, 0]), s * (R[0, 1] + R[1, 0]), s * (R[1, 2] + R[2, 1])
    else:
        q[0], q[1], q[2] = s * (R[1, 0] - R[0, 1]), s * (R[0, 2] + R[2, 0]), s * (R[1, 2] + R[2, 1])
    return q if q[0] >= 0 else -q


def c2w_from_opencv(wxyz, position) -> np.ndarray:
    """(4, 4) float64 picawarp camera-to-world (OpenGL axes) of a camera given as viser gives it:
    the rotation ``wxyz`` of its OpenCV axes into the world, and its ``position``."""
    m = np.eye(4)
    m[:3, :3] = quaternion_matrix(wxyz) @ OPENCV_TO_OPENGL
    m[:3, 3] = np.asarray(position, np.float64)
    return m


def opencv_from_c2w(c2w) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of :func:`c2w_from_opencv`: (wxyz, position) of a picawarp camera."""
    c2w = np.asarray(c2w, np.float64)
    return matrix_quaternion(c2w[:3, :3] @ OPENCV_TO_OPENGL), c2w[:3, 3].copy()


def intrinsics_from_fov(fov_y: float, height: int, width: int) -> np.ndarray:
    """(fx, fy, cx, cy) of a frame ``height`` x ``width`` with vertical field of view ``fov_y``
    (radians), square pixels and the principal point at the centre."""
    if not 0 < fov_y < math.pi:
        raise ValueError(f"vertical field of view {fov_y} rad is not in (0, pi)")
    f = 0.5 * height / math.tan(0.5 * fov_y)
    return np.array([f, f, 0.5 * width, 0.5 * height])


def frame_size(res: int, aspect: float) -> tuple[int, int]:
    """(height, width) of a frame ``res`` pixels across its long side at ``aspect`` = W / H."""
    aspect = aspect if math.isfinite(aspect) and aspect > 0 else 1.0
    if aspect >= 1:
        return max(1, round(res / aspect)), res
    return res, max(1, round(res * aspect))


@dataclasses.dataclass(frozen=True)
class Camera:
    """A picawarp camera: (4, 4) OpenGL camera-to-world, vertical field of view (radians), and
    the viewport's aspect W / H (the frame's size follows from the resolution asked)."""

    c2w: np.ndarray
    fov_y: float
    aspect: float

    @classmethod
    def from_opencv(cls, wxyz, position, fov_y: float, aspect: float) -> "Camera":
        return cls(c2w_from_opencv(wxyz, position), float(fov_y), float(aspect))

    def frame(self, res: int) -> tuple[torch.Tensor, torch.Tensor, int, int]:
        """(c2w (4, 4), intrinsics (4,), H, W) of this camera's frame at ``res``."""
        H, W = frame_size(res, self.aspect)
        return (torch.as_tensor(self.c2w, dtype=torch.float32),
                torch.as_tensor(intrinsics_from_fov(self.fov_y, H, W), dtype=torch.float32), H, W)


def home_camera(box, up=(0.0, 0.0, 1.0), fov_y: float = math.radians(40)) -> tuple[np.ndarray, np.ndarray]:
    """(eye, target): where the viewer starts: the box centre seen from 30 degrees above its
    horizon (``up``), far enough that the box's bounding sphere fills the vertical field."""
    lo, hi = np.asarray(box[0], np.float64), np.asarray(box[1], np.float64)
    centre, radius = 0.5 * (lo + hi), 0.5 * float(np.linalg.norm(hi - lo))
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    side = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    side /= np.linalg.norm(side)
    direction = math.cos(math.radians(30)) * side + math.sin(math.radians(30)) * up
    distance = 0.8 * radius / math.sin(0.5 * fov_y)
    return centre + distance * direction, centre


# ---- the fields --------------------------------------------------------------------------

class RunFields:
    """A run's stage-1 field and, where there is one, its stylized field, each with the run's
    own sampler (``TrainedField.sampler``, built once), rendered to 8-bit frames; the guided
    stylization of stage 1 redone at another lambda (:meth:`restylize`) replaces the stylized one."""

    def __init__(self, stage1: TrainedField, stylized: TrainedField | None = None, device=None,
                 stylize_res: int | None = None):
        self.device = stage1.device if device is None else torch.device(device)
        self.stage1 = stage1
        self.stylize_res = stylize_res
        self._fields = {STAGE1: stage1}
        self._samplers = {STAGE1: stage1.sampler(self.device)}
        self._lattice = None  # (res, stage 1's density lattice), kept between restylizations
        self._prepared = None  # guided.PreparedSurface of that lattice: all but lambda, kept too
        self._lock = threading.Lock()  # guards the swap of the stylized field
        if stylized is not None:
            self._set_stylized(stylized)

    @classmethod
    def from_run(cls, run, stylized=None, device=None, stylize_res: int | None = None) -> "RunFields":
        """The fields of a run folder: stage 1 from RUN/stage1.pt (else RUN/checkpoint.pt, a
        stage-1 run); the stylized field from ``stylized``, else from RUN/checkpoint.pt when
        that is a stage-2 checkpoint beside RUN/stage1.pt (a stylization, or the field itself
        fine-tuned by ``--stage2 original``). On ``device`` (None: CUDA where there is one)."""
        device = resolve_device("auto") if device is None else torch.device(device)
        run = Path(run)
        if not run.is_dir():
            raise checks.UserError(f"run folder {run} does not exist")
        path = run / STAGE1_CHECKPOINT
        if not path.is_file():
            path = run / CHECKPOINT
        if not path.is_file():
            raise checks.UserError(f"{run} has no {STAGE1_CHECKPOINT} or {CHECKPOINT}: not a run folder")
        state = load_checkpoint(path)
        stage1 = field_from_state({**state, "stylization": None}, device, source=path)
        styl = None
        if stylized:
            styl_state = load_checkpoint(Path(stylized))
            if styl_state.get("stylization") is None and int(styl_state.get("stage", 1)) < 2:
                raise checks.UserError(f"{stylized} is a stage-1 checkpoint: no stylization in it")
            styl = field_from_state(styl_state, device, source=stylized)
        elif path.name == STAGE1_CHECKPOINT and (run / CHECKPOINT).is_file():
            styl_state = load_checkpoint(run / CHECKPOINT)
            if styl_state.get("stylization") is not None or int(styl_state.get("stage", 1)) >= 2:
                styl = field_from_state(styl_state, device, source=run / CHECKPOINT)
        return cls(stage1, styl, device, stylize_res)

    def _set_stylized(self, trained: TrainedField):
        sampler = trained.sampler(self.device)
        with self._lock:
            self._fields[STYLIZED], self._samplers[STYLIZED] = trained, sampler

    @property
    def names(self) -> list[str]:
        with self._lock:
            return list(self._fields)

    @property
    def box(self):
        return self.stage1.box

    def field(self, which: str) -> TrainedField:
        with self._lock:
            return self._fields[which]

    def render(self, which: str, camera: Camera, res: int, cancelled=None, band_pixels: int = 8192):
        """(H, W, 3) uint8 frame of field ``which`` seen by ``camera`` at ``res`` pixels across
        its long side, rendered in bands of about ``band_pixels``; None if ``cancelled()``
        turned true between two bands."""
        with self._lock:
            trained, sampler = self._fields[which], self._samplers[which]
        c2w, K, H, W = camera.frame(res)
        rows = max(1, band_pixels // W)
        bands = []
        for top in range(0, H, rows):
            if cancelled is not None and cancelled():
                return None
            h = min(rows, H - top)
            band_K = K.clone()
            band_K[3] -= top  # the rows [top, top + h) of the frame: the same camera, cy - top
            out = render_image(trained.field, c2w, band_K, h, W, trained.box, sampler,
                               trained.render_background, device=self.device,
                               precision=trained.render_precision(self.device))
            bands.append(out.color.detach().cpu())
        return images.to_uint8(torch.cat(bands).numpy())

    # ---- the guided stylization at another lambda

    def guided_config(self, lam: float) -> guided.GuidedConfig:
        """The settings of the shown stylization (where it is a guided one), else the run's
        (``stylization.guided_config``), at lambda ``lam`` and the lattice ``stylize_res`` when
        one was given."""
        styl = self._fields.get(STYLIZED)
        recorded = styl.stylize_config if styl is not None and isinstance(styl.field, StylizedField) else None
        return stylization.recorded_guided_config(recorded, self.stage1.config, lam=float(lam),
                                                  res=self.stylize_res)

    def threshold(self, cfg: guided.GuidedConfig) -> float:
        styl = self._fields.get(STYLIZED)
        if styl is not None and isinstance(styl.field, StylizedField):
            return float(styl.field.profile.threshold)
        return cfg.threshold or extraction.default_threshold(self.box, self.stage1.config.samples)

    def restylize(self, lam: float, progress=None) -> dict:
        """Stylize stage 1 again by the guided method at lambda ``lam`` (the other settings:
        :meth:`guided_config`) and show the result as the stylized field; the summary of
        ``guided.guided_stylization``. ``progress(iteration, max_iterations)``."""
        checks.check_lambda(lam, "lambda")
        cfg = self.guided_config(lam)
        threshold = self.threshold(cfg)
        if self._lattice is None or self._lattice[0] != cfg.res:
            self._lattice = (cfg.res, extraction.density_lattice(self.stage1.field.sigma, self.box,
                                                                 cfg.res, device=self.device))
        if self._prepared is None or not self._prepared.fits(cfg, threshold):
            self._prepared = guided.prepare_surface(self._lattice[1], self.box, threshold, cfg)
        result = guided.guided_stylization(self.stage1.field, self.box, threshold, cfg, progress,
                                           lattice=self._lattice[1], prepared=self._prepared)
        field = result.field.to(self.device).eval()
        self._set_stylized(dataclasses.replace(self.stage1, field=field, stylize_config=cfg.to_dict()))
        return result.summary


# ---- when to render what -----------------------------------------------------------------

class FrameLoop:
    """One viewer's frames, rendered on a thread of their own: a moved camera (or another field)
    gets a frame at ``move_res`` at once; a camera at rest for ``rest_seconds`` gets one at
    ``rest_res``, abandoned if it moves again meanwhile. ``send(frame, rest)`` delivers a frame;
    ``frames`` counts those delivered, ``rest_frames`` those at ``rest_res``."""

    def __init__(self, fields: RunFields, send, move_res: int, rest_res: int,
                 rest_seconds: float = 0.25, which: str = STAGE1, render_lock=None):
        self.fields, self.send = fields, send
        self.move_res, self.rest_res, self.rest_seconds = move_res, rest_res, rest_seconds
        self.which = which
        self.frames = self.rest_frames = 0
        self.error = None  # the latest failed frame's error
        self.shown = None  # (field, at rest) of the latest frame delivered
        self.last_seconds = {"move": None, "rest": None}  # the latest frame's render time of each
        self._render_lock = render_lock or threading.Lock()  # one frame at a time on the device
        self._cond = threading.Condition()
        self._camera = None
        self._version = 0  # bumped by every change of camera or field
        self._changed_at = 0.0
        self._running = True
        self._thread = threading.Thread(target=self._run, daemon=True, name="picawarp-view-frames")
        self._thread.start()

    def update(self, camera: Camera | None = None, which: str | None = None):
        """A new camera, or another field to show (None: keep)."""
        with self._cond:
            if camera is not None:
                self._camera = camera
            if which is not None:
                self.which = which
            self._version += 1
            self._changed_at = time.monotonic()
            self._cond.notify()

    def stop(self):
        with self._cond:
            self._running = False
            self._cond.notify()
        self._thread.join(timeout=5)

    def _stale(self, version: int) -> bool:
        return not self._running or self._version != version

    def _next(self, sent: int, rested: int):
        """(camera, field, version, at rest) of the next frame, once there is one to render;
        None once stopped. ``sent``/``rested``: the versions last sent at all / at rest."""
        with self._cond:
            while True:
                if not self._running:
                    return None
                if self._camera is None or rested == self._version:
                    self._cond.wait()
                    continue
                if sent != self._version:
                    rest = self.move_res >= self.rest_res
                    break
                remaining = self._changed_at + self.rest_seconds - time.monotonic()
                if remaining <= 0:
                    rest = True
                    break
                self._cond.wait(remaining)
            return self._camera, self.which, self._version, rest

    def _run(self):
        sent = rested = -1
        while (task := self._next(sent, rested)) is not None:
            camera, which, version, rest = task
            try:
                with self._render_lock:
                    t0 = time.perf_counter()
                    frame = self.fields.render(which, camera, self.rest_res if rest else self.move_res,
                                               cancelled=lambda: self._stale(version))
                    seconds = time.perf_counter() - t0
                if frame is None:
                    continue
                self.last_seconds["rest" if rest else "move"] = seconds
                self.send(frame, rest)
                self.shown = (which, rest)
            except Exception as e:  # this camera's frame failed: said once, the next change retried
                message = f"{type(e).__name__}: {e}"
                print(f"viewer: a frame failed: {message}", file=sys.stderr)
                self.error = message
                sent = rested = version
                continue
            self.frames += 1
            sent = version
            if rest:
                rested = version
                self.rest_frames += 1
