"""A training run, start to end: the dataset, stage 1 (vanilla NeRF, started again should the
field become empty), stage 2 (the stylization: a method of ``picawarp.stylize`` on the frozen
field, or the original method's regularizer handed to the trainer), the test renders,
metrics.json and the report."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
import sys
import time
from pathlib import Path

import torch

from picawarp import checks, files
from picawarp.data import cameras, captures, images, nerf_synthetic, scenes
from picawarp.geometry.metrics import psnr_from_mse
from picawarp.nerf.render import background_color
from picawarp.progress import bar as progress_bar
from picawarp.stylize.deformed import deformation_state, deformed_from_state
from picawarp.stylize.guided import run_guided_stage2
from picawarp.stylize.learned import run_stage2
from picawarp.stylize.pica import CubenessConfig, CubenessRegularizer
from picawarp.train import config, stylization
from picawarp.train.checkpoint import (CAPTURE_RECORD, CHECKPOINT, STAGE1_CHECKPOINT, TrainedField,
                                       field_from_state, load_checkpoint, resolve_device)
from picawarp.train.log import TENSORBOARD, RunLog, check_tensorboard, trim_log, write_curves
from picawarp.train.report import write_report
from picawarp.train.trainer import EmptyField, NonFiniteLoss, Trainer, Views


def dataset_root(cfg: config.TrainConfig, run: Path) -> Path:
    """The dataset to train on (a NeRF-synthetic folder or a capture, ``picawarp.data.captures``);
    a mesh or the built-in scene is rendered first."""
    if cfg.data:
        return Path(cfg.data)
    root = run / "dataset"
    source = dataset_source(cfg)
    stamp = root / DATASET_SOURCE
    # transforms_train.json is written last (absent if unfinished); the stamp says what was
    # rendered, so that a run replaced with --overwrite never trains on the previous one's mesh
    if not (root / "transforms_train.json").exists() or not stamp.exists() or \
            _stamped_source(stamp, cfg) != source:
        stamp.unlink(missing_ok=True)  # written again once the new dataset is complete
        if cfg.mesh:
            scenes.make_mesh_dataset(cfg.mesh, root, H=cfg.res, W=cfg.res, overwrite=True, up=cfg.up)
        else:
            scenes.builtin_dataset(root, res=cfg.res, overwrite=True)
        with files.atomic_path(stamp) as tmp:
            tmp.write_text(json.dumps(source))
    return root


DATASET_SOURCE = "source.json"  # in RUN/dataset: the mesh (path, SHA-256, up axis) and size it renders


def dataset_source(cfg: config.TrainConfig) -> dict:
    if not cfg.mesh:
        return {"mesh": "builtin", "res": cfg.res}
    path = Path(cfg.mesh).resolve()
    return {"mesh": str(path), "sha256": hashlib.sha256(path.read_bytes()).hexdigest(), "res": cfg.res,
            "up": cfg.up}


def _stamped_source(stamp: Path, cfg: config.TrainConfig) -> dict:
    """What RUN/dataset was rendered from (a mesh's stamp without an up axis: +z, as rendered)."""
    source = json.loads(stamp.read_text())
    return {"up": "+z", **source} if cfg.mesh and isinstance(source, dict) else source


def load_views(root: Path, split: str, cfg: config.TrainConfig, device) -> tuple[Views, nerf_synthetic.Split]:
    s = captures.load_split(root, split, background=background_color(cfg.background).tolist(),
                            downscale=cfg.downscale, object_box=cfg.capture_box,
                            background_model=cfg.background_model)
    return Views(s.images.to(device), s.c2w.to(device), s.intrinsics.to(device), s.H, s.W,
                 s.alpha.to(device), None if s.distortion is None else s.distortion.to(device)), s


def record_capture(run: Path, split: nerf_synthetic.Split) -> None:
    """RUN/capture.json for a run on a capture: the format, what bounded the object, the scene
    box and ``picawarp_normalization`` (x_scene = s (x_capture - offset)), which extraction and
    the report undo so that their meshes are in the capture's coordinates."""
    if split.capture is None:
        return
    record = {"source": str(split.transforms_path), **split.capture,
              nerf_synthetic.BOX_KEY: split.box.tolist(),
              nerf_synthetic.NORMALIZATION_KEY: split.normalization}
    with files.atomic_path(run / CAPTURE_RECORD) as tmp:
        tmp.write_text(json.dumps(record, indent=2) + "\n")


def dataset_box(cfg: config.TrainConfig, split: nerf_synthetic.Split):
    """--box if given, else the dataset's own box (picawarp_box), else NeRF-synthetic's."""
    if cfg.box:
        return checks.check_box(cfg.box, "--box")
    lo, hi = split.box.tolist()
    return (tuple(lo), tuple(hi))


def check_config(cfg: config.TrainConfig) -> None:
    config.check_limits(cfg)
    if cfg.data and cfg.mesh:
        raise checks.UserError("give --data or --mesh, not both")
    if cfg.data:
        kind, _ = captures.dataset_format(cfg.data)  # a one-line error if it is no dataset
        if cfg.capture_box and kind == "nerf-synthetic":
            raise checks.UserError("--capture-box is for captures (transforms.json, COLMAP); a "
                                   "NeRF-synthetic folder's scene box is --box")
    if cfg.capture_box and not cfg.data:
        raise checks.UserError("--capture-box needs --data (a capture)")
    if cfg.mesh and not Path(cfg.mesh).is_file():
        raise checks.UserError(f"--mesh {cfg.mesh}: no such file")
    if cfg.lr and cfg.lr_final > cfg.lr:
        raise checks.UserError(f"--lr-final {cfg.lr_final} is above --lr {cfg.lr}")
    if not cfg.adam_beta2 < 1:
        raise checks.UserError(f"adam_beta2 {cfg.adam_beta2}: must be below 1")
    if cfg.box:
        checks.check_box(cfg.box, "--box")  # before the dataset is read or rendered
    for region in cfg.lambda_regions:
        checks.check_region(region)
    for pin in cfg.pins:
        checks.check_box(pin, "--pin")
    if cfg.density_activation == "trunc_exp" and cfg.field == "mlp":
        raise checks.UserError("--density-activation trunc_exp is the hash field's: use relu or "
                               "softplus with --field mlp")
    if cfg.stage2 == "original" and cfg.grad_mode == "autograd" and cfg.field == "hash":
        raise checks.UserError("grad_mode autograd (a double backward) needs --field mlp: the hash "
                               "encoding's derivatives are first order; use grad_mode fd")
    if cfg.grid_cells == "occupied" and cfg.sampler != "occupancy":
        raise checks.UserError("grid_cells occupied needs the occupancy grid of --sampler occupancy")
    if cfg.tensorboard:
        check_tensorboard()


UNCAPPED_ITERS = 10**9  # --iters of a run given --max-seconds alone

# Options a stage-2 run started with --init takes from its stage-1 checkpoint.
INHERITED = ("data", "mesh", "res", "downscale", "background", "box", "capture_box", "field",
             "hash_levels",
             "hash_features", "hash_log2_table", "hash_min_res", "hash_max_res", "hash_hidden",
             "width", "depth", "pos_freqs", "dir_freqs", "density_activation", "samples", "sampler",
             "occ_res", "march_steps", "early_stop", "seed", "background_model", "background_kind",
             "background_samples", "background_view_dependent")


# what a run writes into its folder, and --overwrite removes first (the rendered dataset/ of the
# built-in scene or a mesh stays: it is rendered again wherever the mesh or --res differs)
RUN_OUTPUTS = (CHECKPOINT, STAGE1_CHECKPOINT, "metrics.json", "log.csv", "curves.png", CAPTURE_RECORD,
               "test", "compare_*.png", "turntable.gif", "turntable.mp4", "report", "renders",
               "stylized", TENSORBOARD, "mesh.ply", files.TEMPORARY)


def check_inputs_kept(cfg: config.TrainConfig) -> None:
    """UserError where --overwrite would remove a file the run reads (--init, --mesh, --data)."""
    out = Path(cfg.out).resolve()
    owned = [p.resolve() for pattern in RUN_OUTPUTS for p in out.glob(pattern)]
    for option, value in (("--init", cfg.init), ("--mesh", cfg.mesh), ("--data", cfg.data)):
        if not value:
            continue
        source = Path(value).resolve()
        if any(source == p or p in source.parents for p in owned):
            raise checks.UserError(f"{option} {value} lies in what --overwrite would remove from "
                                   f"{cfg.out}: copy it elsewhere first, or choose another --out")


def new_run(cfg: config.TrainConfig, overwrite: bool = False,
            iters_given: bool = True) -> tuple[Path, dict | None]:
    """Check a new run's configuration ``cfg`` (changed in place) and make its folder
    ``cfg.out`` (refused where it holds a run, unless ``overwrite``). With ``cfg.init`` its
    stage-1 checkpoint is read, and its data and model options taken over; a --max-seconds
    budget with ``iters_given`` False trains for the budget. Returns (the run folder, the
    --init checkpoint's state or None)."""
    init = None
    if cfg.init:
        init = load_checkpoint(Path(cfg.init))
        field_from_state(init, source=cfg.init)
        stage1 = config.TrainConfig.from_dict(init["config"])
        for name in INHERITED:
            setattr(cfg, name, getattr(stage1, name))
        if not stage1.data:  # the built-in scene or a mesh: the stage-1 run's rendered dataset
            cfg.data, cfg.mesh = str(Path(cfg.init).parent / "dataset"), None
        cfg.iters = int(init["step"])
        if cfg.stage2 == "off":
            raise checks.UserError("--init starts stage 2: it can't be --stage2 off")
    if cfg.max_seconds > 0 and not init and not iters_given:
        cfg.iters = UNCAPPED_ITERS  # a budget alone: train for the budget
    check_config(cfg)
    if overwrite:
        check_inputs_kept(cfg)
    return files.prepare_output_dir(Path(cfg.out), overwrite=overwrite, owned=RUN_OUTPUTS), init


def resume_run(out, iters: int = None, stage2_iters: int = None, tensorboard: bool = None,
               state: dict = None) -> tuple[config.TrainConfig, Path, dict]:
    """(the configuration, folder and checkpoint state) to continue the run in ``out`` with:
    its own configuration, with more ``iters`` or ``stage2_iters`` where given. ``state``: its
    checkpoint, if already read."""
    run = Path(out)
    if state is None:
        state = load_checkpoint(run / CHECKPOINT)
        field_from_state(state, source=run / CHECKPOINT)  # a malformed one: a one-line error
    saved = config.TrainConfig.from_dict(state["config"])
    saved.iters = saved.iters if iters is None else iters
    saved.stage2_iters = saved.stage2_iters if stage2_iters is None else stage2_iters
    saved.tensorboard = saved.tensorboard if tensorboard is None else tensorboard
    saved.out = str(out)
    if saved.tensorboard:
        check_tensorboard()
    files.remove_owned(run, (files.TEMPORARY,))  # what a kill -9 mid-write left
    return saved, run, state


def train(cfg: config.TrainConfig, run: Path, state: dict | None, init: dict | None = None) -> dict:
    """The whole run: stage 1 (unless ``init`` gives it), stage 2 (cfg.stage2), the test
    renders, metrics.json and, after two stages, the report. ``state``: a checkpoint to resume.
    A run that fails before it writes anything leaves no empty folder behind."""
    clock = WallClock()
    with files.removed_on_failure(run, ()):
        device = resolve_device(cfg.device)
        torch.manual_seed(cfg.seed)
        root = dataset_root(cfg, run)
        train_views, train_split = load_views(root, "train", cfg, device)
        record_capture(run, train_split)
        trainer = Trainer(cfg, train_views, dataset_box(cfg, train_split), device)
        test_views, _ = load_views(root, "test", cfg, device)
        val_views = validation_views(root, trainer.cfg, device,
                                     max(train_views.height, train_views.width))
        log = RunLog(run, cfg.tensorboard)
        clock.lap("dataset and setup")
        try:
            return _train(trainer, RunViews(root, test_views, val_views), run, log, state=state,
                          init=init, clock=clock)
        finally:
            log.close()
            write_curves(run)


class WallClock:
    """Wall seconds of each part of a run (``seconds``: {part: seconds}, in the order they ran):
    ``lap(part)`` adds the time since the last lap to that part."""

    def __init__(self):
        self.seconds, self._last = {}, time.perf_counter()

    def lap(self, part: str) -> None:
        now = time.perf_counter()
        self.seconds[part] = self.seconds.get(part, 0.0) + now - self._last
        self._last = now


@dataclasses.dataclass
class RunViews:
    """A run's dataset: its folder, and the views that measure the run on its device (the
    trainer holds the training views)."""

    root: Path
    test: Views
    val: Views | None  # None with --val-every 0


def _train(trainer: Trainer, data: RunViews, run: Path, log: RunLog, state: dict = None,
           init: dict = None, clock: WallClock = None) -> dict:
    """:func:`train` with its trainer made (``trainer.cfg``, the resolved configuration, says
    what to do): from the checkpoint ``state`` to resume, or the stage-1 checkpoint ``init``;
    the wall time of each part on ``clock`` (metrics.json's ``wall_seconds``)."""
    cfg = trainer.cfg
    clock = clock or WallClock()
    if state is not None:
        trainer.load(state)
        trim_log(run, trainer.step)
    elif init is not None:
        trainer.load(init)
        trainer.stylization = None
        trainer.stage_metrics = {"stage1": dict(init.get("stage_metrics", {}).get("stage1", {}),
                                                checkpoint=str(Path(cfg.init).resolve()))}
        trainer.begin_stage2()
    if trainer.stage == 1:
        trainer = optimize_stage1(trainer, run, data.val, log)
        cfg = trainer.cfg  # a fresh start changed the learning rate and the seed
        trainer.save(run / CHECKPOINT)
        if cfg.stage2 != "off":
            end_stage(trainer, "stage1", data.test)
            shutil.copyfile(run / CHECKPOINT, run / STAGE1_CHECKPOINT)
            trainer.begin_stage2()
        clock.lap("stage 1")

    stylized = None  # the stylized field of a guided or deform stage 2 (a TrainedField)
    if trainer.stage == 2 and cfg.stage2 in ("guided", "deform"):
        fresh = trainer.stylization is None  # (a resumed run may have finished it already)
        if fresh:
            stylize_stage(trainer, run, viewpoints=cameras.camera_positions(trainer.train.c2w))
        stylized = stylized_field(trainer)
        if fresh and data.val is not None:  # the stylized field against the val views
            psnr = validation_psnr(view_renderer(trainer, stylized), data.val)
            log.append({"stage": 2, "step": trainer.step, "seconds": f"{trainer.train_seconds:.3f}",
                        "val_psnr": f"{psnr:.4f}"})
    elif trainer.stage == 2:  # original: stage 1's training goes on with the regularizer
        trainer.regularizer = pica_regularizer(cfg, trainer.box_corners)
        optimize(trainer, run, val=data.val, log=log)
        trainer.save(run / CHECKPOINT)
    if trainer.stage == 2:
        clock.lap("stage 2")

    before = run / STAGE1_CHECKPOINT
    if not before.exists() and cfg.init:  # stage 2 started from another run's stage 1
        before = Path(cfg.init)
    report = trainer.stage == 2 and before.exists() and cfg.report
    # (the report's turntable shows both fields: the run's own would repeat its second half)
    metrics = evaluate(view_renderer(trainer, stylized), data.test, run, cfg, turntable=not report)
    if trainer.stage == 2:
        end_stage(trainer, "stage2", data.test, psnrs=metrics["test_psnr_per_view"])
        trainer.save(run / CHECKPOINT)
    clock.lap("test views")
    metrics.update({
        "iterations": trainer.step,
        "train_seconds": trainer.train_seconds,
        # each stage's first step in this process, not in train_seconds: Warp kernels compiled
        # (a cold cache only), CUDA graphs captured
        "warmup_seconds": {f"stage{k}": round(v, 3) for k, v in trainer.warmup_seconds.items()},
        "rays_per_second": trainer.rays_seen / max(trainer.train_seconds, 1e-9),
        "samples_per_second": trainer.samples_seen / max(trainer.train_seconds, 1e-9),
        "sampler": cfg.sampler,
        "device": _device_name(trainer.device),
        "dataset": str(data.root),
        "scene_box": [list(corner) for corner in trainer.box_corners],
        "background": cfg.background,
        "stages": trainer.stage_metrics,
        "config": cfg.to_dict(),  # resolved: the values this run used
        "wall_seconds": clock.seconds,  # this process's, by part (a resumed run: since it resumed)
    })
    write_metrics(run, metrics)
    if report:
        write_report(run, before, run / CHECKPOINT, device=str(trainer.device), overwrite=True,
                     turntable_frames=min(cfg.turntable_frames, REPORT_TURNTABLE_FRAMES))
        clock.lap("report")
        write_metrics(run, metrics)
    return metrics


def write_metrics(run: Path, metrics: dict) -> None:
    with files.atomic_path(run / "metrics.json") as tmp:
        tmp.write_text(json.dumps(metrics, indent=2))


REPORT_TURNTABLE_FRAMES = 24  # the report's turntable: at most this many frames (256 px, two fields)
MAX_RESTARTS = 2  # fresh starts of stage 1 after it settled into the empty field


def optimize_stage1(trainer: Trainer, run: Path, val: Views = None, log: RunLog = None) -> Trainer:
    """Stage 1 to its end. Should the field become empty (every ray the background, no gradient
    left to bring density back), stage 1 starts again from a fresh initialization at half the
    learning rate, at most :data:`MAX_RESTARTS` times; the configuration the run records is the
    one that trained it, and ``stages.restarts`` says why it changed (a resumed run counts
    those made before its checkpoint)."""
    restarts = list(trainer.stage_metrics.get("restarts", []))
    while True:
        try:
            optimize(trainer, run, val=val, log=log)
            return trainer
        except EmptyField as e:
            cfg = trainer.cfg
            if len(restarts) == MAX_RESTARTS:
                raise checks.TrainingError(
                    f"{e}, after {MAX_RESTARTS} fresh starts at lower learning rates; the scene "
                    "box may be far larger than the object (set --box around it) or the "
                    "background wrong (--background)") from None
            lr = trainer.cfg.lr / 2
            restarts.append({"step": trainer.step, "reason": str(e), "new_lr": lr})
            print(f"warning: {e}; starting stage 1 again with --lr {lr:g} "
                  f"({len(restarts)} of {MAX_RESTARTS})", file=sys.stderr)
            cfg.lr, cfg.lr_final = lr, min(cfg.lr_final, lr)
            cfg.seed += 1  # a fresh initialization too
            trainer = Trainer(cfg, trainer.train, trainer.box_corners, trainer.device)
            trainer.stage_metrics["restarts"] = list(restarts)


def pica_regularizer(cfg: config.TrainConfig, box) -> CubenessRegularizer:
    """The original method's L_n over the jittered G^3 grid; W defaults to the scene box's
    largest extent; auto and occupied skip empty space where there is an occupancy grid."""
    width = cfg.grid_width or 2.0 * max(abs(v) for corner in box for v in corner)
    grid = CubenessConfig(grid=cfg.grid, width=width, threshold=cfg.grad_threshold,
                          mode=cfg.grad_mode, fd_step=cfg.fd_step or None, chunk=cfg.grid_chunk,
                          seed=cfg.seed)
    return CubenessRegularizer(grid, cfg.pica_weight, cfg.pica_every,
                               use_occupancy=cfg.grid_cells != "all")


def stylize_stage(trainer: Trainer, run: Path, viewpoints=None) -> None:
    """Stage 2 by a stylization of the frozen stage-1 field (guided or deform); the trainer keeps
    its state, so RUN/checkpoint.pt holds it from now on. ``viewpoints`` (N, 3): the training
    cameras' positions (a cavity of the solid holding one is not filled)."""
    method = trainer.cfg.stage2
    what = "Liu & Jacobson on the stage-1 surface" if method == "guided" else "deform"
    total = trainer.cfg.stage2_iters
    bar = progress_bar(total=total, desc=f"stage 2 ({what})")

    def progress(done, _total):
        bar.update(done - bar.n)

    trained = trainer.trained_field()
    trained.field.eval()
    try:
        if method == "guided":
            scfg = stylization.guided_config(trainer.cfg)
            field, summary = run_guided_stage2(trained, scfg, progress=progress, viewpoints=viewpoints)
            steps = summary["cubify_iterations"]
        else:
            scfg = stylization.deform_config(trainer.cfg)
            field, summary = run_stage2(trained, scfg, callback=lambda step, _: progress(step, total))
            steps = scfg.iters
        bar.total = max(bar.n, 1)  # converged before the iteration cap: that is the end
    finally:
        bar.close()
        trainer.field.train()
    trainer.step = trainer.stage_start + steps
    trainer.stylization = deformation_state(field, scfg)
    history = summary.pop("history", None)
    trainer.stage_metrics["stage2_method"] = method
    trainer.stage_metrics[method] = {k: v for k, v in summary.items() if isinstance(v, (int, float))}
    if history is not None:
        trainer.stage_metrics[f"{method}_history"] = history
    trainer.save(run / CHECKPOINT)


def stylized_field(trainer: Trainer) -> TrainedField:
    """The trainer's stylization as a field to render (on the trainer's device)."""
    field = deformed_from_state(trainer.stylization, trainer.field).to(trainer.device).eval()
    base = trainer.trained_field()
    return TrainedField(field, base.box, trainer.cfg, trainer.step,
                        stylize_config=dict(trainer.stylization["stylize_config"]),
                        background=trainer.background_model)


def end_stage(trainer: Trainer, name: str, views: Views, psnrs=None):
    """Record a stage's end in the run's metrics: test PSNR, L_n, steps, seconds."""
    psnrs = psnrs if psnrs is not None else test_psnrs(trainer.render, views, trainer.cfg)
    record = {"test_psnr": sum(psnrs) / len(psnrs), "iterations": trainer.step,
              "train_seconds": trainer.train_seconds}
    if trainer.last_regularizer is not None:
        record["cubeness_loss"] = float(trainer.last_regularizer)
        record["cubeness_loss_start"] = trainer.stage_metrics.get("regularizer_start")
    trainer.stage_metrics[name] = record


def optimize(trainer: Trainer, run: Path, log_every: int = 25, val: Views = None,
             log: RunLog = None) -> None:
    """Train the current stage to its end (steps or --max-seconds); check the loss and report
    every ``log_every`` steps (one host sync) into ``log`` (default: RUN/log.csv), with the
    validation PSNR on ``val`` every --val-every steps and at the stage's end; checkpoint (and
    draw curves.png) every --ckpt-every steps. A non-finite loss stops the run
    (:class:`picawarp.checks.TrainingError`) with the last good checkpoint kept."""
    cfg = trainer.cfg
    log = log if log is not None else RunLog(run)
    stage_steps = cfg.iters if trainer.stage == 1 else cfg.stage2_iters
    by_time = trainer.stage == 1 and cfg.max_seconds > 0 and cfg.iters >= UNCAPPED_ITERS
    bar = progress_bar(total=round(cfg.max_seconds) if by_time else stage_steps,
                       initial=round(trainer.train_seconds) if by_time else trainer.step - trainer.stage_start,
                       unit="s" if by_time else "it",
                       desc=f"stage {trainer.stage}" if cfg.stage2 != "off" else "train")
    try:
        while not trainer.stage_done():
            left = trainer.stage_start + stage_steps - trainer.step
            n = min(log_every, left, cfg.ckpt_every - trainer.step % cfg.ckpt_every)
            t0, seen, rays = time.perf_counter(), trainer.samples_seen, trainer.rays_seen
            losses = []
            for _ in range(n):
                losses.append(trainer.train_step())
                if trainer.stage not in trainer.warmup_seconds:  # the warm-up (Trainer says why)
                    losses[-1].item()  # waits for the step's kernels
                    trainer.warmup_seconds[trainer.stage] = time.perf_counter() - t0
                    t0, seen, rays = time.perf_counter(), trainer.samples_seen, trainer.rays_seen
                if cfg.max_seconds and trainer.train_seconds + time.perf_counter() - t0 >= cfg.max_seconds:
                    break
            losses = torch.stack(losses).float().cpu()
            dt = max(time.perf_counter() - t0, 1e-9)  # (a window of the warm-up step alone)
            trainer.train_seconds += dt
            if not torch.isfinite(losses).all():
                raise NonFiniteLoss(f"the loss became non-finite by step {trainer.step}")
            if trainer.stage == 1:
                trainer.check_not_empty()
            postfix = dict(step=trainer.step) if by_time else {}
            postfix.update(loss=f"{losses.mean():.5f}", psnr=f"{psnr_from_mse(losses.mean().item()):.2f}",
                           rays_s=f"{(trainer.rays_seen - rays) / dt:,.0f}",
                           samples_s=f"{(trainer.samples_seen - seen) / dt:,.0f}")
            if trainer.grid is not None:
                postfix["occupied"] = f"{trainer.grid.occupied_fraction():.1%}"
            cubeness = None
            if trainer.stage == 2 and trainer.last_regularizer is not None:
                cubeness = float(trainer.last_regularizer)
                postfix["L_n"] = f"{cubeness:.4g}"
                trainer.stage_metrics.setdefault("cubeness_curve", []).append([trainer.step, cubeness])
            val_psnr = ""
            if val is not None and cfg.val_every and (
                    trainer.step // cfg.val_every > (trainer.step - len(losses)) // cfg.val_every
                    or trainer.stage_done()):
                val_psnr = f"{validation_psnr(trainer.render, val):.4f}"
                postfix["val_psnr"] = val_psnr[:-2]
            bar.set_postfix(postfix, refresh=False)  # (then the update: a line says this window)
            bar.update(round(trainer.train_seconds) - bar.n if by_time else len(losses))
            log.append({
                "stage": trainer.stage, "step": trainer.step, "seconds": f"{trainer.train_seconds:.3f}",
                "loss": f"{losses.mean():.6g}", "psnr": f"{psnr_from_mse(losses.mean().item()):.4f}",
                "lr": f"{trainer.learning_rate():.6g}",
                "rays_per_second": f"{(trainer.rays_seen - rays) / dt:.0f}",
                "samples_per_second": f"{(trainer.samples_seen - seen) / dt:.0f}",
                "occupied": "" if trainer.grid is None else f"{trainer.grid.occupied_fraction():.5f}",
                "cubeness_loss": "" if cubeness is None else f"{cubeness:.6g}",
                "val_psnr": val_psnr})
            if trainer.step % cfg.ckpt_every == 0:
                trainer.save(run / CHECKPOINT)
                write_curves(run)
    except NonFiniteLoss as e:
        bar.close()
        kept = (f"the last good checkpoint is {run / CHECKPOINT}" if (run / CHECKPOINT).exists()
                else "no checkpoint was written before it")
        raise checks.TrainingError(f"{e}; stopped, {kept}") from None
    finally:
        bar.close()


def _device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return f"cuda ({torch.cuda.get_device_name(device)})"
    return "cpu"


def validation_views(root: Path, cfg: config.TrainConfig, device, size: int) -> Views | None:
    """The first --val-views views of the val split (its test split where it has none), of any
    dataset format, downscaled by the smallest integer factor that makes them at most
    --val-size pixels across (on top of --downscale; ``size``: the larger side of the training
    images at --downscale); None with --val-every 0."""
    if not cfg.val_every:
        return None
    k = cfg.downscale * max(1, -(-size // cfg.val_size))
    views, _ = load_views(root, "val", dataclasses.replace(cfg, downscale=k), device)
    n = min(cfg.val_views, len(views))
    return Views(views.images[:n], views.c2w[:n], views.intrinsics[:n], views.height, views.width,
                 views.alpha[:n], None if views.distortion is None else views.distortion[:n])


def validation_psnr(render, views: Views) -> float:
    """The mean PSNR of ``views`` rendered by ``render`` (see :func:`view_renderer`)."""
    psnrs = [psnr_from_mse(torch.mean((render(views, i).color - views.images[i]) ** 2).item())
             for i in range(len(views))]
    return sum(psnrs) / len(psnrs)


def view_renderer(trainer: Trainer, stylized: TrainedField | None = None):
    """``render(views, i, c2w=None)`` of the run's final field: the trainer's, or the stylized
    one with its own sampler (``TrainedField.sampler``)."""
    if stylized is None:
        return trainer.render
    sampler = stylized.sampler(trainer.device)
    return lambda views, i=None, c2w=None: stylized.render_view(views, i, c2w, sampler)


def test_psnrs(render, views: Views, cfg: config.TrainConfig, run: Path = None) -> list:
    """PSNR of each test view (the first --test-views, or all) rendered by ``render`` (see
    :func:`view_renderer`). With ``run``, each render goes to run/test/ and the first three also
    to run/compare_i.png (ground truth | render | depth)."""
    n = len(views) if cfg.test_views == 0 else min(cfg.test_views, len(views))
    psnrs = []
    for i in progress_bar(range(n), desc="test views", unit="view", leave=False):
        out = render(views, i)
        psnrs.append(psnr_from_mse(torch.mean((out.color - views.images[i]) ** 2).item()))
        if run is not None:
            images.write_png(run / "test" / f"r_{i}.png", out.color.cpu().numpy())
        if run is not None and i < 3:
            panel = images.side_by_side(views.images[i].cpu().numpy(), out.color.cpu().numpy(),
                                           images.colorize_depth(out.depth, out.opacity).cpu().numpy())
            images.write_png(run / f"compare_{i}.png", panel)
    return psnrs


def evaluate(render, views: Views, run: Path, cfg: config.TrainConfig, turntable: bool = True) -> dict:
    """Render the test views; write them, side-by-side panels and (``turntable``) a turntable;
    return PSNRs."""
    psnrs = test_psnrs(render, views, cfg, run)
    if turntable and cfg.turntable_frames:
        device = views.c2w.device
        cams = cameras.orbit_cameras(views.c2w.cpu(), cfg.turntable_frames).to(device)
        frames = [render(views, 0, c2w=c).color.cpu().numpy()
                  for c in progress_bar(cams, desc="turntable", unit="frame")]
        images.write_gif(run / "turntable.gif", frames)
    return {"test_psnr": sum(psnrs) / len(psnrs), "test_psnr_per_view": psnrs}
