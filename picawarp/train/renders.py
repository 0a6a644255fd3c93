"""A run's fields rendered along a camera path into a video: which checkpoint is stage 1 and
which the stylization, the path's cameras (an orbit or a spiral about the scene, the test
cameras, or a nerfstudio ``camera_path.json``), the frames (fields side by side, each with its
own sampler) and the MP4 or GIF. ``python -m picawarp.render`` and :meth:`picawarp.Run.video`
are this module."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from picawarp import checks, files
from picawarp.data import cameras, captures, images, nerf_synthetic
from picawarp.progress import bar as progress_bar
from picawarp.train.checkpoint import (CHECKPOINT, STAGE1_CHECKPOINT, TrainedField,
                                       field_from_state, load_checkpoint, load_field, run_dataset)

STAGE1, STYLIZED = "stage1", "stylized"
PATHS = ("orbit", "spiral", "test")
DEFAULT_FRAMES = 120  # frames of an orbit or a spiral: 4 s at DEFAULT_FPS
DEFAULT_FPS = 30
SPIRAL_TURNS = 2
SPIRAL_SWING = math.radians(20)  # a spiral's elevation swings this far above and below the orbit's


def check_run(run) -> Path:
    run = Path(run)
    if not run.is_dir():
        raise checks.UserError(f"run folder {run} does not exist")
    if not (run / CHECKPOINT).is_file():
        raise checks.UserError(f"{run} has no {CHECKPOINT}: not a run folder (or its training "
                               "has not written a checkpoint yet)")
    return run


def run_fields(run, which=None, checkpoint=None, device="cpu") -> dict[str, TrainedField]:
    """The fields of ``run`` by name, ``which`` a list of :data:`STAGE1` and :data:`STYLIZED`
    (None: the run's final field, under the name of what it is). The stylized field is
    ``checkpoint`` (default RUN/checkpoint.pt; e.g. RUN/stylized/checkpoint.pt of
    ``python -m picawarp.stylize``); stage 1 is RUN/stage1.pt, or RUN/checkpoint.pt of a run
    that never left stage 1 (also when ``checkpoint`` is a stylization of it)."""
    run = check_run(run)
    final = Path(checkpoint) if checkpoint else run / CHECKPOINT
    state = load_checkpoint(final)
    stylized = _stage(state) == 2
    if which is None:
        which = [STYLIZED if stylized else STAGE1]
    out = {}
    for name in which:
        if name == STYLIZED:
            if not stylized:
                raise checks.UserError(f"{final} is a stage-1 field: the run has no stylized field "
                                       "to render (render stage 1, or stylize it first)")
            out[name] = field_from_state(state, device, source=final)
        elif name == STAGE1:
            if (run / STAGE1_CHECKPOINT).is_file():
                out[name] = load_field(run / STAGE1_CHECKPOINT, device)
            elif not stylized:
                out[name] = field_from_state(state, device, source=final)
            elif final != run / CHECKPOINT and _stage(load_checkpoint(run / CHECKPOINT)) == 1:
                out[name] = load_field(run / CHECKPOINT, device)  # a stage-1 run, stylized apart
            else:
                raise checks.UserError(f"{run} has no {STAGE1_CHECKPOINT}: no stage-1 field to render")
        else:
            raise checks.UserError(f"unknown field {name!r}: {STAGE1} or {STYLIZED}")
    return out


def _stage(state) -> int:
    return int(state.get("stage", 1)) if isinstance(state, dict) else 1


def run_cameras(run, trained: TrainedField, split: str) -> cameras.CameraPath:
    """The cameras of a split of the run's dataset (at the size the run trained on)."""
    root = run_dataset(run, trained.config)
    if root is None:
        raise checks.UserError(f"run {run} has no dataset ({Path(run) / 'dataset'} or its --data "
                               f"folder): its {split} cameras are unknown")
    cfg = trained.config
    if captures.is_capture(root):  # its poses normalized into the scene box, as it trained
        s = captures.load_split(root, split, downscale=cfg.downscale, object_box=cfg.capture_box,
                                background_model=cfg.background_model)
        return cameras.CameraPath(s.c2w.double().numpy(), s.intrinsics.double().numpy(), s.H, s.W)
    return nerf_synthetic.load_cameras(root, split, cfg.downscale)


def run_viewpoints(run, trained: TrainedField) -> np.ndarray | None:
    """(N, 3) positions of the run's training cameras in scene coordinates (where a cavity of
    the solid is seen from, ``geometry.extraction``); None when its dataset is gone."""
    if run_dataset(run, trained.config) is None:
        return None
    return cameras.camera_positions(run_cameras(run, trained, "train").c2w)


def box_center(trained: TrainedField) -> np.ndarray:
    lo, hi = np.asarray(trained.box, np.float64)
    return 0.5 * (lo + hi)


def camera_path(run, trained: TrainedField, path: str = "orbit", frames: int = None,
                up=(0.0, 0.0, 1.0), center=None, radius: float = None, elevation: float = None,
                width: int = None) -> cameras.CameraPath:
    """The cameras of ``path``: ``orbit`` or ``spiral`` (:mod:`picawarp.data.cameras`) about
    ``center`` (default the scene box's centre) with axis ``up``, at ``radius`` and
    ``elevation`` (degrees; defaults: the training cameras' mean distance and elevation, the
    latter clamped to 20-35 degrees above the horizon), ``frames`` of them, with the first
    training camera's intrinsics; ``test``: the run's test cameras (the first ``frames``);
    else a nerfstudio camera_path.json, in the run's scene coordinates (those of its cameras).
    ``width``: images that many pixels wide (the height keeps the aspect). Sizes past what can
    be rendered (frames, pixels, memory) are refused before any work."""
    if frames is not None:
        checks.check_frames(frames, "--frames")
    if width is not None:
        checks.check_image_size(1, width, "--res")
    if path in ("orbit", "spiral"):
        train = run_cameras(run, trained, "train")
        center = box_center(trained) if center is None else np.asarray(center, np.float64)
        mean_radius, mean_elevation = cameras.orbit_of(train.c2w, center, up)
        radius = mean_radius if radius is None else radius
        elevation = (cameras.turntable_elevation(mean_elevation) if elevation is None
                     else math.radians(elevation))
        n = frames or DEFAULT_FRAMES
        spiral = path == "spiral"
        c2w = cameras.orbit_path(n, center, up, radius, elevation,
                                 turns=SPIRAL_TURNS if spiral else 1,
                                 swing=SPIRAL_SWING if spiral else 0.0)
        result = cameras.CameraPath(c2w, np.repeat(train.intrinsics[:1], n, axis=0), train.height,
                                    train.width)
    elif path == "test":
        result = run_cameras(run, trained, "test")
        result = result.first(frames) if frames else result
    else:
        file = Path(path)
        if file.suffix.lower() != ".json":
            raise checks.UserError(f"camera path {path!r}: not {', '.join(PATHS)} or a nerfstudio "
                                   "camera_path.json file")
        if frames:
            raise checks.UserError(f"{path} has its own frames: leave out --frames")
        result = cameras.read_camera_path(file)
    result = result.resized(width) if width else result
    checks.check_image_size(result.height, result.width, "--res")
    return result


def render_frames(fields: list[TrainedField], path: cameras.CameraPath, device=None,
                  progress: bool = True):
    """The frames (uint8, H x W x 3; several fields side by side, 2 px apart) of ``fields``
    along ``path``, each field with its own sampler, one frame at a time, on ``device`` (None:
    each field's own)."""
    samplers = [f.sampler(device) for f in fields]
    for i in progress_bar(range(len(path)), desc="render", unit="frame", enabled=progress):
        panels = [f.render(path.c2w[i], path.intrinsics[i], path.height, path.width, s,
                           device).color.cpu().numpy() for f, s in zip(fields, samplers)]
        yield images.side_by_side(*panels) if len(panels) > 1 else images.to_uint8(panels[0])


def output_path(out, overwrite: bool) -> Path:
    """The video file to write for ``out`` (.mp4, or .gif; an MP4 where no ffmpeg is installed
    becomes the GIF beside it), refused if it exists without ``overwrite``, checked writable."""
    out = Path(out)
    if out.suffix.lower() not in images.VIDEO_FORMATS:
        raise checks.UserError(f"{out}: unknown video format {out.suffix!r}; use .mp4 or .gif")
    out = images.video_path(out)
    if out.is_dir():
        raise checks.UserError(f"{out} is a folder")
    if out.exists() and not overwrite:
        raise checks.UserError(f"{out} exists; choose another output or pass --overwrite")
    files.check_writable(out)
    return out


def render_video(fields: list[TrainedField], path: cameras.CameraPath, out, fps: float = None,
                 device=None, overwrite: bool = False, progress: bool = True) -> Path:
    """Render ``fields`` along ``path`` into the video ``out`` (:func:`output_path`) at
    ``fps`` (default: the path's own, else :data:`DEFAULT_FPS`); returns the file written."""
    out = output_path(out, overwrite)
    fps = fps or path.fps or DEFAULT_FPS
    return images.write_video(out, render_frames(fields, path, device, progress), fps)
