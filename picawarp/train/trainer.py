"""Vanilla NeRF training, read top to bottom: data on the device, batches of rays from all
training images, the Warp renderer, Adam with a decaying learning rate, atomic checkpoints.

Stage 2 of a regularizer method (the original PicaNeRF loss) goes on training the same field
with a ``regularizer(field, step, grid)`` the caller passes in: the trainer knows no
stylization method. A stylization made outside the loop (guided, deform) is only kept with the
trainer's checkpoints (``stylization``, an opaque state dict).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import torch

from picawarp import checks, files
from picawarp.data.distortion import ray_pixels
from picawarp.nerf.background import BackgroundConfig, BackgroundModel, background_state
from picawarp.nerf.field import FieldConfig, RadianceField, compute_precision, initial_density
from picawarp.nerf.graphs import GraphedField, compile_available
from picawarp.nerf.hash_field import HashField, HashFieldConfig
from picawarp.nerf.render import background_color, composite
from picawarp.train.checkpoint import TrainedField
from picawarp.train.config import TrainConfig
from picawarp.train.defaults import resolve
from picawarp.train.sampling import make_grid, make_planner, make_sampler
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

# The hash field's opacity, at initialization, of a ray across the whole scene box (make_field).
HASH_INITIAL_OPACITY = 0.7

# With a background model, each batch also holds rays that miss the scene box (they train the
# background alone; the planner sizes the batch of the box's rays as before): as many as the
# pixels that miss it are to those that meet it, at most MISS_RATIO of the box's rays (each
# costs the background's samples, and the object is what the box's rays train), and at least
# MIN_MISS_RAYS, so that the background learns from the first steps on, when the box's fog keeps
# its rays few.
MISS_RATIO, MIN_MISS_RAYS = 0.5, 128


@dataclass
class Views:
    """One split on the training device."""

    images: torch.Tensor  # (N, H, W, 3) composited on the background
    c2w: torch.Tensor  # (N, 4, 4)
    intrinsics: torch.Tensor  # (N, 4) fx, fy, cx, cy
    height: int
    width: int
    alpha: torch.Tensor = None  # (N, H, W) the images' opacity, where they have one
    distortion: torch.Tensor = None  # (N, 5) lens distortion (picawarp.data.distortion), or None

    def photo_pixels(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        """(table (M, H W, 2), index (N,)): for each of the M distinct lenses (intrinsics and
        distortion) of these views, the pinhole pixel of every photo pixel's ray, and each
        view's lens; None without distortion. Worked out once: a training batch gathers from it."""
        if self.distortion is None:
            return None
        if getattr(self, "_photo_pixels", None) is None:
            lenses, index = torch.unique(torch.cat([self.intrinsics, self.distortion], 1), dim=0,
                                         return_inverse=True)
            table = torch.stack([ray_pixels(self.height, self.width, lens[:4], lens[4:],
                                            device=self.images.device) for lens in lenses])
            self._photo_pixels = (table, index)
        return self._photo_pixels

    def ray_pixels(self, i: int):
        """(H W, 2) the pixels to cast view i's rays through (its distortion undone), or None
        for the pixel centres of a pinhole camera."""
        if self.distortion is None:
            return None
        return ray_pixels(self.height, self.width, self.intrinsics[i], self.distortion[i],
                          device=self.images.device)

    def __len__(self):
        return self.images.shape[0]


def make_field(cfg: TrainConfig, box) -> torch.nn.Module:
    """The field ``cfg`` names (``cfg`` resolved) over ``box``, starting at a uniform density:
    the MLP field nearly transparent (``nerf.field.INITIAL_BOX_OPACITY``), the hash field
    HASH_INITIAL_OPACITY opaque (a ray across the whole box)."""
    if cfg.field == "hash":
        # opaque enough that the first batches' colour gradients carry the images: a nearly
        # transparent start renders every ray as the background, and while it is, every
        # batch pushes all colours alike; the colour MLP, whose input hardly varies while the
        # table is near 0, follows in lockstep into the sigmoid's flat end (the MLP field's
        # positional encoding varies from the start). softplus and trunc_exp never stop the
        # gradient of a density that must fall, so this start has no empty-field trap.
        sigma0 = initial_density(math.dist(box[0], box[1]), HASH_INITIAL_OPACITY)
        return HashField(HashFieldConfig(
            levels=cfg.hash_levels, features=cfg.hash_features, log2_table=cfg.hash_log2_table,
            min_res=cfg.hash_min_res, max_res=cfg.hash_max_res, hidden=cfg.hash_hidden,
            density_activation=cfg.density_activation, box=[list(map(float, c)) for c in box],
            initial_sigma=sigma0))
    sigma0 = initial_density(math.dist(box[0], box[1]))
    scale = float(max(abs(v) for corner in box for v in corner))
    fc = FieldConfig(width=cfg.width, depth=cfg.depth, pos_freqs=cfg.pos_freqs,
                     dir_freqs=cfg.dir_freqs, density_activation=cfg.density_activation,
                     scene_scale=scale, initial_sigma=sigma0)
    return RadianceField(fc)


def make_background(cfg: TrainConfig, box) -> BackgroundModel | None:
    """The background model of ``cfg`` (resolved) outside ``box``, None where it is off."""
    if cfg.background_model != "on":
        return None
    return BackgroundModel(BackgroundConfig(box=[list(map(float, c)) for c in box],
                                            kind=cfg.background_kind,
                                            samples=cfg.background_samples,
                                            view_dependent=cfg.background_view_dependent,
                                            log2_table=cfg.hash_log2_table))


def learning_rate(cfg: TrainConfig, step: int, progress: float, start: float,
                  warmup: int = None) -> float:
    """Linear warm-up over the first steps, then exponential decay from ``start`` to
    --lr-final as the stage's ``progress`` (0 -> 1: steps, or seconds of a budget) goes on."""
    warmup = cfg.warmup if warmup is None else warmup
    decay = start * (min(cfg.lr_final, start) / start) ** min(1.0, max(0.0, progress))
    if step < warmup:
        return decay * (step + 1) / warmup
    return decay


class Trainer:
    def __init__(self, cfg: TrainConfig, train: Views, box, device: torch.device, regularizer=None):
        """``cfg``'s device- and data-dependent defaults are resolved here (``self.cfg`` holds
        the values, which checkpoints record). ``regularizer(field, step, grid)``, if given,
        runs after the photometric loss's backward in every stage-2 step: it adds its own
        gradient and returns its value (a 0-dim tensor) or None where it skipped the step."""
        alpha = train.alpha is not None and bool((train.alpha < 1).any())
        cfg = resolve(cfg, torch.device(device), max(train.height, train.width), alpha=alpha)
        self.cfg, self.train, self.device = cfg, train, device
        self.box_corners = box  # ((lo_x, lo_y, lo_z), (hi_x, hi_y, hi_z)) as given
        self.box = torch.tensor(box, dtype=torch.float32, device=device)
        self.background = background_color(cfg.background).to(device)
        torch.manual_seed(cfg.seed)
        self.field = make_field(cfg, box).to(device)
        # what the cameras see outside the box (None: the box explains every pixel), with its
        # own optimizer; stage 2 leaves it as stage 1 trained it
        self.background_model = make_background(cfg, box)
        self.background_optimizer = None
        if self.background_model is not None:
            self.background_model.to(device)
            self.background_optimizer = torch.optim.Adam(
                self.background_model.parameters(), lr=cfg.background_lr, eps=1e-15,
                betas=(0.9, cfg.adam_beta2), fused=True)
        self.regularizer = regularizer
        self.stylization = None  # the state of a stylization made outside the loop, kept with it
        self.optimizer = torch.optim.Adam(self.field.parameters(), lr=cfg.lr, eps=1e-15,
                                          betas=(0.9, cfg.adam_beta2),
                                          fused=True)  # one kernel for all weights (CPU too)
        self.generator = torch.Generator(device=device).manual_seed(cfg.seed)
        self.step = 0
        self.stage = 1
        self.stage_start = 0  # the step the current stage began at
        self.last_regularizer = None  # the regularizer's value at the last step it ran (0-dim)
        self.stage_metrics = {}  # "stage1" / "stage2": test PSNR, L_n, steps, seconds at its end
        self.train_seconds = 0.0  # of optimization, kept across --resume
        # the first step of each stage in this process, timed apart (run.optimize): it compiles
        # the Warp kernels it launches (once per machine, into Warp's cache) and captures CUDA
        # graphs, so that a cold cache does not spend a --max-seconds budget
        self.warmup_seconds = {}  # stage -> seconds
        self._samples_seen = 0  # an int, or a device tensor: counting needs no host sync
        self.rays_seen = 0
        self._opacity_sum = self._opacity_steps = 0  # batches' mean opacity, since last read
        # what a training step evaluates: the field, or its passes replayed as CUDA graphs
        graphs = cfg.cuda_graphs and device.type == "cuda"
        if graphs and cfg.compile and not compile_available():
            raise checks.UserError("the compile setting (--config) needs Triton (torch.compile's GPU "
                                "code generator), which is not installed here")
        self.training_field = GraphedField(self.field, compile=cfg.compile) if graphs else self.field
        # the samples: the occupancy grid's (None: stratified), the planner sizing its batches
        self.grid = make_grid(cfg, box, device) if cfg.sampler == "occupancy" else None
        self.sampler = make_sampler(cfg, self.training_field.sigma, self.grid)
        self.render_sampler = make_sampler(cfg, self.field.sigma, self.grid)  # no CUDA graphs
        self.planner = None if self.grid is None else make_planner(cfg, device, self.sampler)
        self.hit_pixels, self.miss_pixels = self._pixels_that_see_the_box()
        # with a background model, the rays that miss the box train it too (MISS_RATIO)
        self.miss_ratio = min(MISS_RATIO, self.miss_pixels.numel() / max(self.hit_pixels.numel(), 1))
        if self.hit_pixels.numel() == 0:
            lo, hi = (", ".join(f"{v:g}" for v in c) for c in box)
            raise checks.UserError(f"no training pixel's ray meets the scene box [{lo}] - [{hi}]: "
                                   "set --box around the object the cameras look at")
        self.foreground_pixels = self._foreground(self.hit_pixels)
        # the share of a batch drawn from them, so that with the rest (uniform) FOREGROUND_SHARE
        # of the rays show the object: f = share + (1 - share) c, c the object's share of pixels
        # (none where the images have no alpha, or where the object covers every pixel)
        if self.foreground_pixels is None:
            self.foreground_draw = 0.0
        else:
            c = self.foreground_pixels.shape[0] / self.hit_pixels.shape[0]
            self.foreground_draw = max(0.0, (FOREGROUND_SHARE - c) / (1.0 - c))

    # ---- batches ------------------------------------------------------------------------
    def _pixels_that_see_the_box(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Flat indices (image, row, col) of the training pixels whose rays meet the scene box,
        and of the others (an empty tensor without a background model).

        A ray that misses the box shows the background whatever the field is, so training only
        on the others loses nothing and wastes no samples; with a background model the others
        train it.
        """
        n, h, w = len(self.train), self.train.height, self.train.width
        keep, miss = [], []
        chunk = 1 << 18
        for start in range(0, n * h * w, chunk):
            idx = torch.arange(start, min(start + chunk, n * h * w), device=self.device)
            hit = self._rays(idx).hit
            keep.append(idx[hit])
            if self.background_model is not None:
                miss.append(idx[~hit])
        empty = torch.zeros(0, dtype=torch.long, device=self.device)
        return torch.cat(keep), torch.cat(miss) if miss else empty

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
        lens = self.train.photo_pixels()
        if lens is None:
            pixels = torch.stack([(rest % w).float(), (rest // w).float()], -1) + 0.5
        else:  # the photo's pixel -> the pinhole pixel of its ray
            table, index = lens
            pixels = table[index[cam.long()], rest]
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
        background = self.background
        if self.background_model is not None:
            background = self.background_model
        elif self.cfg.train_background == "random" and self.train.alpha is not None:
            # each ray its own background colour b': the target recomposited on it, from the
            # image composited on b: c' = a rgb + (1 - a) b' = c + (1 - a)(b' - b)
            background = torch.rand(len(flat), 3, device=self.device, generator=self.generator)
            alpha = self.train.alpha.reshape(-1)[flat]
            target = target + (1.0 - alpha)[:, None] * (background - self.background)
        return self._rays(flat), target, background

    def _draw(self, pixels: torch.Tensor, n: int) -> torch.Tensor:
        """n of ``pixels``, uniformly with replacement."""
        pick = torch.randint(0, pixels.shape[0], (n,), device=self.device, generator=self.generator)
        return pixels[pick]

    # ---- one step -----------------------------------------------------------------------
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
        if self.background_model is not None:  # stage 2 stylizes the object only
            self.background_model.requires_grad_(False)

    def learning_rate(self) -> float:
        if self.stage == 2:
            return learning_rate(self.cfg, self.step - self.stage_start, self.progress(),
                                 start=self.cfg.stage2_lr, warmup=0)
        return learning_rate(self.cfg, self.step, self.progress(), start=self.cfg.lr)  # stage 1's

    def train_step(self) -> torch.Tensor:
        """One Adam step: a batch of rays, their samples, the field at them, the composited
        colours, L_NeRF (the mean squared error of the rays that had all their samples; with a
        background model also of rays that miss the box, the background alone), its gradient
        (in stage 2 with the regularizer's), the update. Returns L_NeRF (no host sync)."""
        lr = self.learning_rate()
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        self.optimizer.zero_grad(set_to_none=True)
        train_background = self.background_optimizer is not None and self.stage == 1
        if train_background:
            for group in self.background_optimizer.param_groups:
                group["lr"] = lr * self.cfg.background_lr / self.cfg.lr  # the same schedule
            self.background_optimizer.zero_grad(set_to_none=True)
        seed = self.cfg.seed * 1_000_003 + self.step
        # stage 2 (a regularizer's derivatives of sigma) stays in float32
        with compute_precision(self.device, self.cfg.precision if self.stage == 1 else "fp32"):
            if self.grid is not None:
                self.grid.maybe_update(self.training_field.sigma, self.step, self.generator)
            rays, target, background = self._batch()
            budget = None if self.planner is None else self.planner.budget()
            samples, counts = self.sampler.batch(rays, seed, budget)
            sigma, rgb = self.training_field(samples.positions, samples.directions)
            out = composite(sigma, rgb, samples, rays, background, seed=seed)
            if counts is not None:
                self.planner.record(counts)
            self._samples_seen = self._samples_seen + samples.count
            self.rays_seen += len(rays)
            self._opacity_sum = self._opacity_sum + out.opacity.detach().mean()
            self._opacity_steps += 1
            error = ((out.color - target) ** 2).mean(-1)
            if samples.complete is None:  # stratified: every ray has all its samples
                total, count = error.sum(), error.new_tensor(float(error.shape[0]))
            else:
                ok = samples.complete.to(error.dtype)
                total, count = (error * ok).sum(), ok.sum()
            if self.stage == 1 and self.background_model is not None and self.miss_pixels.numel():
                n = max(MIN_MISS_RAYS, round(len(rays) * self.miss_ratio))
                flat = self._draw(self.miss_pixels, n)
                color = self.background_model(self._rays(flat), seed=seed + 7, jitter=True)
                miss = ((color - self.train.images.reshape(-1, 3)[flat]) ** 2).mean(-1)
                self.rays_seen += n
                total, count = total + miss.sum(), count + n
            loss = total / count.clamp(min=1.0)
        loss.backward()
        if self.stage == 2 and self.regularizer is not None:
            value = self.regularizer(self.field, self.step - self.stage_start, self.grid)
            if value is not None:
                self.last_regularizer = value
                if self.step == self.stage_start:  # its value on the stage-1 field
                    self.stage_metrics["regularizer_start"] = float(value)
        self.optimizer.step()
        if train_background:
            self.background_optimizer.step()
        self.step += 1
        return loss.detach()

    # ---- checkpoints --------------------------------------------------------------------
    def state(self) -> dict:
        return {"config": self.cfg.to_dict(), "step": self.step, "box": self.box.tolist(),
                "field_config": self.field.config.to_dict(),
                "field": self.field.state_dict(), "optimizer": self.optimizer.state_dict(),
                "generator": self.generator.get_state(), "train_seconds": self.train_seconds,
                "samples_seen": self.samples_seen, "rays_seen": self.rays_seen,
                "stage": self.stage,
                "stage_start": self.stage_start, "stage_metrics": self.stage_metrics,
                "occupancy": self.grid.state_dict() if self.grid is not None else None,
                "planner": self.planner.state_dict() if self.planner is not None else None,
                "rng": self._rng_state(),
                "last_regularizer": None if self.last_regularizer is None else float(self.last_regularizer),
                "stylization": self.stylization,
                "background": background_state(self.background_model),
                "background_optimizer": None if self.background_optimizer is None
                else self.background_optimizer.state_dict()}

    def _rng_state(self) -> dict:
        """torch's global generators (the trainer draws from its own, ``generator``; these are
        kept so that nothing drawn from them either differs after --resume)."""
        state = {"torch": torch.get_rng_state()}
        if self.device.type == "cuda":
            state["cuda"] = torch.cuda.get_rng_state(self.device)
        return state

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
        if self.planner is not None and state.get("planner") is not None:
            try:
                self.planner.load_state_dict(state["planner"], self.device)
            except (KeyError, TypeError, AttributeError) as e:
                raise checks.UserError(f"the checkpoint's batch planner state is malformed ({e})") from None
        rng = state.get("rng") or {}
        if "torch" in rng:
            torch.set_rng_state(rng["torch"])
        if "cuda" in rng and self.device.type == "cuda":
            torch.cuda.set_rng_state(rng["cuda"], self.device)
        if state.get("last_regularizer") is not None:
            self.last_regularizer = torch.tensor(float(state["last_regularizer"]))
        self.stylization = state.get("stylization")
        if (state.get("background") is None) != (self.background_model is None):
            raise checks.UserError("the checkpoint's background model does not match the run's "
                                   f"(background_model {self.cfg.background_model})")
        if self.background_model is not None:
            self.background_model.load_state_dict(state["background"]["weights"])
            self.background_optimizer.load_state_dict(state["background_optimizer"])
            self.background_model.requires_grad_(self.stage == 1)

    # ---- evaluation ---------------------------------------------------------------------
    def render(self, views: Views, i: int = None, c2w=None):
        """Render a view of the field being trained (:meth:`TrainedField.render_view`) with its
        live occupancy grid."""
        live = TrainedField(self.field, self.box_corners, self.cfg, self.step,
                            background=self.background_model)
        self.field.eval()
        try:
            return live.render_view(views, i, c2w, sampler=self.render_sampler)
        finally:
            self.field.train()

    def trained_field(self) -> "TrainedField":
        occupancy = self.grid.state_dict() if self.grid is not None else None
        return TrainedField(self.field, tuple(map(tuple, self.box.tolist())), self.cfg, self.step,
                            occupancy=occupancy, background=self.background_model)
