"""The Gaussians one view can see, read from a spatially indexed store.

A view reads only the blocks of rows whose recorded bounds meet its frustum
(:meth:`GaussianStore.rows_in_frustum`), then drops the Gaussians whose own
3-sigma sphere misses it; moving instances (object coordinates) are always
kept. Rendering that subset gives the image of the whole scene: what is left
out cannot reach a pixel.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from .camera import Camera
from .spatial import boxes_in_frustum, frustum_planes, gaussian_extent
from .tensors import GaussianTensors

if TYPE_CHECKING:
    from .store import GaussianStore

#: the fields a render needs (plus latents / ids when the store has them)
RENDER_FIELDS = ("means", "quats", "log_scales", "opacity_logits", "sh_dc", "sh_rest", "latents", "instance_id", "block_id")


@dataclass
class ViewGaussians:
    gaussians: GaussianTensors
    #: (M,) int64 store row of each Gaussian in ``gaussians``
    rows: np.ndarray
    #: bytes this view read from the store
    bytes_read: int
    #: bytes of the Gaussians it kept (what it draws)
    bytes_drawn: int


def read_view(store: GaussianStore, camera: Camera, fields: tuple[str, ...] = RENDER_FIELDS, near: float = 0.01,
              device: Any = "cpu") -> ViewGaussians:
    """The store's Gaussians that may reach ``camera``'s image."""
    names = [f for f in fields if f in store.fields]
    for need in ("means", "log_scales"):
        if need not in names:
            names.append(need)
    before = store.bytes_read
    ranges = store.rows_in_frustum(camera, near)
    data = store.read_ranges(ranges, names)
    read = store.bytes_read - before
    rows = np.concatenate([np.arange(a, b, dtype=np.int64) for a, b in ranges]) if ranges else np.zeros(0, np.int64)
    lo, hi = gaussian_extent(data["means"], data["log_scales"])
    keep = boxes_in_frustum(lo, hi, frustum_planes(camera, near))
    if "instance_id" in data:
        keep |= data["instance_id"] >= 0
    data = {k: v[keep] for k, v in data.items()}
    drawn = int(sum(v.nbytes for v in data.values()))
    return ViewGaussians(GaussianTensors.from_arrays(data, device=device), rows[keep], read, drawn)
