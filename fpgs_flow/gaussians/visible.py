"""The Gaussians one view can see, read from a spatially indexed store.

A view reads only the blocks of rows whose recorded bounds meet its frustum
(:meth:`GaussianStore.rows_in_frustum`), then drops the Gaussians whose own
3-sigma sphere misses it; moving instances (object coordinates) are always
kept. Rendering that subset gives the image of the whole scene: what is left
out cannot reach a pixel. With a far limit (``far``, :mod:`.far`) the
frustum also has a far plane, and the renderer, given the same ``far``,
hides the same Gaussians of the whole scene.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from .camera import Camera
from .far import beyond_far, check_far
from .spatial import boxes_in_frustum, frustum_planes, gaussian_extent
from .tensors import GaussianTensors

if TYPE_CHECKING:
    from .store import GaussianStore

#: the fields a render needs (plus latents / ids when the store has them)
RENDER_FIELDS = ("means", "quats", "log_scales", "opacity_logits", "sh_dc", "sh_rest", "latents", "instance_id", "block_id")
#: what an RGB render reads: latents would double the bytes read
COLOUR_FIELDS = tuple(f for f in RENDER_FIELDS if f != "latents")


@dataclass
class ViewGaussians:
    gaussians: GaussianTensors
    #: (M,) int64 store row of each Gaussian in ``gaussians``
    rows: np.ndarray
    #: bytes this view read from the store
    bytes_read: int
    #: bytes of the Gaussians it kept (what it draws)
    bytes_drawn: int


class ShardCache:
    """Decoded shards of a store's rows, least recently used dropped past
    ``max_bytes``: the views of one drive or street see mostly the same
    shards, and decoding them again for every view cost more than rendering
    it (6-8 s per 704x188 view of a 1.3M-Gaussian drive on 2 shared cores,
    against 1.1-1.6 s to render it). Reads whole shards (one zarr read per
    field), so memory is bounded by ``max_bytes`` plus one view's rows; a
    view that sees more than ``max_bytes`` evicts what it reads (no gain)."""

    def __init__(self, store: GaussianStore, max_bytes: int = 512 << 20) -> None:
        self.store, self.max_bytes = store, int(max_bytes)
        self.rows = int(store.shard_rows)
        self._shards: OrderedDict[int, dict[str, np.ndarray]] = OrderedDict()
        self._bytes = 0

    def _shard(self, k: int, names: list[str]) -> dict[str, np.ndarray]:
        got = self._shards.get(k)
        if got is not None and all(n in got for n in names):
            self._shards.move_to_end(k)
            return got
        if got is not None:  # other fields asked for: read it again whole
            self._bytes -= sum(v.nbytes for v in self._shards.pop(k).values())
        got = self.store.read(names, k * self.rows, (k + 1) * self.rows)
        self._shards[k] = got
        self._bytes += sum(v.nbytes for v in got.values())
        while self._bytes > self.max_bytes and len(self._shards) > 1:
            self._bytes -= sum(v.nbytes for v in self._shards.popitem(last=False)[1].values())
        return got

    def read_ranges(self, ranges: list[tuple[int, int]], names: list[str]) -> dict[str, np.ndarray]:
        """As :meth:`GaussianStore.read_ranges`, from the cached shards."""
        parts: list[dict[str, np.ndarray]] = []
        for a, b in ranges:
            for k in range(a // self.rows, (b - 1) // self.rows + 1):
                lo, hi = max(a, k * self.rows) - k * self.rows, min(b, (k + 1) * self.rows) - k * self.rows
                sh = self._shard(k, names)
                parts.append({n: sh[n][lo:hi] for n in names})
        if not parts:
            return self.store.read_ranges([], names)
        return {n: np.concatenate([p[n] for p in parts]) for n in names}


def read_view(store: GaussianStore, camera: Camera, fields: tuple[str, ...] = RENDER_FIELDS, near: float = 0.01,
              device: Any = "cpu", cache: ShardCache | None = None, per_gaussian: bool = True,
              far: float | None = None) -> ViewGaussians:
    """The store's Gaussians that may reach ``camera``'s image (through
    ``cache`` when given: then ``bytes_read`` counts the shards it decoded).
    ``far`` (metres, None: no limit) adds a far plane: row blocks wholly
    beyond it are not read, and static Gaussians whose bounding sphere lies
    beyond it are dropped (:func:`~fpgs_flow.gaussians.far.beyond_far`);
    moving instances are kept (the renderer tests them where it places them).
    ``per_gaussian=False`` keeps every row of the blocks that meet the
    frustum: the renderer culls the rest itself, sooner than the test here
    (a second of numpy per 1.2M rows on 2 shared cores), and the image is
    the same."""
    far = check_far(far, near)
    names = [f for f in fields if f in store.fields]
    for need in ("means", "log_scales"):
        if need not in names:
            names.append(need)
    before = store.bytes_read
    ranges = store.rows_in_frustum(camera, near, far)
    data = store.read_ranges(ranges, names) if cache is None else cache.read_ranges(ranges, names)
    read = store.bytes_read - before
    rows = np.concatenate([np.arange(a, b, dtype=np.int64) for a, b in ranges]) if ranges else np.zeros(0, np.int64)
    if not per_gaussian:
        drawn = int(sum(v.nbytes for v in data.values()))
        return ViewGaussians(GaussianTensors.from_arrays(data, device=device), rows, read, drawn)
    lo, hi = gaussian_extent(data["means"], data["log_scales"])
    keep = boxes_in_frustum(lo, hi, frustum_planes(camera, near, far))
    if far is not None:  # the renderer's own sphere test (far_hidden)
        keep &= ~beyond_far(data["means"], data["log_scales"], camera, far)
    if "instance_id" in data:
        keep |= data["instance_id"] >= 0
    data = {k: v[keep] for k, v in data.items()}
    drawn = int(sum(v.nbytes for v in data.values()))
    return ViewGaussians(GaussianTensors.from_arrays(data, device=device), rows[keep], read, drawn)


def view_source(gaussians: GaussianTensors | GaussianStore, fields: tuple[str, ...] = COLOUR_FIELDS,
                far: float | None = None) -> Callable[[Camera], GaussianTensors]:
    """What to render each view of a sequence from: ``gaussians`` itself
    (tensors), or, from a store, the rows of the blocks that meet the view's
    frustum (:func:`read_view`, ``per_gaussian=False``; every moving
    instance's rows, which the renderer places by the frame's boxes), read
    through one :class:`ShardCache` for all the views: the views of a drive
    see mostly the same shards. The images are those of the whole store;
    with ``far``, the blocks wholly beyond it are not read (render with the
    same ``far``: the renderer hides the rest, on either path)."""
    from .store import GaussianStore  # store.py imports tensors.py, as this module does

    if not isinstance(gaussians, GaussianStore):
        return lambda camera: gaussians
    store, cache = gaussians, ShardCache(gaussians)
    return lambda camera: read_view(store, camera, fields=fields, cache=cache, per_gaussian=False,
                                   far=far).gaussians
