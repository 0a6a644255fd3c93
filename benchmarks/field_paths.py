"""The field's computation paths as benchmark options, shared by the benchmark scripts:
``--fused-layers`` (``auto``: the field decides, on CUDA under bf16 autocast; ``on``; ``off``),
the default of ``RadianceField`` unless given."""

SWITCH = {"auto": None, "on": True, "off": False}

# RadianceField attribute: (option, default, help)
PATHS = {
    "fused_layers": ("--fused-layers", "auto", "GEMM + ReLU epilogue layers (auto: on CUDA in "
                     "bf16; off: plain layers, as before 2026-12-14)"),
}


def add_options(parser) -> None:
    for option, default, text in PATHS.values():
        parser.add_argument(option, default=default, choices=list(SWITCH), help=text)


def apply(field, args, plain: bool = False) -> None:
    """Set the field's paths from the options (``plain``: torch's plain layers everywhere, the
    seed's pipeline)."""
    for attribute in PATHS:
        setattr(field, attribute, False if plain else SWITCH[getattr(args, attribute)])
