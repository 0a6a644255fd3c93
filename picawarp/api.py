"""picawarp from Python: ``picawarp.train(config) -> Run`` and ``picawarp.load(run_dir) -> Run``.

    import picawarp

    run = picawarp.train({"iters": 300, "stage2": "off"}, out="runs/api")
    image = run.render(0)                 # test camera 0: (H, W, 3) floats in [0, 1]
    mesh = run.extract(res=128)           # a trimesh.Trimesh in the dataset's world coordinates
    cubic = run.stylize(lambda_=1.0)      # the stage-1 field stylized (into RUN/stylized/)
    cubic.video("cubic.mp4", path="orbit", compare=True)
    print(run.metrics["test_psnr"], cubic.metrics["cubeness_after"])

A :class:`Run` is a run folder (what ``python -m picawarp.train`` writes); it does what the
commands do, through the same code (``picawarp.train.*``). Errors are exceptions:
:class:`picawarp.UserError` for bad input (a one-line message), :class:`picawarp.TrainingError`
for a run that cannot go on.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

import picawarp.train.config as config
import picawarp.train.renders as renders
import picawarp.train.restylize as restylize
import picawarp.train.run as run_module
from picawarp.checks import UserError, check_image_size
from picawarp.data.cameras import CameraPath
from picawarp.train.checkpoint import CHECKPOINT, TrainedField, resolve_device, run_normalization
from picawarp.warp_ops import bridge


def _lists(value):
    """Tuples (and arrays) as lists, as the settings' checks expect JSON-like values."""
    if isinstance(value, (tuple, list, np.ndarray)):
        return [_lists(v) for v in value]
    return value


def _configuration(cfg) -> tuple[config.TrainConfig, set]:
    """(a TrainConfig, the names given) of a TrainConfig, a dict of settings, a JSON file or None."""
    if isinstance(cfg, config.TrainConfig):
        return dataclasses.replace(cfg), {f.name for f in dataclasses.fields(cfg)}
    if cfg is None:
        values = {}
    elif isinstance(cfg, dict):
        values = config.checked_settings({k: _lists(v) for k, v in cfg.items()}, "config")
    elif isinstance(cfg, (str, Path)):
        values = config.from_file(cfg)
    else:
        raise UserError(f"config must be a TrainConfig, a dict of settings or a JSON file, not "
                        f"{type(cfg).__name__}")
    return dataclasses.replace(config.TrainConfig(), **values), set(values)


def train(config=None, *, out=None, overwrite: bool = False, resume: bool = False,
          **settings) -> "Run":
    """Train a run (stage 1, the stylization of ``stage2``, the test renders, metrics.json,
    the report) and return it. ``config``: a :class:`picawarp.train.config.TrainConfig`, a dict
    of settings by name (any option of ``python -m picawarp.train``, or advanced setting), or a
    JSON file of them; ``settings``: more of them as keywords (they win). ``out``: the run
    folder (default the config's, ``runs/latest``), never replaced unless ``overwrite``;
    ``resume``: continue the run in ``out`` (``iters`` / ``stage2_iters`` may raise its steps)."""
    cfg, given = _configuration(config)
    if settings:
        extra = _settings(settings)
        cfg, given = dataclasses.replace(cfg, **extra), given | set(extra)
    if out is not None:
        cfg.out = str(out)
    bridge.init_warp()
    if resume:
        cfg, folder, state = run_module.resume_run(
            cfg.out, iters=cfg.iters if "iters" in given else None,
            stage2_iters=cfg.stage2_iters if "stage2_iters" in given else None,
            tensorboard=cfg.tensorboard if "tensorboard" in given else None)
        init = None
    else:
        folder, init = run_module.new_run(cfg, overwrite=overwrite, iters_given="iters" in given)
        state = None
    run_module.train(cfg, folder, state, init)
    return Run(folder)


def _settings(settings: dict) -> dict:
    """Keyword settings, checked as the command line's."""
    return config.checked_settings({k: _lists(v) for k, v in settings.items()}, "settings")


def load(run_dir, checkpoint=None, device: str = "auto") -> "Run":
    """The run in folder ``run_dir`` (``checkpoint``: another final field, e.g. a
    stylization's ``RUN/stylized/checkpoint.pt``), its fields on ``device`` (auto, cpu or
    cuda; auto: CUDA where there is one)."""
    return Run(run_dir, checkpoint, device)


class Run:
    """A trained run: its fields (stage 1, and the stylized one after two stages), cameras,
    metrics; renders, videos, meshes and stylizations of it."""

    def __init__(self, path, checkpoint=None, device: str = "auto"):
        self.path = renders.check_run(path)
        self.checkpoint = Path(checkpoint) if checkpoint else self.path / CHECKPOINT
        if not self.checkpoint.is_file():
            raise UserError(f"checkpoint {self.checkpoint} does not exist")
        self.device = resolve_device(device)
        self._fields: dict[str | None, TrainedField] = {}

    def __repr__(self) -> str:
        return f"picawarp.Run({str(self.path)!r}, checkpoint={str(self.checkpoint)!r})"

    # ---- what the run holds -------------------------------------------------------------
    def field(self, which: str = None) -> TrainedField:
        """The run's final field (``which`` None), or ``"stage1"`` or ``"stylized"``."""
        if which not in self._fields:
            bridge.init_warp()
            self._fields[which] = next(iter(renders.run_fields(
                self.path, None if which is None else [which], self.checkpoint, self.device).values()))
        return self._fields[which]

    @property
    def config(self) -> config.TrainConfig:
        """The configuration the run trained with (resolved)."""
        return self.field().config

    @property
    def metrics(self) -> dict:
        """metrics.json beside the checkpoint (the run's; a stylization's own), {} if none."""
        path = self.checkpoint.parent / "metrics.json"
        if not path.is_file():
            return {}
        try:
            return json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as e:
            raise UserError(f"{path}: cannot read ({e})") from None

    def cameras(self, split: str = "test") -> CameraPath:
        """The cameras of a split of the run's dataset ("train", "val" or "test")."""
        return renders.run_cameras(self.path, self.field(), split)

    # ---- pictures -----------------------------------------------------------------------
    def render(self, camera=0, *, c2w=None, intrinsics=None, height: int = None,
               width: int = None, which: str = None, depth: bool = False):
        """An image of the field (``which``: see :meth:`field`) with the run's own sampler:
        (H, W, 3) float32 in [0, 1] on the run's background; with ``depth`` also the
        expected depth (H, W) and opacity (H, W).

        The camera: test camera ``camera`` (an index), or a pose ``c2w`` (4x4 camera-to-world,
        OpenGL axes) with ``intrinsics`` (fx, fy, cx, cy in pixels of ``height`` x ``width``
        images; default: test camera 0's). ``width`` alone rescales the camera's image."""
        trained = self.field(which)
        index = 0
        if c2w is None:
            test = self.cameras("test")
            if isinstance(camera, bool) or not isinstance(camera, (int, np.integer)) \
                    or not 0 <= camera < len(test):
                raise UserError(f"camera {camera!r}: the run has test cameras 0 to {len(test) - 1}")
            c2w, index = test.c2w[camera], int(camera)
        c2w = np.asarray(c2w, np.float64)
        if c2w.shape != (4, 4) or not np.all(np.isfinite(c2w)):
            raise UserError(f"c2w must be a finite 4x4 camera-to-world matrix, not shape {c2w.shape}")
        if intrinsics is None:  # test camera `index`'s, for its image size or `width`
            test = self.cameras("test")
            cams = CameraPath(c2w[None], test.intrinsics[index:index + 1], test.height, test.width)
            cams = cams.resized(width) if width else cams
            intrinsics, height, width = cams.intrinsics[0], cams.height, cams.width
        elif height is None or width is None:
            raise UserError("give height and width with intrinsics (the image they refer to)")
        check_image_size(height, width, "height and width")
        intrinsics = np.asarray(intrinsics, np.float64)
        if intrinsics.shape != (4,) or not np.all(np.isfinite(intrinsics)) or not np.all(intrinsics[:2] > 0):
            raise UserError(f"intrinsics must be 4 finite numbers fx, fy, cx, cy (fx, fy > 0), not "
                            f"{intrinsics.tolist()}")
        out = trained.render(c2w, intrinsics, int(height), int(width), device=self.device)
        color = out.color.cpu().numpy()
        if depth:
            return color, out.depth.cpu().numpy(), out.opacity.cpu().numpy()
        return color

    def video(self, out, path: str = "orbit", *, frames: int = None, fps: float = None,
              width: int = None, compare: bool = False, which: str = None,
              overwrite: bool = False, progress: bool = True, **orbit) -> Path:
        """A video (MP4, or GIF by the extension or without ffmpeg) of the field along
        ``path`` (orbit, spiral, test, or a nerfstudio camera_path.json), as
        ``python -m picawarp.render`` makes it; ``compare``: stage 1 | stylized side by side;
        ``orbit``: ``up``, ``center``, ``radius``, ``elevation`` (degrees). Returns the file."""
        names = [renders.STAGE1, renders.STYLIZED] if compare else [which]
        fields = [self.field(n) for n in names]
        cams = renders.camera_path(self.path, fields[0], path, frames, width=width, **orbit)
        return renders.render_video(fields, cams, out, fps, self.device, overwrite, progress)

    # ---- geometry -----------------------------------------------------------------------
    def extract(self, res: int = 256, threshold: float = None, *, colors: bool = False,
                largest: bool = False, cavities: bool = False, which: str = None, out=None,
                overwrite: bool = False, progress: bool = False):
        """The field's surface (marching cubes at ``threshold``, default ln 2 / delta) as a
        trimesh.Trimesh in the dataset's world coordinates, as ``python -m picawarp.extract``
        makes it (``cavities``: keep the surfaces of the bubbles inside solids, which are
        filled by default); ``out``: also written there (.ply, .obj, .glb)."""
        from picawarp.geometry import extraction
        from picawarp.progress import bar as progress_bar

        if res < 2:
            raise UserError(f"res {res}: need at least 2 nodes per axis")
        extraction.check_lattice_res(res)
        if out is not None:
            out = Path(out)
            if out.suffix.lower().lstrip(".") not in extraction.MESH_FORMATS:
                raise UserError(f"{out}: unknown mesh format {out.suffix!r}; use .ply, .obj or .glb")
            if out.exists() and not overwrite:
                raise UserError(f"{out} exists; choose another file or pass overwrite=True")
        trained = self.field(which)
        normalization = run_normalization(self.path, trained.config)
        with progress_bar(total=extraction.lattice_chunks(res), desc="density", unit="chunk",
                          enabled=progress) as bar:
            result = extraction.extract_trained(trained, res, threshold, colors=colors,
                                                largest=largest, cavities=cavities,
                                                viewpoints=renders.run_viewpoints(self.path, trained),
                                                normalization=normalization,
                                                device=self.device, progress=bar.update)
        if out is not None:
            extraction.export_mesh(result.mesh, out)
        return result.mesh

    def stylize(self, lambda_: float = None, *, method: str = "guided", regions=None, pins=None,
                rotation=None, res: int = None, iters: int = None, out=None,
                overwrite: bool = False) -> "Run":
        """The run's stage-1 field stylized again (``python -m picawarp.stylize``): Liu &
        Jacobson's ``lambda_`` (``regions`` [x0, y0, z0, x1, y1, z1, lambda] and ``pins``
        [x0, .., z1] boxes, ``rotation`` in degrees), or ``method="deform"``; each setting left
        None is the run's own. Written to ``out`` (default RUN/stylized/, replaced only with
        ``overwrite``). Returns the run with that field as its final one (its ``metrics``: the
        stylization's)."""
        bridge.init_warp()
        folder, _ = restylize.stylize_run(self.path, None, method, lambda_, regions, pins,
                                          rotation, res, iters, out, overwrite, self.device)
        return Run(self.path, folder / CHECKPOINT, str(self.device.type))
