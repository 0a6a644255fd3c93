"""Train a NeRF: Warp ray sampling and compositing around a torch MLP.

With no arguments it trains on the built-in scene on the best device available, stylizes it
(stage 2, guided: Liu & Jacobson's cubic stylization; --stage2 off for stage 1 alone) and
writes the run to runs/latest: checkpoints, test renders, side-by-side pictures, a turntable,
metrics.json and report/ (stage 1 | stylized, a strip over lambda). ``--data PATH`` trains on
a NeRF-synthetic folder or a capture (nerfstudio / instant-NGP transforms.json, a COLMAP
model), ``--mesh FILE`` on renders of a mesh. A run folder is never overwritten unless asked
(``--overwrite``); ``--resume`` goes on.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from picawarp import checks
from picawarp.cli import common
from picawarp.train import config
from picawarp.train.checkpoint import CHECKPOINT, field_from_state, load_checkpoint
from picawarp.train.run import new_run, resume_run, train
from picawarp.warp_ops import bridge


def build_parser() -> common.ArgumentParser:
    p = common.ArgumentParser(prog="python -m picawarp.train", description=__doc__.split("\n\n")[0],
                           formatter_class=common.formatter,
                           epilog="Outputs in OUT: checkpoint.pt, metrics.json, test/ (renders), "
                                  "compare_*.png (ground truth | render | depth), turntable.gif, "
                                  "log.csv (a row every 25 steps, val_psnr every val_every), "
                                  "curves.png. Videos: python -m picawarp.render OUT.")
    groups = config.add_arguments(p)
    out = groups["output"]
    out.add_argument("--resume", action="store_true",
                     help="continue the run in --out from its checkpoint (its configuration is "
                          "kept; --iters may raise the step count); on the CPU, a run bounded "
                          "by steps ends exactly as it would have uninterrupted")
    out.add_argument("--overwrite", action="store_true", help="replace an existing run in --out")
    more = p.add_argument_group("advanced settings")
    more.add_argument("--config", metavar="FILE",
                      help="a JSON object of settings by name (any option above, and the advanced "
                           "ones); options given on the command line win")
    more.add_argument("--help-advanced", action=_AdvancedHelp,
                      help="list the advanced settings with their defaults, and exit")
    return p


class _AdvancedHelp(argparse.Action):
    def __init__(self, option_strings, dest, **kwargs):
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        print(config.advanced_help())
        parser.exit()


def apply_config_file(cfg: config.TrainConfig, path, argv: list[str]) -> None:
    """Settings of a --config file into ``cfg``, except options given on the command line."""
    for name, value in config.from_file(path).items():
        if name in config.COMMAND_LINE and _given(argv, *config.option_flags(name)):
            continue
        setattr(cfg, name, value)


def _given(argv: list[str], *flags: str) -> bool:
    return any(a == f or a.startswith(f + "=") for a in argv for f in flags)


RESUME_MAY_CHANGE = ("out", "iters", "stage2_iters", "tensorboard")  # what --resume takes from the command line


def check_resume_options(cfg: config.TrainConfig, saved: config.TrainConfig, argv: list[str]) -> None:
    """--resume continues a run with the configuration it recorded: an option given beside it
    with another value would be ignored, so it is refused (one line, naming the options)."""
    conflicts = []
    for name in sorted(config.COMMAND_LINE - set(RESUME_MAY_CHANGE)):
        if _given(argv, *config.option_flags(name)) and getattr(cfg, name) != getattr(saved, name):
            conflicts.append(f"{config.option_flags(name)[0]} {getattr(cfg, name)!r} (the run has "
                             f"{getattr(saved, name)!r})")
    if conflicts:
        raise checks.UserError("--resume continues the run with its own configuration; these "
                               "options differ from it: " + "; ".join(conflicts) +
                               " (start a new run with --out, or --overwrite this one)")


def open_run(args, argv: list[str]) -> tuple[config.TrainConfig, Path, dict | None, dict | None]:
    """The configuration, run folder, --resume state and --init state of this invocation."""
    cfg = config.from_namespace(args)
    if args.config and args.resume:
        raise checks.UserError("--resume continues the run with the configuration it recorded: "
                               "leave out --config (or start a new run with it)")
    if args.config:
        apply_config_file(cfg, args.config, argv)
    if args.resume:
        state = load_checkpoint(Path(cfg.out) / CHECKPOINT)
        field_from_state(state, source=Path(cfg.out) / CHECKPOINT)  # a malformed one: a one-line error
        check_resume_options(cfg, config.TrainConfig.from_dict(state["config"]), argv)
        saved, run, state = resume_run(
            cfg.out, iters=cfg.iters if _given(argv, "--iters", "--stage1-iters") else None,
            stage2_iters=cfg.stage2_iters if _given(argv, "--stage2-iters") else None,
            tensorboard=cfg.tensorboard if _given(argv, "--tensorboard") else None, state=state)
        return saved, run, state, None
    run, init = new_run(cfg, overwrite=args.overwrite,
                        iters_given=_given(argv, "--iters", "--stage1-iters"))
    return cfg, run, None, init


@common.main_wrapper
def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    bridge.init_warp()
    cfg, run, state, init = open_run(args, argv)
    metrics = train(cfg, run, state, init)
    stages = metrics["stages"]
    method = stages.get("stage2_method")
    if method in stages:  # guided or deform: a stylization of the stage-1 field
        s, first = stages[method], stages.get("stage1", {})
        before = (f"stage 1: test PSNR {first['test_psnr']:.2f} dB after {first['iterations']} "
                  f"steps ({metrics['train_seconds']:.0f} s on {metrics['device']}); "
                  if "test_psnr" in first else "")
        print(f"{before}stylized ({method}): mesh cubeness {s['cubeness_before']:.3f} -> "
              f"{s['cubeness_after']:.3f}, test PSNR against the unstylized views "
              f"{metrics['test_psnr']:.2f} dB; run in {run}")
    else:
        print(f"test PSNR {metrics['test_psnr']:.2f} dB after {metrics['iterations']} steps "
              f"({metrics['train_seconds']:.0f} s on {metrics['device']}); run in {run}")
    print(wall_time_line(metrics.get("wall_seconds", {})))
    return 0


def wall_time_line(seconds: dict) -> str:
    """'wall time: dataset and setup 4 s, stage 1 85 s, ...; total 3 min 12 s'."""
    total = sum(seconds.values())
    parts = ", ".join(f"{part} {s:.0f} s" for part, s in seconds.items())
    return f"wall time: {parts}; total {int(total // 60)} min {total % 60:.0f} s"


if __name__ == "__main__":
    main()
