"""Sharded zarr v3 store of 3D Gaussians, streamed in row chunks.

Layout (one zarr v3 group):

=================  ============  =======  =========================================
array              shape         dtype    meaning
=================  ============  =======  =========================================
``means``          (N, 3)        float32  world positions
``log_scales``     (N, 3)        float32  log of the per-axis standard deviations
``quats``          (N, 4)        float32  rotation quaternion w, x, y, z (unnormalised)
``opacity_logits`` (N,)          float32  logit of the opacity
``sh_dc``          (N, 3)        float32  SH degree-0 coefficient per channel
``sh_rest``        (N, K, 3)     float32  SH coefficients 1..K, K = (deg+1)^2 - 1
``latents``        (N, D)        float32  optional semantic latents (D = 16)
``block_id``       (N,)          int32    block the Gaussian belongs to
``instance_id``    (N,)          int32    dynamic instance id, -1 = static
=================  ============  =======  =========================================

Group attributes: ``sh_degree``, ``format_version``, ``frame`` (coordinate frame
name) plus free-form metadata.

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
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import zarr

from fpgs_flow.errors import UnknownNameError, UserInputError

if TYPE_CHECKING:  # torch is only needed for GaussianTensors
    import torch

FORMAT_VERSION = 1
DEFAULT_CHUNK_ROWS = 65_536
DEFAULT_CHUNKS_PER_SHARD = 16
#: Fields every store has; optional ones are ``latents`` and user fields.
CORE_FIELDS = ("means", "log_scales", "quats", "opacity_logits", "sh_dc", "sh_rest", "block_id", "instance_id")
#: SH coefficient of degree 0: colour = SH_C0 * sh_dc + 0.5.
SH_C0 = 0.28209479177387814


def num_sh_rest(sh_degree: int) -> int:
    """Number of SH coefficients beyond DC for a degree (0 -> 0, 3 -> 15)."""
    if not 0 <= sh_degree <= 3:
        raise ValueError(f"sh_degree must be 0..3, got {sh_degree}")
    return (sh_degree + 1) ** 2 - 1


def _field_specs(sh_degree: int, latent_dim: int | None) -> dict[str, tuple[tuple[int, ...], str, Any]]:
    specs: dict[str, tuple[tuple[int, ...], str, Any]] = {
        "means": ((3,), "float32", 0.0),
        "log_scales": ((3,), "float32", 0.0),
        "quats": ((4,), "float32", 0.0),
        "opacity_logits": ((), "float32", 0.0),
        "sh_dc": ((3,), "float32", 0.0),
        "sh_rest": ((num_sh_rest(sh_degree), 3), "float32", 0.0),
        "block_id": ((), "int32", 0),
        "instance_id": ((), "int32", -1),
    }
    if latent_dim is not None:
        specs["latents"] = ((int(latent_dim),), "float32", 0.0)
    return specs


def store_folder(path: str | Path) -> Path:
    """The Gaussian store in an upstream artifact: its ``store`` output, or
    the folder itself when that is the store."""
    p = Path(path)
    return p / "store" if (p / "store" / "zarr.json").is_file() else p


def _store_url(path: str | Path) -> str:
    s = str(path)
    return s if "://" in s else str(Path(s))


def is_gaussian_store(path: str | Path) -> bool:
    """Whether ``path`` holds a store written by :meth:`GaussianStore.create`:
    a zarr v3 group whose attributes carry ``sh_degree`` and ``format_version``."""
    import json

    url = _store_url(path)
    try:
        if "://" in url:
            import fsspec

            with fsspec.open(url.rstrip("/") + "/zarr.json", "r") as f:
                meta = json.load(f)
        else:
            meta = json.loads((Path(url) / "zarr.json").read_text())
    except (OSError, ValueError):
        return False
    attrs = meta.get("attributes") if isinstance(meta, dict) else None
    return (meta.get("zarr_format") == 3 and meta.get("node_type") == "group" and isinstance(attrs, dict)
            and "sh_degree" in attrs and "format_version" in attrs)


def _is_empty_or_absent(url: str) -> bool:
    if "://" in url:
        import fsspec

        fs, root = fsspec.core.url_to_fs(url)
        return not fs.exists(root) or (fs.isdir(root) and not fs.ls(root))
    p = Path(url)
    if p.is_symlink() or p.is_file():
        return False
    return not p.exists() or not any(p.iterdir())


def _check_replaceable(url: str, overwrite: bool, force: bool) -> None:
    """Refuse to delete what is not a Gaussian store (zarr mode "w" removes
    everything under the path) unless forced."""
    if force or _is_empty_or_absent(url):
        return
    if is_gaussian_store(url):
        if not overwrite:
            raise FileExistsError(f"{url}: a Gaussian store already exists there (overwrite it explicitly)")
        return
    raise FileExistsError(f"{url}: exists and is not a Gaussian store; refusing to replace it")


class GaussianStore:
    """A handle on a Gaussian zarr group. Create with :meth:`create`, open
    with :meth:`open`; rows are read and written in chunks."""

    def __init__(self, group: zarr.Group, path: str, mode: str) -> None:
        self._group = group
        self.path = path
        self.mode = mode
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
        url = _store_url(path)
        _check_replaceable(url, overwrite, force)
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
        for name, (tail, dtype, fill) in _field_specs(sh_degree, latent_dim).items():
            _create_array(group, name, n, tail, dtype, fill, chunk_rows, shard_rows)
        return cls(group, url, "r+")

    @classmethod
    def open(cls, path: str | Path, mode: str = "r") -> GaussianStore:
        """Open an existing store (``mode`` "r" or "r+")."""
        if mode not in ("r", "r+"):
            raise ValueError(f"mode must be 'r' or 'r+', got {mode!r}")
        url = _store_url(path)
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
        return int(self._group["means"].shape[0])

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
        return sorted(self._group.array_keys())

    @property
    def chunk_rows(self) -> int:
        return int(self._group["means"].chunks[0])

    @property
    def shard_rows(self) -> int:
        shards = self._group["means"].shards
        return int(shards[0]) if shards else self.chunk_rows

    @property
    def latent_dim(self) -> int | None:
        return int(self._group["latents"].shape[1]) if "latents" in self.fields else None

    def array(self, name: str) -> zarr.Array:
        if name not in self.fields:
            raise UnknownNameError(f"{self.path}: no field {name!r} (fields: {', '.join(self.fields)})")
        return self._group[name]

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
        return {name: np.asarray(self.array(name)[start:stop]) for name in names}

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
        _create_array(self._group, name, self.n, tuple(int(s) for s in shape_tail), np.dtype(dtype).name, fill_value,
                      self.chunk_rows, self.shard_rows)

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
        return _stream_copy(self, path, None, fields, overrides, rows)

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
        masks = [np.asarray(keep(chunk), dtype=bool) for _, _, chunk in self.iter_chunks(fields_for_mask, rows)]
        return _stream_copy(self, path, masks, None, None, rows)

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


def _create_array(group: zarr.Group, name: str, n: int, tail: tuple[int, ...], dtype: str, fill: Any,
                  chunk_rows: int, shard_rows: int) -> zarr.Array:
    return group.create_array(
        name,
        shape=(n, *tail),
        chunks=(chunk_rows, *(max(1, t) for t in tail)),
        shards=(shard_rows, *(max(1, t) for t in tail)),
        dtype=dtype,
        fill_value=fill,
    )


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


def _stream_copy(src: GaussianStore, path: str | Path, masks: list[np.ndarray] | None,
                 fields: Sequence[str] | None, overrides: Mapping[str, Any] | None,
                 rows: int | None) -> GaussianStore:
    overrides = dict(overrides or {})
    names = [f for f in src.fields if f in CORE_FIELDS or fields is None or f in fields]
    n_out = src.n if masks is None else int(sum(int(m.sum()) for m in masks))
    latent_dim = src.latent_dim if "latents" in names else None
    dst = GaussianStore.create(path, n_out, sh_degree=src.sh_degree, latent_dim=latent_dim,
                               chunk_rows=src.chunk_rows if src.n else DEFAULT_CHUNK_ROWS,
                               attrs={k: v for k, v in src.attrs.items() if k not in ("chunk_rows", "shard_rows")})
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
    return dst


def concat_stores(sources: Sequence[GaussianStore], path: str | Path, block_ids: Sequence[int] | None = None,
                  rows: int | None = None) -> GaussianStore:
    """Stream several stores into one (e.g. merging blocks). Fields present in
    every source are kept; ``block_ids`` overwrites each source's block_id."""
    if not sources:
        raise ValueError("concat_stores needs at least one source store")
    degree = max(s.sh_degree for s in sources)
    common = set(sources[0].fields)
    for s in sources[1:]:
        common &= set(s.fields)
    latent_dim = sources[0].latent_dim if "latents" in common else None
    n = sum(s.n for s in sources)
    dst = GaussianStore.create(path, n, sh_degree=degree, latent_dim=latent_dim,
                               attrs={"frame": sources[0].attrs.get("frame", "world")})
    for name in sorted(common - set(dst.fields)):
        tail, dt = sources[0].field_spec(name)
        dst.add_field(name, tail, dt)
    fields = [f for f in dst.fields if f in common]
    writer = _RowWriter(dst, dst.fields)
    k_out = num_sh_rest(degree)
    for si, src in enumerate(sources):
        for _, _, chunk in src.iter_chunks(fields, rows):
            if chunk["sh_rest"].shape[1] < k_out:  # lower-degree source: pad with zeros
                pad = np.zeros((chunk["sh_rest"].shape[0], k_out - chunk["sh_rest"].shape[1], 3), np.float32)
                chunk["sh_rest"] = np.concatenate([chunk["sh_rest"], pad], axis=1)
            if block_ids is not None:
                chunk["block_id"] = np.full(chunk["means"].shape[0], block_ids[si], np.int32)
            writer.append({f: chunk[f] for f in dst.fields})
    writer.close()
    return dst


# ---------------------------------------------------------------------- tensors
@dataclass
class GaussianTensors:
    """Gaussians as torch tensors (what the renderer and trainer use).

    ``sh`` is (N, (deg+1)^2, 3) with the DC coefficient first; ``latents`` is
    optional (N, D); ``instance_ids`` (N,) int, -1 for static Gaussians."""

    means: torch.Tensor
    quats: torch.Tensor
    log_scales: torch.Tensor
    opacity_logits: torch.Tensor
    sh: torch.Tensor
    latents: torch.Tensor | None = None
    instance_ids: torch.Tensor | None = None
    block_ids: torch.Tensor | None = None

    @property
    def n(self) -> int:
        return int(self.means.shape[0])

    @property
    def sh_degree(self) -> int:
        return int(round(math.sqrt(self.sh.shape[1]))) - 1

    @property
    def device(self) -> torch.device:
        return self.means.device

    @classmethod
    def from_arrays(cls, data: Mapping[str, np.ndarray], device: str | torch.device = "cpu",
                    dtype: torch.dtype | None = None) -> GaussianTensors:
        import torch

        dtype = dtype or torch.float32

        def t(a: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(np.ascontiguousarray(a), device=device, dtype=dtype)

        sh = np.concatenate([np.asarray(data["sh_dc"])[:, None, :], np.asarray(data["sh_rest"])], axis=1)
        return cls(
            means=t(data["means"]),
            quats=t(data["quats"]),
            log_scales=t(data["log_scales"]),
            opacity_logits=t(data["opacity_logits"]),
            sh=t(sh),
            latents=t(data["latents"]) if data.get("latents") is not None else None,
            instance_ids=torch.as_tensor(np.asarray(data["instance_id"]), device=device, dtype=torch.int64)
            if data.get("instance_id") is not None else None,
            block_ids=torch.as_tensor(np.asarray(data["block_id"]), device=device, dtype=torch.int64)
            if data.get("block_id") is not None else None,
        )

    @classmethod
    def from_store(cls, store: GaussianStore | str | Path, device: str | torch.device = "cpu",
                   start: int = 0, stop: int | None = None) -> GaussianTensors:
        """Load rows [start, stop) of a store (all by default) as tensors."""
        if not isinstance(store, GaussianStore):
            store = GaussianStore.open(store)
        fields = [f for f in ("means", "quats", "log_scales", "opacity_logits", "sh_dc", "sh_rest", "latents",
                              "instance_id", "block_id") if f in store.fields]
        return cls.from_arrays(store.read(fields, start, stop), device=device)

    def to_arrays(self) -> dict[str, np.ndarray]:
        import torch

        def a(x: torch.Tensor) -> np.ndarray:
            return x.detach().to("cpu", dtype=torch.float32 if x.is_floating_point() else x.dtype).numpy()

        out = {
            "means": a(self.means),
            "quats": a(self.quats),
            "log_scales": a(self.log_scales),
            "opacity_logits": a(self.opacity_logits),
            "sh_dc": a(self.sh[:, 0, :]),
            "sh_rest": a(self.sh[:, 1:, :]),
            "instance_id": a(self.instance_ids).astype(np.int32) if self.instance_ids is not None
            else np.full(self.n, -1, np.int32),
            "block_id": a(self.block_ids).astype(np.int32) if self.block_ids is not None else np.zeros(self.n, np.int32),
        }
        if self.latents is not None:
            out["latents"] = a(self.latents)
        return out

    def to_store(self, path: str | Path, chunk_rows: int = DEFAULT_CHUNK_ROWS, frame: str = "world",
                 attrs: Mapping[str, Any] | None = None) -> GaussianStore:
        """Write all rows to a new store at ``path``."""
        data = self.to_arrays()
        store = GaussianStore.create(path, self.n, sh_degree=self.sh_degree,
                                     latent_dim=None if self.latents is None else int(self.latents.shape[1]),
                                     chunk_rows=chunk_rows, frame=frame, attrs=attrs)
        for start, stop in store.shard_ranges():
            store.write_rows(start, {k: v[start:stop] for k, v in data.items()})
        return store

    def to(self, device: str | torch.device | None = None, dtype: torch.dtype | None = None) -> GaussianTensors:
        def mv(x: torch.Tensor | None) -> torch.Tensor | None:
            if x is None:
                return None
            return x.to(device=device, dtype=dtype if (dtype is not None and x.is_floating_point()) else x.dtype)

        return GaussianTensors(*(mv(getattr(self, f)) for f in
                                 ("means", "quats", "log_scales", "opacity_logits", "sh", "latents", "instance_ids",
                                  "block_ids")))

    def detach(self) -> GaussianTensors:
        return GaussianTensors(*(None if getattr(self, f) is None else getattr(self, f).detach() for f in
                                 ("means", "quats", "log_scales", "opacity_logits", "sh", "latents", "instance_ids",
                                  "block_ids")))
