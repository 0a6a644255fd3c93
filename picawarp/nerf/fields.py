"""The field kinds a run can train, by the name the configuration and checkpoints use.

``mlp``: NeRF's positional encoding and 8-layer MLP (:mod:`picawarp.nerf.field`);
``hash``: instant-NGP's hash encoding and two small MLPs (:mod:`picawarp.nerf.hash_field`).
A checkpoint's ``field_config`` names its kind (``kind``; none: ``mlp``, as written before
there were two).
"""

from __future__ import annotations

from torch import nn

from picawarp.nerf.field import FieldConfig, RadianceField
from picawarp.nerf.hash_field import HashField, HashFieldConfig

KINDS = {"mlp": (RadianceField, FieldConfig), "hash": (HashField, HashFieldConfig)}


def field_kind(config: dict) -> str:
    return config.get("kind", "mlp")


def build_field(config: dict) -> nn.Module:
    """The field described by ``config`` (a ``field_config`` dict), freshly initialized.

    Raises KeyError for an unknown kind, TypeError for a setting the kind does not have."""
    kind = field_kind(config)
    if kind not in KINDS:
        raise KeyError(f"unknown field kind {kind!r} (known: {', '.join(KINDS)})")
    module, config_type = KINDS[kind]
    # FieldConfig has no kind (MLP checkpoints never recorded one); the others keep theirs
    settings = {k: v for k, v in config.items() if k != "kind" or kind != "mlp"}
    return module(config_type(**settings))
