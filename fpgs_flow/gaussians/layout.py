"""On-disk layout of a Gaussian store: the fields, their shapes and dtypes,
and the path helpers that tell a store from other folders.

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
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import zarr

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


def field_specs(sh_degree: int, latent_dim: int | None) -> dict[str, tuple[tuple[int, ...], str, Any]]:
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


def store_url(path: str | Path) -> str:
    s = str(path)
    return s if "://" in s else str(Path(s))


def is_gaussian_store(path: str | Path) -> bool:
    """Whether ``path`` holds a store written by :meth:`GaussianStore.create`:
    a zarr v3 group whose attributes carry ``sh_degree`` and ``format_version``."""
    import json

    url = store_url(path)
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


def check_replaceable(url: str, overwrite: bool, force: bool) -> None:
    """Refuse to delete what is not a Gaussian store (zarr mode "w" removes
    everything under the path) unless forced."""
    if force or _is_empty_or_absent(url):
        return
    if is_gaussian_store(url):
        if not overwrite:
            raise FileExistsError(f"{url}: a Gaussian store already exists there (overwrite it explicitly)")
        return
    raise FileExistsError(f"{url}: exists and is not a Gaussian store; refusing to replace it")



def create_array(group: zarr.Group, name: str, n: int, tail: tuple[int, ...], dtype: str, fill: Any,
                  chunk_rows: int, shard_rows: int) -> zarr.Array:
    return group.create_array(
        name,
        shape=(n, *tail),
        chunks=(chunk_rows, *(max(1, t) for t in tail)),
        shards=(shard_rows, *(max(1, t) for t in tail)),
        dtype=dtype,
        fill_value=fill,
    )
