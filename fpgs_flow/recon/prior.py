"""A global prior (CityGaussian): a trained store that blocks or a whole
scene fine-tune instead of starting from points."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fpgs_flow.errors import UserInputError

from ..gaussians.store import GaussianStore

from ..gaussians.tensors import GaussianTensors


def in_box(xyz: np.ndarray, box: Sequence[float]) -> np.ndarray:
    """Which points lie in the world-axis box (xmin ymin zmin xmax ymax zmax)."""
    return np.all((xyz >= np.asarray(box[:3])) & (xyz <= np.asarray(box[3:])), axis=1)


@dataclass
class Prior:
    gaussians: GaussianTensors
    #: iterations the prior was trained (the fine-tune's schedule_offset)
    trained_iterations: int
    #: SH degree it reached (the fine-tune's initial_sh_degree)
    sh_degree: int


def load_prior(path: str | Path, box: Sequence[float] | None = None,
               block_boxes: Sequence[Sequence[float]] = ()) -> Prior:
    """The prior's Gaussians to fine-tune; ``path`` is a store or a folder
    holding ``store``. With ``box`` (a block's expanded box), those in it
    plus those beyond every one of ``block_boxes`` (sky and far background,
    which the block's views see too; the merge keeps them by core). Raises
    ValueError (naming the store) for an unfinished checkpoint, a dynamic
    store or an empty crop."""
    path = Path(path)
    folder = path / "store" if not (path / "zarr.json").is_file() and (path / "store").is_dir() else path
    try:
        store = GaussianStore.open(folder)
    except (FileNotFoundError, ValueError) as exc:
        raise UserInputError(f"prior {folder}: {exc}") from exc
    attrs = store.attrs
    if attrs.get("complete") is False:
        raise UserInputError(f"prior {folder}: an unfinished training checkpoint, not a trained scene")
    fields = [f for f in ("means", "quats", "log_scales", "opacity_logits", "sh_dc", "sh_rest", "instance_id")
              if f in store.fields]
    data = store.read(fields)
    if "instance_id" in data and bool((data["instance_id"] >= 0).any()):
        raise UserInputError(f"prior {folder}: has dynamic instances; a prior must be a static scene")
    data.pop("instance_id", None)
    if box is not None:
        xyz = data["means"]
        elsewhere = np.zeros(len(xyz), bool)
        for other in block_boxes:
            elsewhere |= in_box(xyz, other)
        keep = in_box(xyz, box) | ~elsewhere
        if not keep.any():
            raise UserInputError(f"prior {folder}: no Gaussian lies in the block's box {list(box)}")
        data = {k: v[keep] for k, v in data.items()}
    return Prior(GaussianTensors.from_arrays(data), int(attrs.get("trained_iterations", attrs.get("iteration", 0))),
                 int(attrs.get("active_sh_degree", store.sh_degree)))
