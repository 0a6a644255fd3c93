"""Run folders and checkpoints: what a command needs to render, extract, stylize or resume a
run. Checkpoints are read as data only (tensors, numbers, strings, lists, dicts)."""

from __future__ import annotations

import json
import math
import pickle
from dataclasses import dataclass
from pathlib import Path

import torch

from picawarp import checks
from picawarp.data import captures, nerf_synthetic
from picawarp.nerf.background import background_from_state
from picawarp.nerf.field import bf16_is_fast
from picawarp.nerf.fields import build_field
from picawarp.nerf.render import OccupancySampler, RenderOutput, background_color, render_image
from picawarp.stylize.deformed import DeformedField, StylizedField, deformed_from_state
from picawarp.train.config import TrainConfig
from picawarp.train.sampling import make_grid, make_sampler
from picawarp.warp_ops import bridge

CHECKPOINT = "checkpoint.pt"  # a run's latest state: RUN/checkpoint.pt
STAGE1_CHECKPOINT = "stage1.pt"  # the field at the end of stage 1, kept by a two-stage run


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device(bridge.best_device())
    if name == "cuda" and not bridge.cuda_available():
        raise checks.UserError("--device cuda: no CUDA device is visible to both torch and Warp")
    return torch.device(name)


def load_checkpoint(path: Path) -> dict:
    """A checkpoint's contents, read as data only (``weights_only``): tensors, numbers, strings,
    lists and dicts. A file that holds anything else is refused, since unpickling it could run
    code; checkpoints are files people share."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise checks.UserError(f"checkpoint {path} does not exist") from None
    except pickle.UnpicklingError:
        raise checks.UserError(f"checkpoint {path} holds objects other than tensors and plain data: "
                            "refused, since loading it could run code") from None
    except Exception as e:  # a truncated or foreign file
        first = str(e).strip().splitlines()[0] if str(e).strip() else ""
        raise checks.UserError(f"checkpoint {path} cannot be read: {type(e).__name__}: {first}") from None


STYLIZED_GRID = 128  # occupancy cells per axis of a stylized field's sampler


@dataclass
class TrainedField:
    """A trained field with what is needed to use it: its scene box and its run's configuration."""

    field: torch.nn.Module  # a field of nerf.fields, or a DeformedField (same calls: .sigma(x), field(x, d))
    box: tuple  # ((lo_x, lo_y, lo_z), (hi_x, hi_y, hi_z))
    config: TrainConfig
    step: int
    occupancy: dict | None = None  # the occupancy grid's state, where the run kept one
    stylize_config: dict | None = None  # the settings of the stylization the field is, if one
    background: torch.nn.Module | None = None  # the run's background model (stage 1's), if one

    @property
    def render_background(self):
        """What renders put behind the box: the background model (a stylized field keeps stage
        1's), else the run's --background colour."""
        if self.background is not None:
            return self.background
        return background_color(self.config.background)

    @property
    def device(self) -> torch.device:
        """Where the field's weights are (``load_field``'s device)."""
        return bridge.device_of(self.field)

    def render_precision(self, device) -> str:
        """The arithmetic its renders use on ``device``: bf16 for a field trained in bf16 where
        bfloat16 is fast there, else fp32."""
        return "bf16" if self.config.precision == "bf16" and bf16_is_fast(torch.device(device)) else "fp32"

    def sampler(self, device=None):
        """The sampler the run renders its test views with, so that every PSNR of a run comes
        from one renderer: the occupancy grid of a stage-1 field trained with it (rebuilt from
        the checkpoint); for a guided stylization, the stylized field's own grid
        (``StylizedField.occupancy_grid``) at a step no longer than its surface's width; else
        stratified bins (a learnt deformation: the grid knows the stage-1 shape only; a
        checkpoint that did not record its marching step). On ``device`` (None: the field's)."""
        cfg = self.config
        device = self.device if device is None else torch.device(device)
        if isinstance(self.field, StylizedField):
            diagonal = math.dist(self.box[0], self.box[1])
            step = min(diagonal / (cfg.march_steps or 128), self.field.profile.width)
            grid = self.field.occupancy_grid(STYLIZED_GRID, step, device)
            return OccupancySampler(grid, self.field.sigma, cfg.early_stop or 1e-4)
        grid = None
        if (self.occupancy is not None and cfg.sampler == "occupancy" and cfg.march_steps
                and cfg.early_stop is not None and not isinstance(self.field, DeformedField)):
            grid = make_grid(cfg, self.box, device, state=self.occupancy)
        return make_sampler(cfg, self.field.sigma, grid)

    def render(self, c2w, intrinsics, height: int, width: int, sampler=None,
               device=None, pixels=None) -> RenderOutput:
        """The image (height, width) of the camera ``c2w`` (4, 4) with ``intrinsics`` (fx, fy,
        cx, cy) in pixels, rendered with ``sampler`` (default: :meth:`sampler`, built anew: pass
        it in to render many images) on the run's background; ``pixels``: each pixel's ray
        through these pinhole pixels instead of its centre (a distorted lens,
        ``data.distortion.ray_pixels``). On ``device`` (None: the field's)."""
        device = self.device if device is None else torch.device(device)
        sampler = sampler if sampler is not None else self.sampler(device)
        return render_image(self.field, torch.as_tensor(c2w, dtype=torch.float32),
                            torch.as_tensor(intrinsics, dtype=torch.float32), height, width,
                            self.box, sampler, self.render_background,
                            device=device, pixels=pixels, precision=self.render_precision(device))

    def render_view(self, views, i: int = None, c2w=None, sampler=None) -> RenderOutput:
        """View i of ``views`` (``picawarp.train.trainer.Views``) as its photo was taken (its
        lens distortion too), or, with ``c2w``, a pinhole camera of view i's intrinsics (view
        0's without i) at that pose; ``sampler`` as in :meth:`render`."""
        pixels = views.ray_pixels(i) if c2w is None and i is not None else None
        c2w = views.c2w[i] if c2w is None else c2w
        return self.render(c2w, views.intrinsics[0 if i is None else i], views.height,
                           views.width, sampler, pixels=pixels)


def load_field(path, device="cpu") -> TrainedField:
    """The field of a checkpoint (``RUN/checkpoint.pt`` or any ``*.pt`` the trainer wrote), in eval mode."""
    return field_from_state(load_checkpoint(Path(path)), device, source=path)


def field_from_state(state: dict, device="cpu", source="the checkpoint") -> TrainedField:
    """:func:`load_field` of a checkpoint already read (``source`` names it in errors): a
    malformed one (keys missing, sizes or settings that don't fit) is a one-line UserError."""
    if not isinstance(state, dict) or "field" not in state or "field_config" not in state:
        raise checks.UserError(f"{source} is not a picawarp checkpoint (no field in it)")
    try:
        return _field_from_state(state, device)
    except (KeyError, TypeError, ValueError, RuntimeError, AttributeError, IndexError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else ""
        raise checks.UserError(f"{source} is a malformed checkpoint: {type(e).__name__}: {first[:200]}") from None


def _field_from_state(state: dict, device) -> TrainedField:
    field = build_field(state["field_config"])
    field.load_state_dict(state["field"])
    box = tuple(tuple(float(v) for v in corner) for corner in state["box"])
    stylization = state.get("stylization")
    if stylization is not None:  # stage 2 by guided or deform: the frozen field seen through
        field = deformed_from_state(stylization, field)  # x -> x + D(x)
    field.to(device).eval()
    background = background_from_state(state.get("background"), device)
    return TrainedField(field, box, TrainConfig.from_dict(state["config"]), int(state["step"]),
                        occupancy=state.get("occupancy"), background=background,
                        stylize_config=None if stylization is None else dict(stylization["stylize_config"]))


def run_dataset(run, config) -> Path | None:
    """The dataset a run trained on: its --data (a NeRF-synthetic folder or a capture), else
    RUN/dataset; None if absent."""
    root = Path(config.data) if config.data else Path(run) / "dataset"
    if not config.data:
        return root if (root / "transforms_train.json").is_file() else None
    try:
        captures.dataset_format(root)
    except checks.UserError:
        return None
    return root


CAPTURE_RECORD = "capture.json"  # written by the run (picawarp.train.run.record_capture)


def run_normalization(run, config) -> dict | None:
    """The run's ``picawarp_normalization`` ({"scale", "offset"}: x_scene = s (x - offset)),
    None for a dataset without one: a capture's (RUN/capture.json, else worked out again from
    the capture), or a NeRF-synthetic folder's own record."""
    record = Path(run) / CAPTURE_RECORD
    if record.is_file():
        try:
            meta = json.loads(record.read_text(encoding="utf-8"))
        except (OSError, ValueError, RecursionError) as e:
            raise checks.UserError(f"{record}: cannot read ({e})") from None
        return nerf_synthetic.read_normalization(meta if isinstance(meta, dict) else {}, record)
    root = run_dataset(run, config)
    if root is None:
        return None
    if captures.is_capture(root):
        capture = captures.read_capture(root, config.downscale)
        return captures.capture_normalization(capture, config.capture_box,
                                              config.background_model)[0]
    path = root / "transforms_train.json"
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError) as e:
        raise checks.UserError(f"{path}: cannot read ({e})") from None
    return nerf_synthetic.read_normalization(meta if isinstance(meta, dict) else {}, path)
