"""The weight files a stage reads, as external inputs of its key.

A weights file is found through the stage's params, ``FPGS_FLOW_WEIGHTS`` or
the user cache (:func:`fpgs_flow.style.weights.resolve_weight`), outside the
project: it is keyed by name (``@mlp_vgg``), not by its place, so a moved
project keeps its keys while another file under the same name changes them.
A file looked for and absent is keyed as absent (``vgg_normalised``: the
dictionary falls back to another encoder without it).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pydantic import BaseModel


def _weight(name: str, configured: str | None) -> Path | None:
    from fpgs_flow.style.weights import WeightsNotFoundError, resolve_weight

    try:  # never downloads at plan time; the task reports a file it cannot find
        return resolve_weight(name, configured, allow_download=False)
    except (WeightsNotFoundError, OSError, ValueError):
        return None


def style_net_weights(params: BaseModel, dataset: Mapping[str, Any] | None = None,
                      partition: Mapping[str, str] | None = None) -> dict[str, Path | None]:
    """MLP VGGNet and D_VGG (``load_style_nets``) of a stage with the
    ``mlp_vgg`` and ``decoder`` params."""
    return {"mlp_vgg": _weight("mlp_vgg", getattr(params, "mlp_vgg", None)),
            "decoder": _weight("decoder", getattr(params, "decoder", None))}


def encoder_weights(params: BaseModel) -> dict[str, Path | None]:
    """The semantic encoder's weights file of a stage with an ``encoder``
    param (none for the labels encoder)."""
    from fpgs_flow.semantics.encoders import weights_file_for

    enc = getattr(params, "encoder", None)
    if enc is None:
        return {}
    try:
        w = weights_file_for(enc)
    except (OSError, ValueError):
        return {}
    if not w:
        return {}
    return {f"encoder:{Path(w).name}": Path(w) if Path(w).is_file() else None}


def dictionary_weights(params: BaseModel, dataset: Mapping[str, Any] | None = None,
                       partition: Mapping[str, str] | None = None) -> dict[str, Path | None]:
    """``style_dictionary``: the style nets, the reference encoder's CNN VGG19
    (used when found) and the semantic encoder's weights."""
    out = style_net_weights(params)
    out["vgg_normalised"] = _weight("vgg_normalised", getattr(params, "cnn_vgg", None))
    if getattr(params, "semantic", True):
        out.update(encoder_weights(params))
    return out
