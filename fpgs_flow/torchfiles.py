"""Reading a torch file the user names (weights, an autoencoder, a decoder)."""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

from fpgs_flow.errors import UserInputError

#: what torch.load raises for bytes it did not write: pickle and zip errors
#: (a truncated, empty or foreign file; the weights-only unpickler also pops an
#: empty stack or decodes text on foreign bytes), never for a sound torch file
_NOT_A_TORCH_FILE = (pickle.UnpicklingError, EOFError, RuntimeError, KeyError, IndexError, UnicodeDecodeError)


def torch_load(path: str | Path, **kwargs: Any) -> Any:
    """``torch.load(path, map_location="cpu", weights_only=True, **kwargs)``;
    a file torch cannot read is a UserInputError naming it (OSErrors pass)."""
    import torch

    kwargs = {"map_location": "cpu", "weights_only": True, **kwargs}
    try:
        return torch.load(str(path), **kwargs)
    except _NOT_A_TORCH_FILE as exc:
        detail = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise UserInputError(f"{path}: not a readable torch file ({type(exc).__name__}: {detail[:120]})") from exc
