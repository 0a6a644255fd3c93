"""The defaults that depend on the device or the data, resolved once per run.

Options whose default is "the device's" (0, None or auto in :class:`TrainConfig`) get their
value here, so that the trainer reads plain numbers and every checkpoint and metrics.json
records the configuration the run actually used. Why each value: docs/benchmarks.md.

| option | CPU | CUDA |
|---|---|---|
| device | cpu | cuda |
| field (auto) | mlp (what stage 2 stylizes is its surface, the smoother: closer to Liu & Jacobson on the source shapes, docs/stylization.md section 2; the hash field trains faster, docs/benchmarks.md); hash where an option only it has is given (trunc_exp) | mlp, for the same reason |
| iters (0) | hash field 4800, mlp field 2400 | the same |
| train_background (auto) | random (hash field), fixed (mlp field) | the same |
| density_activation (auto) | relu (mlp field), softplus (hash field: with trunc_exp its test PSNR falls as training goes on) | the same |
| hash_max_res (0) | 4 cells per pixel of the images' larger side, within 128..2048 (the same PSNR as a finer level and a smoother surface: docs/benchmarks.md, the hash field; instant-NGP's 2048 at 800 px) | the same |
| hash_log2_table (0) | 15 (a level's 256 KiB table fits a core's L2 cache; step times by table size: docs/benchmarks.md) | 19 (instant-ngp) |
| precision (auto) | bf16 with AMX / AVX512-BF16, else fp32 | bf16 on bf16 GPUs, else fp32 |
| lr (0) | hash field 1e-2 (instant-ngp); mlp field 6e-3 (occupancy sampler), 2e-3 (stratified) | the same |
| march_steps (0) | the image size within 128..1024 (a step about a pixel's footprint) | the same |
| occ_res (0) | 48 | 128 |
| occ_update_every (0) | 16 (instant-ngp) | 16 |
| occ_warmup (None) | 256 (instant-ngp) | 256 |
| batch_samples (0) | 8192 | 2^18 |
| early_stop (None) | 1e-4 | 1e-2 |
| early_stop_prefix (None) | 0 | 2 |
| early_stop_from (None) | grid | field |
| background_model (auto) | on where no training pixel is transparent (photos without masks: the object in the box, the rest a background model's; the room scene, benchmarks/background.py: docs/background.md), off for images with alpha | the same |
| stage2_iters (0) | guided 1000 (at most; Liu & Jacobson stop when converged), deform 300, original 200 | the same |
"""

from __future__ import annotations

import dataclasses

import torch

from picawarp.nerf.field import resolve_precision
from picawarp.nerf.occupancy import OccupancyConfig
from picawarp.train.config import TrainConfig

STAGE2_STEPS = {"guided": 1000, "deform": 300, "original": 200, "off": 0}
STAGE1_STEPS = {"hash": 4800, "mlp": 2400}  # --iters 0: the field's


def resolve_field(cfg: TrainConfig) -> str:
    """The field ``--field auto`` stands for: the mlp field (its surface stylizes the cleaner;
    the hash field trains faster on either device), but the hash field where an option only it
    has is given (trunc_exp)."""
    if cfg.field != "auto":
        return cfg.field
    return "hash" if cfg.density_activation == "trunc_exp" else "mlp"


def resolve_background(cfg: TrainConfig, alpha: bool) -> str:
    """on or off: ``background_model`` auto is on where the training images have no
    transparent pixel (``alpha`` False: photos without masks), off where they have."""
    if cfg.background_model != "auto":
        return cfg.background_model
    return "off" if alpha else "on"


def resolve(cfg: TrainConfig, device: torch.device, image_size: int,
            alpha: bool = True) -> TrainConfig:
    """A copy of ``cfg`` with every device- or data-dependent default replaced by its value on
    ``device`` for images of ``image_size`` pixels (the larger side), with transparent pixels
    (``alpha``) or none. Resolving a resolved configuration changes nothing."""
    cuda = device.type == "cuda"
    field = resolve_field(cfg)
    if cfg.density_activation != "auto":
        activation = cfg.density_activation
    else:
        activation = "softplus" if field == "hash" else "relu"
    if field == "hash":
        lr = 1e-2
    else:
        lr = 6e-3 if cfg.sampler == "occupancy" else 2e-3
    return dataclasses.replace(
        cfg,
        device=device.type,
        field=field,
        iters=cfg.iters or STAGE1_STEPS[field],
        train_background=(("random" if field == "hash" else "fixed")
                          if cfg.train_background == "auto" else cfg.train_background),
        density_activation=activation,
        hash_log2_table=cfg.hash_log2_table or (19 if cuda else 15),
        hash_max_res=cfg.hash_max_res or min(max(4 * int(image_size), 128), 2048),
        precision=resolve_precision(cfg.precision, device),
        lr=cfg.lr or lr,
        march_steps=cfg.march_steps or min(max(int(image_size), 128), 1024),
        occ_res=cfg.occ_res or (128 if cuda else 48),
        occ_update_every=cfg.occ_update_every or OccupancyConfig.update_every,
        occ_warmup=OccupancyConfig.warmup_steps if cfg.occ_warmup is None else cfg.occ_warmup,
        batch_samples=cfg.batch_samples or (1 << 18 if cuda else 8192),
        early_stop=(1e-2 if cuda else 1e-4) if cfg.early_stop is None else cfg.early_stop,
        early_stop_prefix=(2.0 if cuda else 0.0) if cfg.early_stop_prefix is None else cfg.early_stop_prefix,
        early_stop_from=("field" if cuda else "grid") if cfg.early_stop_from is None else cfg.early_stop_from,
        stage2_iters=cfg.stage2_iters or STAGE2_STEPS[cfg.stage2],
        background_model=resolve_background(cfg, alpha),
    )
