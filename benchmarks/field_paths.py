"""The field's code paths as benchmark options, shared by the benchmark scripts:
``--fused-layers`` ``auto`` (the field's default: on CUDA under bf16 autocast), ``on`` or ``off``;
``--warp-encoding`` ``off`` (the default) or ``on``: the fused layers' input rows written by
one Warp kernel (``kernels/encoding.py``) instead of torch's sin, cos, copy and fill;
``--skip-in-place`` ``on`` (the default) or ``off``: the fused layers' skip input filled in
place by the layer before it, or concatenated (as before 2026-12-18);
``--compile`` (the trainer's ``--compile``: CUDA graphs of torch.compile's build of the passes),
which the scripts pass on to their ``TrainConfig``."""

SWITCH = {"auto": None, "on": True, "off": False}


def add_options(parser) -> None:
    parser.add_argument("--fused-layers", default="auto", choices=list(SWITCH),
                        help="GEMM + ReLU epilogue layers (auto: on CUDA in bf16; off: plain "
                             "layers, as before 2026-12-14)")
    parser.add_argument("--warp-encoding", default="off", choices=["off", "on"],
                        help="the fused layers' encoded inputs (CUDA, bf16) by one Warp kernel")
    parser.add_argument("--skip-in-place", default="on", choices=["off", "on"],
                        help="the fused layers' skip input [h, gamma(x), 0]: h written into "
                             "rows holding gamma(x) (on), or concatenated (off)")
    parser.add_argument("--compile", type=int, default=0, choices=[0, 1],
                        help="CUDA: capture torch.compile's build of the MLP passes (compiled in "
                             "the first run of the process: the warm-up of time_steps)")


def apply(field, args, plain: bool = False) -> None:
    """Set the field's layers from the option (``plain``: torch's plain layers, the seed's
    pipeline)."""
    field.fused_layers = False if plain else SWITCH[args.fused_layers]
    field.warp_encoding = not plain and args.warp_encoding == "on"
    field.skip_in_place = args.skip_in_place == "on"
