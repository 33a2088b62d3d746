"""Streaming writers over Gaussian stores: shard-aligned row buffering, the
filtered / overridden copy behind :meth:`GaussianStore.copy_to` and
:meth:`GaussianStore.filter_to`, and :func:`concat_stores`. Nothing here
holds more than one chunk (plus one shard of buffered rows) in memory."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .layout import CORE_FIELDS, DEFAULT_CHUNK_ROWS, num_sh_rest

# new stores are made by the source's own class (type(src).create): store.py
# imports this module, and nothing here imports it back
if TYPE_CHECKING:
    from .store import GaussianStore


class _RowWriter:
    """Buffers appended rows and writes them one whole shard at a time, so a
    filtered copy never does partial-shard rewrites."""

    def __init__(self, store: GaussianStore, fields: Sequence[str]) -> None:
        self.store, self.fields = store, list(fields)
        self.pos = 0
        self.buf: dict[str, list[np.ndarray]] = {f: [] for f in self.fields}
        self.buffered = 0

    def append(self, chunk: Mapping[str, np.ndarray]) -> None:
        n = next(iter(chunk.values())).shape[0] if chunk else 0
        if n == 0:
            return
        for f in self.fields:
            self.buf[f].append(chunk[f])
        self.buffered += n
        if self.buffered >= self.store.shard_rows:
            self._flush(final=False)

    def _flush(self, final: bool) -> None:
        if self.buffered == 0:
            return
        joined = {f: np.concatenate(v) for f, v in self.buf.items()}
        s = self.store.shard_rows
        take = self.buffered if final else (self.buffered // s) * s
        self.store.write_rows(self.pos, {f: v[:take] for f, v in joined.items()})
        self.pos += take
        self.buf = {f: [v[take:]] if take < self.buffered else [] for f, v in joined.items()}
        self.buffered -= take

    def close(self) -> None:
        self._flush(final=True)


def copy_rows(src: GaussianStore, rows: int | None = None) -> int:
    """Rows per read of a streamed copy: ``rows``, else at least
    DEFAULT_CHUNK_ROWS (a finely chunked store is not copied chunk by chunk)."""
    return int(rows or max(src.chunk_rows, DEFAULT_CHUNK_ROWS))


def stream_copy(src: GaussianStore, path: str | Path, masks: list[np.ndarray] | None,
                 fields: Sequence[str] | None, overrides: Mapping[str, Any] | None,
                 rows: int | None) -> GaussianStore:
    overrides = dict(overrides or {})
    rows = copy_rows(src, rows)
    names = [f for f in src.fields if f in CORE_FIELDS or fields is None or f in fields]
    n_out = src.n if masks is None else int(sum(int(m.sum()) for m in masks))
    latent_dim = src.latent_dim if "latents" in names else None
    dst = type(src).create(path, n_out, sh_degree=src.sh_degree, latent_dim=latent_dim,
                               chunk_rows=src.chunk_rows if src.n else DEFAULT_CHUNK_ROWS,
                               attrs={k: v for k, v in src.attrs.items() if k not in ("chunk_rows", "shard_rows")
                                      and not (masks is not None and k == "block_rows")})
    # Fields outside the standard set (and new override fields) are added.
    for name in names:
        if name not in dst.fields:
            tail, dt = src.field_spec(name)
            dst.add_field(name, tail, dt)
    for name, value in overrides.items():
        if name not in dst.fields:
            if callable(value):
                raise ValueError(f"override for new field {name!r} must be an array (its shape is needed up front)")
            arr = np.asarray(value)
            dst.add_field(name, arr.shape[1:], arr.dtype)
    out_fields = dst.fields
    writer = _RowWriter(dst, out_fields)
    read_fields = [f for f in names if f not in overrides or callable(overrides[f])]
    for i, (start, stop, chunk) in enumerate(src.iter_chunks(read_fields, rows)):
        out: dict[str, np.ndarray] = {}
        for f in out_fields:
            ov = overrides.get(f)
            if ov is None:
                out[f] = chunk[f]
            elif callable(ov):
                out[f] = np.asarray(ov(start, stop, chunk))
            else:
                out[f] = np.asarray(ov)[start:stop]
            if out[f].shape[0] != stop - start:
                raise ValueError(f"override for {f!r} gave {out[f].shape[0]} rows for chunk [{start}, {stop})")
        if masks is not None:
            out = {f: v[masks[i]] for f, v in out.items()}
        writer.append(out)
    writer.close()
    # the source's spatial index still describes these rows if none moved
    # and no geometry changed
    bounds = src.row_bounds
    if bounds is not None and masks is None and not ({"means", "log_scales"} & set(overrides)):
        dst.update_attrs(row_bounds=bounds)
    return dst


def copy_row_range(src: GaussianStore, path: str | Path, start: int, stop: int,
                   overrides: Mapping[str, np.ndarray] | None = None, rows: int | None = None) -> GaussianStore:
    """Rows [start, stop) of ``src`` streamed to a new store (e.g. one block
    of a block-sorted scene); ``overrides`` gives whole fields for those rows
    (a new field is added). Reads nothing outside the range; the copy gets
    its own spatial index when the source had one."""
    from .spatial import build_index
    overrides = {k: np.asarray(v) for k, v in (overrides or {}).items()}
    n = stop - start
    for name, v in overrides.items():
        if v.shape[0] != n:
            raise ValueError(f"override for {name!r} has {v.shape[0]} rows, the range {n}")
    latent_dim = overrides["latents"].shape[1] if "latents" in overrides else src.latent_dim
    drop = ("chunk_rows", "shard_rows", "row_bounds", "block_rows")
    dst = type(src).create(path, n, sh_degree=src.sh_degree, latent_dim=latent_dim, chunk_rows=src.chunk_rows,
                               attrs={k: v for k, v in src.attrs.items() if k not in drop})
    for name in src.fields:
        if name not in dst.fields:
            tail, dt = src.field_spec(name)
            dst.add_field(name, tail, dt)
    for name, v in overrides.items():
        if name not in dst.fields:
            dst.add_field(name, v.shape[1:], v.dtype)
    read_fields = [f for f in dst.fields if f not in overrides]
    writer = _RowWriter(dst, dst.fields)
    step = int(rows or src.chunk_rows)
    for a in range(start, stop, step):
        b = min(a + step, stop)
        chunk = src.read(read_fields, a, b)
        chunk.update({k: v[a - start:b - start] for k, v in overrides.items()})
        writer.append(chunk)
    writer.close()
    if src.row_bounds is not None:
        build_index(dst)
    return dst


def concat_stores(sources: Sequence[GaussianStore], path: str | Path, block_ids: Sequence[int] | None = None,
                  rows: int | None = None) -> GaussianStore:
    """Stream several stores into one (e.g. merging blocks). Fields present in
    every source are kept; ``block_ids`` overwrites each source's block_id.
    The copy keeps the sources' row chunk when they share one (a spatially
    indexed scene's fine chunks are what keep its views' reads small)."""
    if not sources:
        raise ValueError("concat_stores needs at least one source store")
    degree = max(s.sh_degree for s in sources)
    common = set(sources[0].fields)
    for s in sources[1:]:
        common &= set(s.fields)
    latent_dim = sources[0].latent_dim if "latents" in common else None
    n = sum(s.n for s in sources)
    chunks = {s.chunk_rows for s in sources if s.n}
    dst = type(sources[0]).create(path, n, sh_degree=degree, latent_dim=latent_dim,
                               chunk_rows=chunks.pop() if len(chunks) == 1 else DEFAULT_CHUNK_ROWS,
                               attrs={"frame": sources[0].attrs.get("frame", "world")})
    for name in sorted(common - set(dst.fields)):
        tail, dt = sources[0].field_spec(name)
        dst.add_field(name, tail, dt)
    fields = [f for f in dst.fields if f in common]
    writer = _RowWriter(dst, dst.fields)
    k_out = num_sh_rest(degree)
    for si, src in enumerate(sources):
        for _, _, chunk in src.iter_chunks(fields, copy_rows(src, rows)):
            if chunk["sh_rest"].shape[1] < k_out:  # lower-degree source: pad with zeros
                pad = np.zeros((chunk["sh_rest"].shape[0], k_out - chunk["sh_rest"].shape[1], 3), np.float32)
                chunk["sh_rest"] = np.concatenate([chunk["sh_rest"], pad], axis=1)
            if block_ids is not None:
                chunk["block_id"] = np.full(chunk["means"].shape[0], block_ids[si], np.int32)
            writer.append({f: chunk[f] for f in dst.fields})
    writer.close()
    return dst

