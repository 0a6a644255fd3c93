"""The training configuration: one dataclass shared by the CLI, the checkpoint and metrics.json.

Every field carries its help text and its argparse type in ``metadata``, so ``--help`` and the
parser are generated from this one place and can't drift from what the trainer reads.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from dataclasses import dataclass, field

from picawarp import checks
from picawarp.data.up_axis import UP_CHOICES


def option(default, help, type=None, choices=None, nargs=None, flag=None, metavar=None,
           repeat=False, const=None):
    """A field with its command-line option; ``repeat``: the option may be given several times
    (a list of its values, each ``nargs`` numbers); ``const``: the value of the option given
    alone (``--tensorboard`` for ``--tensorboard yes``)."""
    metadata = dict(help=help, type=type, choices=choices, nargs=nargs, flag=flag,
                    metavar=metavar, repeat=repeat, const=const)
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata=metadata)
    return field(default=default, metadata=metadata)


def threshold_arg(text: str) -> float | str:
    """argparse type of ``--grad-threshold``: a number >= 0 or ``mean``."""
    import argparse

    if text == "mean":
        return text
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number or 'mean'") from None
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be a number >= 0 or 'mean'")
    return value


@dataclass
class TrainConfig:
    # --- data --------------------------------------------------------------------------------
    data: str = option(None, "a NeRF-synthetic folder (transforms_{train,val,test}.json), a "
                             "capture: nerfstudio or instant-NGP transforms.json (the file or its "
                             "folder), or a COLMAP folder (sparse/0/ + images/); default: the "
                             "built-in scene", type=str, metavar="PATH")
    mesh: str = option(None, "a mesh file (OBJ/PLY/OFF/STL/GLB): rendered into OUT/dataset first", type=str)
    up: str = option("auto", "--mesh's axis that points up, turned to +Z before it is rendered "
                             "(every picture is +Z up): +x -x +y -y +z -z, or auto "
                             "(the format's convention, +y for OBJ/glTF/GLB and +z for the "
                             "others, where the mesh stands on a base that way up; else the "
                             "axis along which it stands on the widest base)",
                     choices=list(UP_CHOICES), metavar="AXIS")
    res: int = option(128, "image width and height of the built-in scene or of --mesh renders",
                      type=checks.positive_int)
    downscale: int = option(1, "load --data images downscaled by this integer factor",
                            type=checks.positive_int)
    background: str = option("white", "background the RGBA images are composited on and the "
                                      "renderer shows behind the scene", choices=["white", "black"])
    train_background: str = option("auto", "the background training rays are composited on: "
                                           "fixed (--background), random (a random colour per "
                                           "ray, the images recomposited on it where they have "
                                           "alpha; as instant-NGP and nerfacc train), or auto "
                                           "(random for the hash field, fixed for the mlp field)",
                                   choices=["auto", "fixed", "random"])
    box: list = option(None, "scene box lo_x lo_y lo_z hi_x hi_y hi_z; default: the dataset's "
                             "own box if it names one, else [-1.5, 1.5]^3", type=checks.finite_float,
                       nargs=6)
    capture_box: list = option(None, "a capture's object bound lo_x lo_y lo_z hi_x hi_y hi_z in the "
                                     "capture's own coordinates (the scene box is fitted around it "
                                     "and nothing outside is modelled); default: from the masks, "
                                     "the sparse points or the cameras", type=checks.finite_float,
                               nargs=6)
    background_model: str = option("auto", "what the cameras see outside the scene box: on (a "
                                           "background model, picawarp.nerf.background: a small "
                                           "field of contracted space beyond the box, trained "
                                           "with the object's; the box holds the object alone), "
                                           "off (the box explains every pixel, on --background), "
                                           "or auto (on where no training pixel is transparent: "
                                           "photos without masks; off for images with alpha)",
                                   choices=["auto", "on", "off"])
    background_kind: str = option("field", "background model: field (density and colour of "
                                           "contracted space, sampled in disparity beyond the "
                                           "box) or directional (a colour of the view direction "
                                           "alone, an environment map at infinity)",
                                  choices=["field", "directional"])
    background_samples: int = option(24, "background model (field): samples a ray beyond the box",
                                     type=checks.positive_int)
    background_view_dependent: bool = option(False, "background model (field): its colour "
                                                    "depends on the view direction too (no: "
                                                    "diffuse, the same from every direction)",
                                             type=checks.yes_no)
    background_lr: float = option(1e-2, "background model: Adam's learning rate at the start "
                                        "(its own optimizer, decaying as the field's)",
                                  type=checks.positive_float)
    # --- model -------------------------------------------------------------------------------
    field: str = option("auto", "the radiance field: hash (instant-NGP's multiresolution hash "
                                "encoding, Warp kernels, and two small MLPs), mlp (NeRF's "
                                "positional encoding and 8-layer MLP; --width, --depth), or "
                                "auto (mlp: its surface, which stage 2 stylizes, is the "
                                "smoother; the hash field trains faster: docs/benchmarks.md)",
                  choices=["auto", "hash", "mlp"])
    hash_levels: int = option(16, "hash field: levels L of the encoding", type=checks.positive_int)
    hash_features: int = option(2, "hash field: features F per level", type=checks.positive_int)
    hash_log2_table: int = option(0, "hash field: log2 of the rows T of each hashed level "
                                     "(0: 19 on CUDA, instant-NGP's; 15 on the CPU, where a "
                                     "level's table then fits a core's cache)",
                                  type=checks.nonnegative_int)
    hash_min_res: int = option(16, "hash field: the coarsest level's cells per axis",
                               type=checks.positive_int)
    hash_max_res: int = option(0, "hash field: the finest level's cells per axis, over the "
                                  "scene box (0: 4 per pixel of the images' larger side, within "
                                  "128..2048: 256 for 64-pixel images, 2048 for 800)",
                               type=checks.nonnegative_int)
    hash_hidden: int = option(64, "hash field: hidden units of its density and colour MLPs",
                              type=checks.positive_int)
    width: int = option(128, "mlp field: hidden units per layer", type=checks.positive_int)
    depth: int = option(8, "mlp field: layers of the position branch (skip of the encoded x after half)",
                        type=checks.positive_int)
    pos_freqs: int = option(10, "positional-encoding frequencies of x", type=checks.nonnegative_int)
    dir_freqs: int = option(4, "positional-encoding frequencies of the view direction",
                            type=checks.nonnegative_int)
    density_activation: str = option("auto", "activation of sigma: relu (NeRF), softplus "
                                             "(smooth), trunc_exp (instant-NGP's; hash field "
                                             "only), or auto (relu for the mlp field, softplus "
                                             "for the hash field: trunc_exp's ever sharper "
                                             "surfaces lose PSNR as training goes on)",
                                     choices=["auto", "relu", "softplus", "trunc_exp"])
    # --- optimization ------------------------------------------------------------------------
    iters: int = option(0, "steps of stage 1 (vanilla NeRF); 0: the field's, 4800 for the hash "
                           "field and 2400 for the mlp field",
                        type=checks.nonnegative_int, flag=("--iters", "--stage1-iters"))
    rays: int = option(512, "rays per batch, drawn from all training images (occupancy sampler: "
                            "of the first batch; then the batch_samples setting sets it)", type=checks.positive_int)
    samples: int = option(32, "stratified samples per ray (64 or more for 800x800 scenes)",
                          type=checks.positive_int)
    sampler: str = option("occupancy", "stratified: samples in bins on every ray; occupancy: fixed "
                                        "steps through the cells an occupancy grid marks occupied, "
                                        "with early ray termination", choices=["stratified", "occupancy"])
    occ_res: int = option(0, "occupancy grid cells per axis (0: 128 on CUDA, 48 on CPU)",
                          type=checks.nonnegative_int)
    occ_update_every: int = option(0, "occupancy grid: steps between its updates from the field's "
                                      "density (0: 16, instant-ngp's)", type=checks.nonnegative_int)
    occ_warmup: int = option(None, "occupancy grid: first steps in which its updates evaluate every "
                                   "cell, not a quarter of them plus the occupied ones (default: "
                                   "256, instant-ngp's)", type=checks.nonnegative_int)
    march_steps: int = option(0, "occupancy sampler: marching steps across the scene box's "
                                 "diagonal (step = diagonal / this; 0: the image size, "
                                 "within 128..1024, so that a step is about a pixel's footprint)",
                              type=checks.nonnegative_int)
    batch_samples: int = option(0, "occupancy sampler: samples per batch; the rays per batch adapt "
                                   "to keep it (0: 8192 on CPU, 262144 on CUDA)",
                                type=checks.nonnegative_int)
    early_stop: float = option(None, "occupancy sampler: a ray stops once its transmittance is "
                                     "below this (0: never; default: 1e-2 on CUDA, 1e-4 on CPU)",
                               type=checks.unit_float)
    early_stop_prefix: float = option(None, "occupancy sampler: early termination's no-grad "
                                            "density pass sees each ray's first F x (samples a "
                                            "ray that meets anything keeps) marched samples, at "
                                            "least 16; a ray that does not stop within them "
                                            "keeps all its samples (0: the pass sees every "
                                            "marched sample; default: 2 on CUDA, 0 on CPU)",
                                      type=checks.nonnegative_float, metavar="F")
    early_stop_from: str = option(None, "occupancy sampler, training steps: where early "
                                         "termination's density comes from: a no-grad pass of "
                                         "the field over the marched samples (field), or the "
                                         "occupancy grid's own per-cell estimate as rays march "
                                         "(grid: no pass; each ray keeps a cell diagonal's "
                                         "samples past the grid's stop). Default: grid on the "
                                         "CPU, field on CUDA. Renders always stop by the field",
                                  choices=["field", "grid"])
    max_seconds: float = option(0.0, "wall-clock training budget in seconds (0: none): the run "
                                     "stops at the budget (or at --iters, if given too, whichever "
                                     "comes first), and the learning-rate schedule follows the budget; "
                                     "the first step (Warp's kernel compilation on a cold cache, "
                                     "CUDA graph captures) is not counted",
                                type=checks.nonnegative_float)
    precision: str = option("auto", "arithmetic of the MLP in stage 1: bf16 (autocast: bfloat16 "
                                    "matmuls, float32 weights and outputs), fp32, or auto (bf16 "
                                    "where the CPU has AMX/AVX512-BF16 or the GPU has bf16 tensor "
                                    "cores)", choices=["auto", "fp32", "bf16"])
    cuda_graphs: bool = option(True, "on CUDA, replay the MLP's training forward/backward and its "
                                     "density passes as CUDA graphs (fixed batch shapes; removes "
                                     "the kernel-launch overhead that bounds a step)", type=checks.yes_no)
    compile: bool = option(False, "on CUDA with cuda_graphs, capture torch.compile's build "
                                  "of the MLP passes (needs Triton; seconds of compiling in the "
                                  "first step)",
                           type=checks.yes_no)
    lr: float = option(0.0, "Adam learning rate at the start (0: 1e-2 for the hash "
                            "field; for the mlp field 6e-3 with the occupancy sampler, 2e-3 "
                            "with stratified samples)",
                       type=checks.nonnegative_float)
    lr_final: float = option(1e-4, "learning rate at the last step (exponential decay)",
                             type=checks.positive_float)
    warmup: int = option(30, "steps of linear learning-rate warm-up", type=checks.nonnegative_int)
    adam_beta2: float = option(0.99, "Adam's beta2 (instant-ngp's 0.99)", type=checks.positive_float)
    seed: int = option(0, "random seed (weights, batches, samples)", type=checks.seed_int)
    device: str = option("auto", "cpu, cuda, or auto (cuda where torch and Warp both see one)",
                         choices=["auto", "cpu", "cuda"])
    # --- stage 2: cubic stylization ---------------------------------------------------------
    stage2: str = option("guided", "the stylization after stage 1. guided: Liu & Jacobson's cubic "
                                   "stylization of the field's extracted, denoised surface; the "
                                   "stylized field's density is that surface's own, its colour "
                                   "the stage-1 field's carried along. deform: a deformation "
                                   "learnt from the cubeness of the rotated surface normals + "
                                   "ARAP. original: PicaNeRF's L_NeRF + lambda L_n on the field "
                                   "itself (docs/stylization.md). off: stage 1 only",
                         choices=["guided", "deform", "original", "off"])
    stage2_iters: int = option(0, "steps of stage 2 (0: the method's own: guided at most 1000 "
                                  "Liu & Jacobson iterations, stopping when converged; deform "
                                  "300; original 200)", type=checks.nonnegative_int)
    guided_lambda: float = option(0.2, "guided: the cubeness strength, Liu & Jacobson's lambda on "
                                       "the unit box (0: none; 0.2 the paper's default; 1-2 strong)",
                                  type=checks.nonnegative_float, flag=("--lambda", "--guided-lambda"),
                                  metavar="LAMBDA")
    lambda_regions: list = option([], "guided: lambda L inside the box lo_x lo_y lo_z hi_x hi_y "
                                      "hi_z (scene coordinates, as --box); repeat for more boxes, "
                                      "a later one wins where they overlap",
                                  type=checks.finite_float, nargs=7, repeat=True, flag="--lambda-region",
                                  metavar=("X0", "Y0", "Z0", "X1", "Y1", "Z1", "L"))
    pins: list = option([], "guided: the surface inside the box lo_x lo_y lo_z hi_x hi_y hi_z "
                            "does not move; repeat for more boxes", type=checks.finite_float, nargs=6, repeat=True,
                        flag="--pin", metavar=("X0", "Y0", "Z0", "X1", "Y1", "Z1"))
    cube_rotation: list = option(None, "guided: the cube's orientation, turns in degrees about x, "
                                       "then y, then z (default: the scene's axes)", type=checks.finite_float,
                                 nargs=3, metavar=("RX", "RY", "RZ"))
    stylize_res: int = option(128, "guided, deform: lattice of the stage-1 surface extraction "
                                   "(guided: and of the stylized field's distance and colour maps)",
                              type=checks.positive_int)
    denoise_iters: int = option(10, "guided: iterations of the bilateral normal filter on the "
                                    "stage-1 surface before it is stylized (0: none)",
                                type=checks.nonnegative_int)
    smooth_steps: float = option(1.0, "guided: the Gaussian (in lattice steps) the stage-1 density "
                                      "is smoothed by before its surface is extracted (0: none)",
                                 type=checks.nonnegative_float)
    stylize_lambda: float = option(1.0, "deform: weight of the cubeness term against ARAP",
                                   type=checks.nonnegative_float)
    init: str = option(None, "start stage 2 from this stage-1 checkpoint (its data and model "
                             "options are used; stage 1 is skipped)", type=str, metavar="CKPT")
    pica_weight: float = option(1e-3, "original: lambda, the weight of the cubeness term L_n",
                                type=checks.nonnegative_float)
    grid: int = option(64, "G: cells per axis of the cubeness grid", type=checks.positive_int)
    grid_width: float = option(0.0, "W: the cubeness grid covers [-W/2, W/2]^3 (0: the scene "
                                    "box's largest extent)", type=checks.nonnegative_float)
    grad_threshold: str = option("mean", "s: |grad sigma| at or below which a cell's normal is 0: "
                                         "a number >= 0, or mean (the grid's mean |grad sigma| at "
                                         "that step)", type=threshold_arg)
    grad_mode: str = option("fd", "how grad sigma is computed: fd (central differences, first-"
                                  "order autograd) or autograd (double backward)",
                            choices=["fd", "autograd"])
    fd_step: float = option(0.0, "h of the central differences (0: half a cell, W / 2G)",
                            type=checks.nonnegative_float)
    grid_chunk: int = option(8192, "cells per forward/backward chunk of the grid pass (sets the "
                                   "peak memory, whatever G is)", type=checks.positive_int)
    grid_cells: str = option("auto", "original: the cells L_n is evaluated in: all of the grid "
                                     "(as PicaNeRF), occupied: only those near the cells the "
                                     "occupancy grid marks occupied (--sampler occupancy; "
                                     "nearly the same L_n, since empty space has almost no "
                                     "density gradient), or auto: occupied with the occupancy "
                                     "sampler, else all",
                             choices=["auto", "all", "occupied"])
    pica_every: int = option(1, "apply L_n every k steps of stage 2", type=checks.positive_int)
    stage2_lr: float = option(5e-4, "learning rate at the start of stage 2 (decays to "
                                    "lr_final)", type=checks.positive_float)
    # --- outputs -----------------------------------------------------------------------------
    out: str = option("runs/latest", "run folder: checkpoints, renders, metrics.json", type=str,
                      metavar="DIR")
    ckpt_every: int = option(500, "write a checkpoint every K steps (and at the end)",
                             type=checks.positive_int)
    test_views: int = option(0, "render this many test views at the end (0: all)",
                             type=checks.nonnegative_int)
    turntable_frames: int = option(36, "frames of the turntable GIF (0: none)",
                                   type=checks.nonnegative_int)
    tensorboard: bool = option(False, "also log the training curves to TensorBoard in "
                                      "OUT/tensorboard (needs the tensorboard package)",
                               type=checks.yes_no, const=True)
    val_every: int = option(250, "steps between two validation PSNRs (log.csv's val_psnr, "
                                 "curves.png): the first val_views views of the val split "
                                 "rendered at most val_size pixels across (0: none)",
                            type=checks.nonnegative_int)
    val_views: int = option(2, "views of the val split each validation renders",
                            type=checks.positive_int)
    val_size: int = option(64, "validation renders: the val images downscaled by the smallest "
                               "integer factor that makes them at most this many pixels across",
                           type=checks.positive_int)
    report: bool = option(True, "after a two-stage run, write OUT/report/ (meshes, metrics and "
                                "pictures before | after)", type=checks.yes_no)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        d = {"background_model": "off", "up": "+z", **d}  # (checkpoints from before them: none, +z)
        return cls(**{k: v for k, v in d.items() if k in names})


# The options of `python -m picawarp.train --help`, by group. Every other field is an advanced
# setting (an experiment's knob): it is given in a JSON file with --config, and listed with
# its meaning and default by --help-advanced.
GROUPS = {
    "data": ["data", "mesh", "up", "res", "downscale", "background", "box", "capture_box"],
    "model": ["field", "width", "depth", "density_activation"],
    "training": ["iters", "max_seconds", "lr", "sampler", "seed", "device"],
    "stylization (stage 2)": ["stage2", "guided_lambda", "lambda_regions", "pins", "cube_rotation",
                              "stage2_iters", "init"],
    "output": ["out", "test_views", "turntable_frames", "report", "tensorboard"],
}
COMMAND_LINE = {name for names in GROUPS.values() for name in names}


def option_flags(name: str, cls=TrainConfig) -> tuple:
    """The command-line flags of setting ``name`` (``--iters``, ``--stage1-iters``)."""
    flag = next(f for f in dataclasses.fields(cls) if f.name == name).metadata.get("flag")
    flag = flag or "--" + name.replace("_", "-")
    return (flag,) if isinstance(flag, str) else tuple(flag)


# The largest value of each setting that sizes work or memory: beyond it a run would not finish
# (or fit) on any machine picawarp runs on, so it is refused before any work, naming the option.
LIMITS = {"res": 16384, "downscale": 64, "hash_levels": 32, "hash_features": 8,
          "hash_log2_table": 26, "hash_min_res": 65536, "hash_max_res": 65536, "hash_hidden": 1024,
          "width": 4096, "depth": 64, "pos_freqs": 24, "dir_freqs": 16, "rays": 1 << 24,
          "samples": 4096, "occ_res": 1024, "march_steps": 16384, "batch_samples": 1 << 28,
          "background_samples": 1024, "warmup": 10**8, "stage2_iters": 10**7, "stylize_res": 1024,
          "denoise_iters": 10**4, "grid": 4096, "grid_chunk": 1 << 26, "test_views": 10**5,
          "turntable_frames": 10**4, "val_views": 10**4, "val_size": 16384,
          "guided_lambda": checks.MAX_LAMBDA, "stylize_lambda": checks.MAX_LAMBDA}


def check_limits(cfg: TrainConfig) -> None:
    """UserError for a setting above its :data:`LIMITS` bound (its option named)."""
    for name, limit in LIMITS.items():
        value = getattr(cfg, name, None)
        if value is not None and value > limit:
            flag = option_flags(name)[0]
            raise checks.UserError(f"{flag} {value}: at most {limit:,} (a larger value would not "
                                   "finish or fit in memory)")
    # the allocations these settings size, against this machine's memory (0: the device's default)
    if cfg.occ_res:  # occupancy values and their update's copy (float32), the occupied bits
        checks.check_memory(float(cfg.occ_res) ** 3 * 9, f"a {cfg.occ_res}^3 occupancy grid", "occ_res")
    if cfg.hash_log2_table:  # each level's table, its gradient and Adam's two moments (float32)
        table = float(cfg.hash_levels) * 2.0 ** cfg.hash_log2_table * cfg.hash_features * 16
        checks.check_memory(table, f"a hash table of {cfg.hash_levels} levels of 2^{cfg.hash_log2_table} "
                            "entries", "hash_log2_table")

def advanced_fields(cls=TrainConfig) -> list:
    return [f for f in dataclasses.fields(cls) if f.name not in COMMAND_LINE]


def add_arguments(parser: argparse.ArgumentParser, cls=TrainConfig) -> dict:
    """Add the command-line options of :data:`GROUPS` (default, type and help from each field's
    metadata), one argparse group each; returns the groups by title."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    groups = {}
    for title, names in GROUPS.items():
        groups[title] = parser.add_argument_group(title)
        for name in names:
            _add_field(groups[title], fields[name])
    return groups


def advanced_help(cls=TrainConfig) -> str:
    """The advanced settings, one a line: name, default and meaning."""
    lines = ["advanced settings (a JSON object of these names in --config FILE):"]
    for f in advanced_fields(cls):
        default = f.default_factory() if f.default is dataclasses.MISSING else f.default
        lines.append(f"  {f.name} (default: {default!r}): {f.metadata['help'].replace('%%', '%')}")
    return "\n".join(lines)


def from_file(path, cls=TrainConfig) -> dict:
    """The settings of a --config JSON file (an object of field names), each checked as its
    command-line option would be; a bad file or value raises a one-line UserError."""
    import json

    try:
        values = json.loads(open(path, encoding="utf-8").read())
    except OSError as e:
        raise checks.UserError(f"--config {path}: cannot read it ({e.strerror})") from None
    except ValueError as e:
        raise checks.UserError(f"--config {path}: not JSON ({e})") from None
    except RecursionError:
        raise checks.UserError(f"--config {path}: JSON nested too deeply to be settings") from None
    if not isinstance(values, dict):
        raise checks.UserError(f"--config {path}: expected a JSON object of settings")
    return checked_settings(values, f"--config {path}", cls)


def checked_settings(values: dict, source: str = "settings", cls=TrainConfig) -> dict:
    """``values`` (field name -> value), each checked as its command-line option would be; an
    unknown name or a bad value raises a one-line UserError beginning with ``source``."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    out = {}
    for name, value in values.items():
        if name not in fields:
            raise checks.UserError(f"{source}: unknown setting {name!r}")
        try:
            out[name] = _checked(fields[name], value)
        except (argparse.ArgumentTypeError, ValueError, TypeError) as e:
            raise checks.UserError(f"{source}: {name}: {e}") from None
    return out


def _checked(f: dataclasses.Field, value):
    m = f.metadata
    if value is None:
        return None
    if m.get("repeat"):
        if not isinstance(value, list):
            raise ValueError(f"expected a list of lists of {m['nargs']} values")
        return [_checked_list(m, v) for v in value]
    if m.get("nargs"):
        return _checked_list(m, value)
    if isinstance(f.default, bool) and isinstance(value, bool):
        return value
    if isinstance(value, (list, dict)):
        raise ValueError(f"{value!r} is not a single value")
    value = m["type"](str(value)) if m.get("type") else value
    if m.get("choices") and value not in m["choices"]:
        raise ValueError(f"{value!r} is not one of {', '.join(m['choices'])}")
    return value


def _checked_list(m: dict, value) -> list:
    if not isinstance(value, list) or len(value) != m["nargs"]:
        raise ValueError(f"expected a list of {m['nargs']} values")
    return [m["type"](str(v)) for v in value]


def add_option(parser: argparse.ArgumentParser, name: str, cls=TrainConfig, **overrides) -> None:
    """Add the option of one config field (as :func:`add_arguments` does), e.g. to a benchmark;
    ``overrides`` replace argparse keywords such as ``default`` and ``help``."""
    _add_field(parser, next(f for f in dataclasses.fields(cls) if f.name == name), **overrides)


def _add_field(parser: argparse.ArgumentParser, f: dataclasses.Field, **overrides) -> None:
    m = f.metadata
    flags = m.get("flag") or "--" + f.name.replace("_", "-")
    flags = (flags,) if isinstance(flags, str) else flags
    default = f.default_factory() if f.default is dataclasses.MISSING else f.default
    kw = dict(dest=f.name, default=default, help=m["help"])
    if m.get("choices"):
        kw["choices"] = m["choices"]
    if m.get("type"):
        kw["type"] = m["type"]
    if m.get("nargs"):
        kw["nargs"] = m["nargs"]
        kw["metavar"] = "V"
    if m.get("repeat"):
        kw["action"] = "append"
        kw["default"] = None  # argparse appends to a given default list; None -> the field's
    if m.get("metavar"):
        kw["metavar"] = m["metavar"]
    if m.get("const") is not None:
        kw.update(nargs="?", const=m["const"], metavar="yes|no")
    parser.add_argument(*flags, **{**kw, **overrides})


def from_namespace(ns: argparse.Namespace, cls=TrainConfig):
    """The configuration of parsed options; a field without an option keeps its default."""
    def value(f):
        default = f.default_factory() if f.default is dataclasses.MISSING else f.default
        given = getattr(ns, f.name, default)
        return default if given is None and f.metadata.get("repeat") else given

    return cls(**{f.name: value(f) for f in dataclasses.fields(cls)})
