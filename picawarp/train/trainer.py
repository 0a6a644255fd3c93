"""Vanilla NeRF training, read top to bottom: data on the device, batches of rays from all
training images, the Warp renderer, Adam with a decaying learning rate, atomic checkpoints.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import torch

from picawarp import checks, files
from picawarp.nerf.field import (FieldConfig, RadianceField, compute_precision, initial_density,
                                 resolve_precision)
from picawarp.nerf.graphs import GraphedField, compile_available
from picawarp.nerf.occupancy import OccupancyConfig, OccupancyGrid
from picawarp.nerf.planner import BatchPlanner
from picawarp.nerf.render import (OccupancySampler, StratifiedSampler, background_color,
                                  render_image, render_rays)
from picawarp.stylize.deformed import deformation_state, deformed_from_state
from picawarp.stylize.guided import GuidedConfig, run_guided_stage2
from picawarp.stylize.learned import StylizeConfig, run_stage2
from picawarp.stylize.pica import CubenessConfig, cubeness_loss_backward
from picawarp.train.checkpoint import TrainedField
from picawarp.train.config import TrainConfig
from picawarp.warp_ops import ops


class NonFiniteLoss(RuntimeError):
    pass


class EmptyField(RuntimeError):
    """Training settled into the empty field: no ray of a window of batches met any density."""


# A window of batches whose rays average below this opacity saw an empty field: every colour
# is the background, and (with ReLU or a float32 softplus far below zero) no gradient reaches
# the density again. A trained field, even of an object a hundredth of the image, is far above.
EMPTY_OPACITY = 1e-5

# For the first steps of stage 1, at least this share of each batch's rays shows the object
# (pixels with alpha > 0), as NeRF's "precrop" draws its first batches from the images' centres,
# but wherever the object is. An object seen by a few pixels of each image on a plain
# background otherwise gets a ray or two of a batch, and the hundreds of background rays say
# "less density" everywhere at once, object included, until the field is empty for good.
FOREGROUND_SHARE = 0.25
FOREGROUND_STEPS = 256


@dataclass
class Views:
    """One split on the training device."""

    images: torch.Tensor  # (N, H, W, 3) composited on the background
    c2w: torch.Tensor  # (N, 4, 4)
    intrinsics: torch.Tensor  # (N, 4) fx, fy, cx, cy
    height: int
    width: int
    alpha: torch.Tensor = None  # (N, H, W) the images' opacity, where they have one

    def __len__(self):
        return self.images.shape[0]


def make_field(cfg: TrainConfig, box) -> RadianceField:
    scale = float(max(abs(v) for corner in box for v in corner))
    fc = FieldConfig(width=cfg.width, depth=cfg.depth, pos_freqs=cfg.pos_freqs,
                     dir_freqs=cfg.dir_freqs, density_activation=cfg.density_activation,
                     scene_scale=scale, initial_sigma=initial_density(math.dist(box[0], box[1])))
    return RadianceField(fc)


def learning_rate(cfg: TrainConfig, step: int, progress: float, start: float,
                  warmup: int = None) -> float:
    """Linear warm-up over the first steps, then exponential decay from ``start`` to
    --lr-final as the stage's ``progress`` (0 -> 1: steps, or seconds of a budget) goes on."""
    warmup = cfg.warmup if warmup is None else warmup
    decay = start * (min(cfg.lr_final, start) / start) ** min(1.0, max(0.0, progress))
    if step < warmup:
        return decay * (step + 1) / warmup
    return decay


def march_steps(cfg: TrainConfig, image_size: int) -> int:
    """--march-steps, or (0) the image size within 128..1024: a step about a pixel's footprint
    at the object (nerfacc marches 800x800 Blender scenes in ~1000 steps). Twice as many steps
    cost twice the samples a ray and bought nothing (H100, bunny 400x400: 38.17 dB after 40 s
    with 800 steps, 38.33 dB with 400; 30 dB at 6.0 / 5.0 s against 4.5 / 4.5 s)."""
    return cfg.march_steps or min(max(image_size, 128), 1024)


def min_transmittance(cfg: TrainConfig, device: torch.device) -> float:
    """--early-stop, or (None) 1e-2 on CUDA and 1e-4 on the CPU. A batch holds a fixed number of
    kept samples, so stopping rays sooner puts more rays in it. On an H100 (bunny 400x400, 2^18
    samples) 1e-2 reached 30 dB in 352-456 steps against 400-521, never later; on the 2-core CPU
    (8192 samples) its marched buffers grew more than the steps shrank (29.10 dB against 29.65
    at 40 s of the default run)."""
    if cfg.early_stop is not None:
        return cfg.early_stop
    return 1e-2 if device.type == "cuda" else 1e-4


def early_stop_prefix(cfg: TrainConfig, device: torch.device) -> float:
    """--early-stop-prefix, or (None) 2 on CUDA and 0 on the CPU. On an H200 the density pass of
    early termination was a quarter of a step (2.0 of 8.2 ms profiled, over 2.4 marched samples
    for each kept one), and on a trained bunny field at the GPU's settings a prefix of 2x the
    kept samples cut the work on samples by 30% (benchmarks/early_stop_prefix.py; not yet timed
    on a GPU). On the 2-core CPU early termination seldom runs and drops little: the default run
    reached 30 dB in 849 steps without a prefix and 907 with it (140 and 160 s, within this
    machine's spread)."""
    if cfg.early_stop_prefix is not None:
        return cfg.early_stop_prefix
    return 2.0 if device.type == "cuda" else 0.0


def early_stop_from(cfg: TrainConfig, device: torch.device) -> str:
    """--early-stop-from, or (None) the grid on the CPU and the field on CUDA. On the 2-core
    CPU's default run the grid's stop reached 30 dB at 120 and 120 s (812, 785 steps) against
    140 and 170 s (859, 890) with the field's density pass. In the GPU's regime, counted on the
    CPU (steps_to_psnr.py, bunny 400x400, fp32, seed 0), it took 450 steps to 30 dB against 425,
    with no density pass (on an H200 a quarter of a step); not yet timed on a GPU."""
    if cfg.early_stop_from is not None:
        return cfg.early_stop_from
    return "field" if device.type == "cuda" else "grid"


def grid_update_every(cfg: TrainConfig) -> int:
    """--occ-update-every, or (0) instant-ngp's 16 steps. Also best on the 2-core CPU, whose
    batches are 32x smaller (fp32, built-in scene: 24.7 dB after 40 s of training, against 22.5
    every 8 steps, whose updates cost more than the fresher grid gains, and 23.1 every 32 and
    22.4 every 64, whose staler grid lets the field learn slower)."""
    return cfg.occ_update_every or OccupancyConfig.update_every


def make_grid(cfg: TrainConfig, box, device: torch.device, image_size: int) -> OccupancyGrid:
    """The occupancy grid of the occupancy sampler; its marching step is diagonal / march steps."""
    res = cfg.occ_res or (128 if device.type == "cuda" else 48)
    diagonal = math.dist(box[0], box[1])
    step = diagonal / march_steps(cfg, image_size)
    chunk = 1 << 18 if device.type == "cuda" else 1 << 16  # points per density pass of an update
    warmup = OccupancyConfig.warmup_steps if cfg.occ_warmup is None else cfg.occ_warmup
    grid_config = OccupancyConfig(resolution=res, eval_chunk=chunk, warmup_steps=warmup,
                                  update_every=grid_update_every(cfg))
    return OccupancyGrid(box, grid_config, step, device)


def batch_samples(cfg: TrainConfig, device: torch.device) -> int:
    """--batch-samples, or (0) 8192 on the CPU and 2^18 on CUDA (where a step costs about the
    same up to there: an H200 reached 30 dB in 6-8 s at 2^18 against 10 s at 2^16)."""
    return cfg.batch_samples or (1 << 18 if device.type == "cuda" else 8192)


def base_learning_rate(cfg: TrainConfig) -> float:
    """--lr, or (0) 6e-3 for the occupancy sampler and 2e-3 for stratified batches. Measured for
    the occupancy sampler: on an H200 at 2^18 samples, 30 dB after 6 s at 6e-3, 6-8.5 s at 4e-3,
    8 s at 2e-3; on the 2-core CPU at 8192 (fp32, built-in scene), 29.7 dB after 750-790
    steps at 6e-3, 750 at 8e-3, 920 at 4e-3, 1000 at 3e-3 and 1100 at 2e-3."""
    if cfg.lr:
        return cfg.lr
    return 6e-3 if cfg.sampler == "occupancy" else 2e-3


def make_planner(cfg: TrainConfig, device: torch.device, image_size: int) -> BatchPlanner:
    """Rays and sample buffers of the occupancy sampler for :func:`batch_samples` kept samples;
    a ray marches at most --march-steps + 1 samples."""
    buffers = (dict(multiple=8192, buckets_per_octave=4) if device.type == "cuda"  # few distinct
               else dict(multiple=1024))  # buffer sizes on CUDA: each is a CUDA graph to capture
    return BatchPlanner(batch_samples(cfg, device), march_steps(cfg, image_size) + 1, cfg.rays,
                        prefix_factor=early_stop_prefix(cfg, device),
                        density_pass=early_stop_from(cfg, device) == "field", **buffers)


def cubeness_config(cfg: TrainConfig, box) -> CubenessConfig:
    """The grid pass of stage 2; W defaults to the scene box's largest extent."""
    width = cfg.grid_width or 2.0 * max(abs(v) for corner in box for v in corner)
    return CubenessConfig(grid=cfg.grid, width=width, threshold=cfg.grad_threshold,
                          mode=cfg.grad_mode, fd_step=cfg.fd_step or None, chunk=cfg.grid_chunk,
                          seed=cfg.seed)


def psnr_from_mse(mse: float) -> float:
    return -10.0 * math.log10(max(mse, 1e-12))


class Trainer:
    def __init__(self, cfg: TrainConfig, train: Views, box, device: torch.device):
        self.cfg, self.train, self.device = cfg, train, device
        self.box = torch.tensor(box, dtype=torch.float32, device=device)
        self.background = background_color(cfg.background).to(device)
        torch.manual_seed(cfg.seed)
        self.field = make_field(cfg, box).to(device)
        self.precision = resolve_precision(cfg.precision, device)  # of stage-1 steps
        self.deformation = None  # the deform method's DeformedField, once stage 2 has made it
        self.base_lr = base_learning_rate(cfg)  # of stage 1
        self.optimizer = torch.optim.Adam(self.field.parameters(), lr=self.base_lr, eps=1e-15,
                                          betas=(0.9, cfg.adam_beta2),
                                          fused=True)  # one kernel for all weights (CPU too)
        self.generator = torch.Generator(device=device).manual_seed(cfg.seed)
        self.step = 0
        self.stage = 1
        self.stage_start = 0  # the step the current stage began at
        self.last_cubeness = None  # L_n of the last stage-2 step that applied it (a 0-dim tensor)
        self.stage_metrics = {}  # "stage1" / "stage2": test PSNR, L_n, steps, seconds at its end
        self.cubeness = cubeness_config(cfg, box)
        self.train_seconds = 0.0  # of optimization, kept across --resume
        self._samples_seen = 0  # an int, or a device tensor: counting needs no host sync
        self.rays_seen = 0
        self._opacity_sum = self._opacity_steps = 0  # batches' mean opacity, since last read
        # what a training step evaluates: the field, or its passes replayed as CUDA graphs
        graphs = cfg.cuda_graphs and device.type == "cuda"
        if graphs and cfg.compile and not compile_available():
            raise checks.UserError("--compile needs Triton (torch.compile's GPU code generator), "
                                "which is not installed here")
        self.training_field = GraphedField(self.field, compile=cfg.compile) if graphs else self.field
        self.grid = self.planner = None
        if cfg.sampler == "occupancy":
            image_size = max(train.height, train.width)
            self.grid = make_grid(cfg, box, device, image_size)
            stop = min_transmittance(cfg, device)
            self.sampler = OccupancySampler(self.grid, self.training_field.sigma, stop)
            self.render_sampler = OccupancySampler(self.grid, self.field.sigma, stop)
            self.planner = make_planner(cfg, device, image_size)
        else:
            self.sampler = self.render_sampler = StratifiedSampler(cfg.samples)
        self.hit_pixels = self._pixels_that_see_the_box()
        self.foreground_pixels = self._foreground(self.hit_pixels)
        # the share of a batch drawn from them, so that with the rest (uniform) FOREGROUND_SHARE
        # of the rays show the object: f = share + (1 - share) c, c the object's share of pixels
        c = 0.0 if self.foreground_pixels is None else self.foreground_pixels.shape[0] / self.hit_pixels.shape[0]
        self.foreground_draw = max(0.0, (FOREGROUND_SHARE - c) / (1.0 - c))

    # ---- batches ------------------------------------------------------------------------
    def _pixels_that_see_the_box(self) -> torch.Tensor:
        """Flat indices (image, row, col) of the training pixels whose rays meet the scene box.

        A ray that misses the box shows the background whatever the field is, so training only
        on the others loses nothing and wastes no samples.
        """
        n, h, w = len(self.train), self.train.height, self.train.width
        keep = []
        chunk = 1 << 18
        for start in range(0, n * h * w, chunk):
            idx = torch.arange(start, min(start + chunk, n * h * w), device=self.device)
            keep.append(idx[self._rays(idx).hit])
        return torch.cat(keep)

    def _foreground(self, pixels: torch.Tensor) -> torch.Tensor | None:
        """Those of ``pixels`` that show something (alpha > 0); None where every pixel does
        (images without alpha, or an object covering them) or none does."""
        if self.train.alpha is None:
            return None
        fg = pixels[self.train.alpha.reshape(-1)[pixels] > 0]
        return fg if 0 < fg.shape[0] < pixels.shape[0] else None

    def _rays(self, flat_index: torch.Tensor) -> ops.Rays:
        h, w = self.train.height, self.train.width
        cam = (flat_index // (h * w)).to(torch.int32)
        rest = flat_index % (h * w)
        pixels = torch.stack([(rest % w).float(), (rest // w).float()], -1) + 0.5
        return ops.camera_rays(self.train.c2w, self.train.intrinsics, cam, pixels, self.box)

    @property
    def samples_seen(self) -> int:
        """Samples the field has been trained on (reading it syncs with the device)."""
        return int(self._samples_seen)

    @samples_seen.setter
    def samples_seen(self, value: int) -> None:
        self._samples_seen = value

    @property
    def n_rays(self) -> int:
        """Rays of the next batch: --rays, or as the occupancy sampler's planner adapts them."""
        return self.cfg.rays if self.planner is None else self.planner.n_rays

    def _batch(self):
        n = self.n_rays
        flat = self._draw(self.hit_pixels, n)
        if self.stage == 1 and self.step < FOREGROUND_STEPS and self.foreground_draw > 0:
            k = round(n * self.foreground_draw)
            flat = torch.cat([self._draw(self.foreground_pixels, k), flat[k:]])
        target = self.train.images.reshape(-1, 3)[flat]
        return self._rays(flat), target

    def _draw(self, pixels: torch.Tensor, n: int) -> torch.Tensor:
        """n of ``pixels``, uniformly with replacement."""
        pick = torch.randint(0, pixels.shape[0], (n,), device=self.device, generator=self.generator)
        return pixels[pick]

    # ---- one step -----------------------------------------------------------------------
    def photometric_loss(self):
        """Mean squared error of a batch's colours (over the rays that had all their samples)."""
        rays, target = self._batch()
        budget = None if self.planner is None else self.planner.budget()
        out = render_rays(self.training_field, rays, self.sampler, self.background,
                          seed=self.cfg.seed * 1_000_003 + self.step, budget=budget)
        self._samples_seen = self._samples_seen + out.n_samples
        self.rays_seen += len(rays)
        self._opacity_sum = self._opacity_sum + out.opacity.detach().mean()
        self._opacity_steps += 1
        error = ((out.color - target) ** 2).mean(-1)
        if out.complete is None:  # stratified: every ray has all its samples
            return error.mean()
        self.planner.record(self.sampler.last_counts)
        ok = out.complete.to(error.dtype)
        return (error * ok).sum() / ok.sum().clamp(min=1.0)

    def mean_opacity(self) -> float:
        """The batches' mean ray opacity since the last call (reading it syncs with the device)."""
        mean = float(self._opacity_sum) / max(self._opacity_steps, 1)
        self._opacity_sum = self._opacity_steps = 0
        return mean

    def check_not_empty(self) -> None:
        """Raise :class:`EmptyField` if the batches since the last check met no density."""
        if self._opacity_steps and self.mean_opacity() < EMPTY_OPACITY:
            raise EmptyField(f"the field became empty by step {self.step}: no density anywhere, "
                             "every ray renders the background")

    def progress(self) -> float:
        """How far the current stage is, 0 -> 1: stage 1 by steps, or by the --max-seconds budget
        if that is nearer; stage 2 by its steps."""
        if self.stage == 2:
            return (self.step - self.stage_start) / max(1, self.cfg.stage2_iters)
        p = self.step / max(1, self.cfg.iters)
        if self.cfg.max_seconds > 0:
            p = max(p, self.train_seconds / self.cfg.max_seconds)
        return p

    def stage_done(self) -> bool:
        return self.progress() >= 1.0

    def begin_stage2(self) -> None:
        self.stage, self.stage_start = 2, self.step

    def learning_rate(self) -> float:
        if self.stage == 2:
            return learning_rate(self.cfg, self.step - self.stage_start, self.progress(),
                                 start=self.cfg.stage2_lr, warmup=0)
        return learning_rate(self.cfg, self.step, self.progress(), start=self.base_lr)

    def train_step(self) -> torch.Tensor:
        """One Adam step: L_NeRF, plus lambda L_n (chunked over the grid) in stage 2."""
        for group in self.optimizer.param_groups:
            group["lr"] = self.learning_rate()
        self.optimizer.zero_grad(set_to_none=True)
        # stage 2 (the original method's derivatives of sigma) stays in float32
        with compute_precision(self.device, self.precision if self.stage == 1 else "fp32"):
            if self.grid is not None:
                self.grid.maybe_update(self.training_field.sigma, self.step, self.generator)
            loss = self.photometric_loss()
        loss.backward()
        if self.stage == 2 and (self.step - self.stage_start) % self.cfg.pica_every == 0:
            # auto and occupied skip empty space where there is an occupancy grid (never stratified)
            empty_space = self.grid if self.cfg.grid_cells != "all" else None
            self.last_cubeness = cubeness_loss_backward(self.field, self.cubeness, self.step,
                                                        weight=self.cfg.pica_weight,
                                                        occupancy=empty_space)
            if self.step == self.stage_start:  # L_n of the stage-1 field
                self.stage_metrics["cubeness_loss_start"] = float(self.last_cubeness)
        self.optimizer.step()
        self.step += 1
        return loss.detach()

    # ---- checkpoints --------------------------------------------------------------------
    def state(self) -> dict:
        stylization = (deformation_state(self.deformation, self.stylize_config)
                       if self.deformation is not None else {})
        return {**stylization,  # first: the trainer's own "box" below is the one that counts
                "config": self.cfg.to_dict(), "step": self.step, "box": self.box.tolist(),
                "field_config": self.field.config.to_dict(),
                "field": self.field.state_dict(), "optimizer": self.optimizer.state_dict(),
                "generator": self.generator.get_state(), "train_seconds": self.train_seconds,
                "samples_seen": self.samples_seen, "rays_seen": self.rays_seen,
                "stage": self.stage,
                "stage_start": self.stage_start, "stage_metrics": self.stage_metrics,
                "occupancy": self.grid.state_dict() if self.grid is not None else None}

    def save(self, path: Path) -> None:
        with files.atomic_path(path) as tmp:
            torch.save(self.state(), tmp)

    def load(self, state: dict) -> None:
        self.field.load_state_dict(state["field"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"].cpu() if hasattr(state["generator"], "cpu")
                                 else state["generator"])
        self.step = int(state["step"])
        self.train_seconds = float(state.get("train_seconds", 0.0))
        self.stage = int(state.get("stage", 1))
        self.stage_start = int(state.get("stage_start", 0))
        self.stage_metrics = dict(state.get("stage_metrics", {}))
        self.samples_seen = int(state.get("samples_seen", 0))
        self.rays_seen = int(state.get("rays_seen", 0))
        if self.grid is not None and state.get("occupancy") is not None:
            self.grid.load_state_dict(state["occupancy"])
        if "deformation" in state:  # a finished deform stage 2
            self.deformation = deformed_from_state(state, self.field).to(self.device)
            self.stylize_config = dict(state["stylize_config"])

    # ---- evaluation ---------------------------------------------------------------------
    def render(self, views: Views, i: int = None, c2w=None):
        """Render a view of the field (the deformed one after a deform stage 2)."""
        c2w = views.c2w[i] if c2w is None else c2w
        field = self.field if self.deformation is None else self.deformation
        # the occupancy grid knows the stage-1 shape only: a deformed field is sampled in bins
        sampler = self.render_sampler if self.deformation is None else StratifiedSampler(self.cfg.samples)
        field.eval()
        try:
            return render_image(field, c2w, views.intrinsics[0 if i is None else i],
                                views.height, views.width, self.box, sampler,
                                self.background, device=self.device)
        finally:
            self.field.train()

    def trained_field(self) -> "TrainedField":
        return TrainedField(self.field, tuple(map(tuple, self.box.tolist())), self.cfg, self.step)

    def stylize_by_deformation(self, progress=None) -> dict:
        """Stage 2 of the deform or guided method: x -> x + D(x) on the frozen field (learnt, or
        carried over from Liu & Jacobson on the extracted surface); its summary.
        ``progress(done, total)`` follows the steps (deform) or L&J's iterations (guided)."""
        self.field.eval()
        if self.cfg.stage2_method == "guided":
            scfg = GuidedConfig(lam=self.cfg.guided_lambda, res=self.cfg.stylize_res,
                                max_cubify_iters=max(1, self.cfg.stage2_iters))
            self.deformation, summary = run_guided_stage2(self.trained_field(), scfg,
                                                          progress=progress)
            iters = summary["cubify_iterations"]
        else:
            scfg = StylizeConfig(lam=self.cfg.stylize_lambda, iters=max(1, self.cfg.stage2_iters),
                                 res=self.cfg.stylize_res, seed=self.cfg.seed)
            callback = None if progress is None else (lambda step, _: progress(step, scfg.iters))
            self.deformation, summary = run_stage2(self.trained_field(), scfg, callback=callback)
            iters = scfg.iters
        self.stylize_config = scfg
        self.step = self.stage_start + iters
        return summary


