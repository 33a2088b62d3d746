"""Sharded zarr v3 store of 3D Gaussians, streamed in row chunks.

The arrays and attributes are described in :mod:`fpgs_flow.gaussians.layout`;
streamed copies live in :mod:`fpgs_flow.gaussians.streaming` and the torch
view in :mod:`fpgs_flow.gaussians.tensors`.

Every array is chunked by rows (65,536 by default) and sharded (16 chunks per
shard by default). A zarr shard is the unit of writing: two processes writing
different chunks of the same shard lose data, so parallel writers must each be
given whole shards (:meth:`GaussianStore.shard_ranges`). One process may write
any row range. Paths may be local folders or fsspec URLs (``memory://``,
``s3://``...).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from fpgs_flow.errors import UnknownNameError, UserInputError

from .layout import (DEFAULT_CHUNK_ROWS, DEFAULT_CHUNKS_PER_SHARD, FORMAT_VERSION, check_replaceable, create_array,
                     field_specs, is_gaussian_store, store_folder, store_url)
from .spatial import INDEX_ATTR, ranges_in_frustum
from .streaming import concat_stores, copy_rows, stream_copy

# Re-exported: callers import the main public names from this module.
__all__ = ["GaussianStore", "concat_stores", "is_gaussian_store", "store_folder"]


class GaussianStore:
    """A handle on a Gaussian zarr group. Create with :meth:`create`, open
    with :meth:`open`; rows are read and written in chunks."""

    def __init__(self, group: zarr.Group, path: str, mode: str) -> None:
        self._group = group
        self.path = path
        self.mode = mode
        #: bytes of array data returned by :meth:`read` since opening (or
        #: the last :meth:`reset_bytes_read`): what a view costs in I/O
        self.bytes_read = 0
        # array handles and field names, looked up once: opening an array
        # reads its metadata from disk, and a view reads several fields from
        # tens of row ranges
        self._arrays: dict[str, zarr.Array] = {}
        self._fields: list[str] | None = None
        attrs = dict(group.attrs)
        if "sh_degree" not in attrs or "means" not in set(group.array_keys()):
            raise UserInputError(f"{path}: not a Gaussian store (missing 'sh_degree' attribute or 'means' array)")
        if int(attrs.get("format_version", 0)) > FORMAT_VERSION:
            raise UserInputError(f"{path}: store format_version {attrs['format_version']} is newer than supported {FORMAT_VERSION}")

    # ------------------------------------------------------------------ create / open
    @classmethod
    def create(
        cls,
        path: str | Path,
        n: int,
        sh_degree: int = 3,
        latent_dim: int | None = None,
        chunk_rows: int = DEFAULT_CHUNK_ROWS,
        shard_rows: int | None = None,
        frame: str = "world",
        attrs: Mapping[str, Any] | None = None,
        overwrite: bool = True,
        force: bool = False,
    ) -> GaussianStore:
        """Create an empty store of ``n`` rows (all arrays sized up front).

        ``path`` may be new or an empty folder. An existing Gaussian store
        there is replaced when ``overwrite`` (the default); anything else
        (user files, another zarr group) is replaced only with ``force``,
        otherwise :class:`FileExistsError` is raised and nothing is deleted."""
        if n < 0:
            raise ValueError(f"n must be >= 0, got {n}")
        if chunk_rows <= 0:
            raise ValueError(f"chunk_rows must be > 0, got {chunk_rows}")
        # Small stores get small chunks so that tiny scenes stay tiny on disk.
        chunk_rows = int(min(chunk_rows, max(1, n)))
        if shard_rows is None:
            shard_rows = chunk_rows * DEFAULT_CHUNKS_PER_SHARD
        if shard_rows % chunk_rows:
            raise ValueError(f"shard_rows ({shard_rows}) must be a multiple of chunk_rows ({chunk_rows})")
        shard_rows = int(min(shard_rows, max(chunk_rows, math.ceil(max(n, 1) / chunk_rows) * chunk_rows)))
        url = store_url(path)
        check_replaceable(url, overwrite, force)
        meta = {
            **(dict(attrs) if attrs else {}),
            "sh_degree": int(sh_degree),
            "format_version": FORMAT_VERSION,
            "frame": frame,
            "chunk_rows": chunk_rows,
            "shard_rows": shard_rows,
        }
        # attributes first: a create cut short still reads as a store, so it may be replaced
        group = zarr.open_group(url, mode="w", zarr_format=3, attributes=meta)
        for name, (tail, dtype, fill) in field_specs(sh_degree, latent_dim).items():
            create_array(group, name, n, tail, dtype, fill, chunk_rows, shard_rows)
        return cls(group, url, "r+")

    @classmethod
    def open(cls, path: str | Path, mode: str = "r") -> GaussianStore:
        """Open an existing store (``mode`` "r" or "r+")."""
        if mode not in ("r", "r+"):
            raise ValueError(f"mode must be 'r' or 'r+', got {mode!r}")
        url = store_url(path)
        if "://" not in url and not Path(url).exists():
            raise FileNotFoundError(f"Gaussian store not found: {url}")
        try:
            group = zarr.open_group(url, mode=mode, zarr_format=3)
        except Exception as exc:  # zarr raises several types for "not a group"
            raise UserInputError(f"{url}: cannot open as a zarr v3 group ({exc})") from exc
        return cls(group, url, mode)

    # ------------------------------------------------------------------ properties
    @property
    def n(self) -> int:
        return int(self.array("means").shape[0])

    @property
    def sh_degree(self) -> int:
        return int(self._group.attrs["sh_degree"])

    @property
    def attrs(self) -> dict[str, Any]:
        return dict(self._group.attrs)

    def update_attrs(self, **attrs: Any) -> None:
        self._check_writable()
        self._group.attrs.update(attrs)

    @property
    def fields(self) -> list[str]:
        if self._fields is None:
            self._fields = sorted(self._group.array_keys())
        return list(self._fields)

    @property
    def chunk_rows(self) -> int:
        return int(self.array("means").chunks[0])

    @property
    def shard_rows(self) -> int:
        shards = self.array("means").shards
        return int(shards[0]) if shards else self.chunk_rows

    @property
    def latent_dim(self) -> int | None:
        return int(self.array("latents").shape[1]) if "latents" in self.fields else None

    def array(self, name: str) -> zarr.Array:
        a = self._arrays.get(name)
        if a is None:
            if name not in self.fields:
                raise UnknownNameError(f"{self.path}: no field {name!r} (fields: {', '.join(self.fields)})")
            a = self._arrays[name] = self._group[name]
        return a

    def field_spec(self, name: str) -> tuple[tuple[int, ...], np.dtype]:
        a = self.array(name)
        return tuple(a.shape[1:]), np.dtype(a.dtype)

    def shard_ranges(self) -> list[tuple[int, int]]:
        """Row ranges of the shards: give each parallel writer whole ranges."""
        s = self.shard_rows
        return [(i, min(i + s, self.n)) for i in range(0, self.n, s)]

    # ------------------------------------------------------------------ reading
    def read(self, fields: Sequence[str] | None = None, start: int = 0, stop: int | None = None) -> dict[str, np.ndarray]:
        """Read rows [start, stop) of the given fields (all by default)."""
        stop = self.n if stop is None else min(int(stop), self.n)
        names = list(fields) if fields is not None else self.fields
        out = {name: np.asarray(self.array(name)[start:stop]) for name in names}
        self.bytes_read += sum(v.nbytes for v in out.values())
        return out

    def reset_bytes_read(self) -> None:
        self.bytes_read = 0

    # ------------------------------------------------------------------ spatial index
    @property
    def row_bounds(self) -> dict[str, Any] | None:
        """The recorded box per block of rows (:mod:`.spatial`), or None."""
        return self._group.attrs.get(INDEX_ATTR)

    def shard_bounds(self) -> list[tuple[list[float], list[float]]] | None:
        """(lo, hi) of each shard, from the row bounds; None without an index."""
        b = self.row_bounds
        if b is None:
            return None
        per = max(1, self.shard_rows // int(b["rows"]))
        lo, hi = np.asarray(b["lo"]), np.asarray(b["hi"])
        return [(lo[i:i + per].min(axis=0).tolist(), hi[i:i + per].max(axis=0).tolist()) for i in range(0, len(lo), per)]

    def rows_in_frustum(self, camera: Any, near: float = 0.01, far: float | None = None) -> list[tuple[int, int]]:
        """Row ranges [start, stop) that may hold Gaussians the camera sees:
        the blocks of rows whose recorded bounds meet its frustum (all rows
        when the store has no spatial index). Cull per Gaussian after reading."""
        b = self.row_bounds
        if b is None:
            return [(0, self.n)] if self.n else []
        return ranges_in_frustum(b, self.n, camera, near, far)

    def read_ranges(self, ranges: Sequence[tuple[int, int]], fields: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """The rows of several ranges, concatenated per field."""
        names = list(fields) if fields is not None else self.fields
        parts = [self.read(names, a, b) for a, b in ranges]
        if not parts:
            return {name: np.zeros((0,) + self.field_spec(name)[0], self.field_spec(name)[1]) for name in names}
        return {name: np.concatenate([p[name] for p in parts]) for name in names}

    def iter_chunks(
        self, fields: Sequence[str] | None = None, rows: int | None = None
    ) -> Iterator[tuple[int, int, dict[str, np.ndarray]]]:
        """Stream (start, stop, {field: rows}) blocks of ``rows`` rows (the
        chunk size by default), never holding more than one block."""
        rows = int(rows or self.chunk_rows)
        names = list(fields) if fields is not None else self.fields
        for name in names:
            self.array(name)  # fail early on an unknown field
        for start in range(0, self.n, rows):
            stop = min(start + rows, self.n)
            yield start, stop, self.read(names, start, stop)

    # ------------------------------------------------------------------ writing
    def write_rows(self, start: int, data: Mapping[str, np.ndarray]) -> None:
        """Write rows starting at ``start`` for each given field. Any range is
        safe from one process; concurrent writers need shard-aligned ranges."""
        self._check_writable()
        if self.row_bounds is not None and ("means" in data or "log_scales" in data):
                del self._group.attrs[INDEX_ATTR]  # the boxes no longer hold these rows
        for name, values in data.items():
            arr = self.array(name)
            values = np.asarray(values)
            tail = tuple(arr.shape[1:])
            if tuple(values.shape[1:]) != tail:
                raise ValueError(f"{self.path}: field {name!r} expects rows of shape {tail}, got {tuple(values.shape[1:])}")
            stop = start + values.shape[0]
            if start < 0 or stop > self.n:
                raise ValueError(f"{self.path}: rows [{start}, {stop}) outside the store's {self.n} rows")
            arr[start:stop] = values.astype(arr.dtype, copy=False)

    def add_field(self, name: str, shape_tail: Sequence[int] = (), dtype: str | np.dtype = "float32", fill_value: Any = 0) -> None:
        """Add an array of N rows (e.g. ``latents``) with the store's chunking."""
        self._check_writable()
        if name in self.fields:
            raise ValueError(f"{self.path}: field {name!r} already exists")
        create_array(self._group, name, self.n, tuple(int(s) for s in shape_tail), np.dtype(dtype).name, fill_value,
                      self.chunk_rows, self.shard_rows)
        self._fields = None

    def _check_writable(self) -> None:
        if self.mode == "r":
            raise PermissionError(f"{self.path}: store opened read-only; open with mode='r+'")

    # ------------------------------------------------------------------ derived stores
    def copy_to(
        self,
        path: str | Path,
        fields: Sequence[str] | None = None,
        overrides: Mapping[str, np.ndarray | Callable[[int, int, dict[str, np.ndarray]], np.ndarray]] | None = None,
        rows: int | None = None,
    ) -> GaussianStore:
        """Stream a copy to ``path``. ``fields`` limits the copied optional
        fields (core fields are always copied). ``overrides`` replaces a field
        by a full array or by a function (start, stop, chunk) -> rows; an
        override for a field not in the source adds it."""
        return stream_copy(self, path, None, fields, overrides, rows)

    def clone_for_rewrite(self, path: str | Path, rewritten: Iterable[str] = ()) -> GaussianStore:
        """A copy at local ``path`` (replaced), open for writing, whose
        ``rewritten`` arrays the caller then writes whole; this store is never
        opened writable. For a local store the chunk files of the other arrays
        are hard links (no bytes copied: restyling a 10M-Gaussian scene writes
        only its colours), metadata files are copied since zarr rewrites them
        in place, and the chunks of ``rewritten`` arrays are left out. Other
        stores are streamed (:meth:`copy_to`)."""
        import os
        import shutil

        dst, src = Path(path), Path(str(self.path))
        if dst.exists():
            check_replaceable(store_url(dst), overwrite=True, force=False)  # only a store is replaced
            shutil.rmtree(dst)
        if "://" in str(self.path) or not src.is_dir():
            self.copy_to(dst)
            return GaussianStore.open(dst, mode="r+")
        skip = set(rewritten)
        for root, _, files in os.walk(src):
            rel = Path(root).relative_to(src)
            (dst / rel).mkdir(parents=True, exist_ok=True)
            array = rel.parts[0] if rel.parts else None
            for name in files:
                s, d = Path(root) / name, dst / rel / name
                if name == "zarr.json" or array is None:
                    shutil.copy2(s, d)
                elif array not in skip:
                    try:
                        os.link(s, d)
                    except OSError:  # another file system: copy
                        shutil.copy2(s, d)
        return GaussianStore.open(dst, mode="r+")

    def filter_to(self, path: str | Path, keep: Callable[[dict[str, np.ndarray]], np.ndarray],
                  fields_for_mask: Sequence[str] = ("means",), rows: int | None = None) -> GaussianStore:
        """Stream the rows where ``keep(chunk) -> bool mask`` is True to a new
        store (delete / crop without loading all rows)."""
        rows = copy_rows(self, rows)  # the masks are per read of stream_copy
        masks = [np.asarray(keep(chunk), dtype=bool) for _, _, chunk in self.iter_chunks(fields_for_mask, rows)]
        return stream_copy(self, path, masks, None, None, rows)

    def crop_to(self, path: str | Path, lo: Sequence[float], hi: Sequence[float]) -> GaussianStore:
        """Keep the Gaussians whose mean lies in the box [lo, hi] (inclusive)."""
        lo_a, hi_a = np.asarray(lo, np.float32), np.asarray(hi, np.float32)
        return self.filter_to(path, lambda c: np.all((c["means"] >= lo_a) & (c["means"] <= hi_a), axis=1))

    def delete_rows_to(self, path: str | Path, indices: Iterable[int]) -> GaussianStore:
        """Copy without the given row indices."""
        drop = np.unique(np.fromiter(indices, dtype=np.int64))
        state = {"start": 0}

        def keep(chunk: dict[str, np.ndarray]) -> np.ndarray:
            n = chunk["means"].shape[0]
            s = state["start"]
            state["start"] = s + n
            mask = np.ones(n, bool)
            sel = drop[(drop >= s) & (drop < s + n)] - s
            mask[sel] = False
            return mask

        return self.filter_to(path, keep)
