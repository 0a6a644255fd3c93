"""``--fused-layers`` as a benchmark option, shared by the benchmark scripts: ``auto`` (the
field's default: on CUDA under bf16 autocast), ``on`` or ``off``."""

SWITCH = {"auto": None, "on": True, "off": False}


def add_options(parser) -> None:
    parser.add_argument("--fused-layers", default="auto", choices=list(SWITCH),
                        help="GEMM + ReLU epilogue layers (auto: on CUDA in bf16; off: plain "
                             "layers, as before 2026-12-14)")


def apply(field, args, plain: bool = False) -> None:
    """Set the field's layers from the option (``plain``: torch's plain layers, the seed's
    pipeline)."""
    field.fused_layers = False if plain else SWITCH[args.fused_layers]
