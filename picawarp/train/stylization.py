"""The settings of a stage-2 stylization, made in one place: from a run's configuration (stage 2
of ``train``; ``stylize`` of a trained run, at the run's settings but those it changes), or from
the settings a guided stylization recorded in its checkpoint (the viewer's Apply lambda and the
report's lambda strip, which redo it at another lambda)."""

from __future__ import annotations

import dataclasses

from picawarp.stylize.guided import GuidedConfig
from picawarp.stylize.learned import StylizeConfig
from picawarp.train.config import TrainConfig


def guided_config(cfg: TrainConfig, **changes) -> GuidedConfig:
    """The guided method's settings of a run trained with ``cfg`` (its resolved configuration),
    with ``changes`` (GuidedConfig fields; None values change nothing). Its stage-2 steps are
    the iteration cap where its stage 2 was the guided one, else the method's own."""
    iters = max(1, cfg.stage2_iters) if cfg.stage2 == "guided" else GuidedConfig.max_cubify_iters
    base = GuidedConfig(lam=cfg.guided_lambda, regions=[list(r) for r in cfg.lambda_regions],
                        pins=[list(p) for p in cfg.pins],
                        rotation=None if cfg.cube_rotation is None else list(cfg.cube_rotation),
                        res=cfg.stylize_res, max_cubify_iters=iters,
                        denoise_iters=cfg.denoise_iters, smooth=cfg.smooth_steps)
    return _changed(base, changes)


def recorded_guided_config(recorded: dict | None, cfg: TrainConfig, **changes) -> GuidedConfig:
    """The settings a guided stylization recorded (its checkpoint's ``stylize_config``), else
    (None: no guided stylization yet) those of the run trained with ``cfg``; with ``changes``."""
    if recorded is None:
        return guided_config(cfg, **changes)
    known = {f.name for f in dataclasses.fields(GuidedConfig)}
    return _changed(GuidedConfig(**{k: v for k, v in recorded.items() if k in known}), changes)


def deform_config(cfg: TrainConfig, **changes) -> StylizeConfig:
    """The learnt deformation's settings of a run trained with ``cfg``, with ``changes`` (its
    steps: the run's where its stage 2 was the deformation, else the method's own)."""
    iters = max(1, cfg.stage2_iters) if cfg.stage2 == "deform" else StylizeConfig.iters
    base = StylizeConfig(lam=cfg.stylize_lambda, iters=iters, res=cfg.stylize_res, seed=cfg.seed)
    return _changed(base, changes)


def _changed(settings, changes: dict):
    return dataclasses.replace(settings, **{k: v for k, v in changes.items() if v is not None})
