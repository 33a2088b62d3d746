"""The scene-only work of a stylisation, done once per scene and reused by
every style (a zarr group, :class:`SceneCache`).

The 384-d decoded semantic features are the expensive part (the AE decoder
costs ~2 MFLOP per Gaussian) and too big to keep (1.5 KB per Gaussian), so the
cache holds their projection on a PCA basis (rank r, default 32, float16) plus
the basis and mean: attention logits are then ``coeffs @ (B^T K^T) + mean K^T``,
exact when ``rank=None`` (full basis, float32) and otherwise an approximation
whose captured variance is recorded. The cache also holds the iteration-0
content statistics. Each extra style then costs only the style-dependent work
(:mod:`fpgs_flow.style.transfer`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor

from fpgs_flow.errors import UserInputError
from fpgs_flow.torch_threads import torch_threads

from .adain import RunningMoments
from .dense import dc_to_rgb, opaque_mask
from .networks import StyleNets
from .options import LatentDecoder, Progress


class SceneCache:
    """Scene-only precomputation (zarr group): projected semantic features
    ``coeffs`` (N, r), their ``norms`` (N,), the PCA ``basis`` (D, r) and
    ``mean`` (D,), and content statistics of the unstylised colours."""

    def __init__(self, group: Any, path: Path) -> None:
        self.group = group
        self.path = path

    @property
    def n(self) -> int:
        return int(self.group.attrs["n"])

    @property
    def has_semantics(self) -> bool:
        return bool(self.group.attrs.get("semantic", False))

    @classmethod
    def open(cls, path: str | Path, mode: str = "r") -> SceneCache:
        import zarr

        path = Path(path)
        if not (path / "zarr.json").is_file() and (path / "cache" / "zarr.json").is_file():
            path = path / "cache"  # a style_scene_cache artifact folder, as other readers accept theirs
        if not (path / "zarr.json").is_file():
            raise FileNotFoundError(f"scene style cache not found: {path}")
        g = zarr.open_group(str(path), mode=mode, zarr_format=3)
        if g.attrs.get("kind") != "fpgs_flow.style.scene_cache":
            raise UserInputError(f"{path}: not a scene style cache")
        return cls(g, path)

    def basis(self) -> tuple[Tensor, Tensor]:
        return torch.from_numpy(np.asarray(self.group["basis"][:])), torch.from_numpy(np.asarray(self.group["mean"][:]))

    def content_moments(self, mlp_fingerprint: str) -> RunningMoments | None:
        d = self.group.attrs.get("content_moments", {}).get(mlp_fingerprint)
        return RunningMoments.from_dict(d) if d else None


def row_chunks(n: int, rows: int) -> list[tuple[int, int]]:
    """Row ranges [s, e) of at most ``rows`` rows covering [0, n)."""
    return [(s, min(s + rows, n)) for s in range(0, n, rows)]


@torch.no_grad()
def build_scene_cache(
    store: Any,
    out: str | Path,
    *,
    nets: StyleNets | None,
    ae_decode: LatentDecoder | None,
    rank: int | None = 32,
    dtype: Literal["float16", "float32"] = "float16",
    sample_rows: int = 262_144,
    opacity_threshold: float = 0.0,
    chunk_rows: int | None = None,
    progress: Progress | None = None,
    info: dict[str, Any] | None = None,
) -> SceneCache:
    """Compute the scene-only work once (see module doc). ``ae_decode=None``
    (or a store without latents) gives a cache without semantics, usable
    for ``semantic: off``. ``rank=None`` stores the full basis (exact)."""
    import zarr

    out = Path(out)
    n = store.n
    rows = int(chunk_rows or store.chunk_rows)
    semantic = ae_decode is not None and "latents" in store.fields
    g = zarr.open_group(str(out), mode="w", zarr_format=3)
    attrs: dict[str, Any] = {"kind": "fpgs_flow.style.scene_cache", "version": 1, "n": n, "semantic": semantic,
                             "chunk_rows": rows, **(info or {})}
    ranges = row_chunks(n, rows)
    if semantic:
        # 1) PCA basis from a deterministic sample (every m-th chunk, whole),
        #    covariance accumulated chunk by chunk around a fixed shift.
        step = max(1, int(np.ceil(len(ranges) * rows / max(sample_rows, rows))))
        shift = s1 = s2 = None
        count = 0
        for s, e in ranges[::step]:
            f = ae_decode(torch.from_numpy(store.read(["latents"], s, e)["latents"]).float()).double()
            if shift is None:
                shift = f.mean(0)
                s1 = torch.zeros_like(shift)
                s2 = torch.zeros(f.shape[1], f.shape[1], dtype=torch.float64)
            c = f - shift
            s1 += c.sum(0)
            s2 += c.T @ c
            count += f.shape[0]
        dim = shift.shape[0]
        mean = shift + s1 / count
        if rank is None or rank >= dim:
            basis, explained, dtype = torch.eye(dim, dtype=torch.float64), 1.0, "float32"
        else:
            cov = (s2 - torch.outer(s1, s1) / count) / max(1, count - 1)
            # LAPACK's threaded eigensolver gives last-bit different results
            # for another thread count (--workers 0 vs 2): one thread for this
            # small (dim x dim) problem, so one key gives one basis
            with torch_threads(1):
                evals, evecs = torch.linalg.eigh(cov)
            order = torch.argsort(evals, descending=True)
            evals, evecs = evals[order].clamp_min(0), evecs[:, order]
            basis = evecs[:, :rank]
            explained = float(evals[:rank].sum() / evals.sum().clamp_min(1e-30))
        r = basis.shape[1]
        basis32, mean32 = basis.float(), mean.float()
        g.create_array("basis", data=basis32.numpy())
        g.create_array("mean", data=mean32.numpy())
        # uncompressed: every style reads all of it, and zstd saves only ~10 % on these values
        coeffs = g.create_array("coeffs", shape=(n, r), chunks=(rows, r), dtype=dtype, fill_value=0, compressors=None)
        norms = g.create_array("norms", shape=(n,), chunks=(rows,), dtype="float32", fill_value=0)
        attrs.update({"rank": int(r), "feature_dim": int(dim), "explained_variance": explained, "dtype": dtype})
    moments = RunningMoments.empty(128)
    fields = ["sh_dc", "opacity_logits"] + (["latents"] if semantic else [])
    for i, (s, e) in enumerate(ranges):
        chunk = store.read(fields, s, e)
        if semantic:
            f = ae_decode(torch.from_numpy(chunk["latents"]).float())
            coeffs[s:e] = ((f - mean32) @ basis32).numpy().astype(dtype)
            norms[s:e] = f.norm(dim=1).numpy()
        if nets is not None:
            fc = nets.mlp_vgg(dc_to_rgb(torch.from_numpy(chunk["sh_dc"])))
            moments = moments.add(fc[opaque_mask(torch.from_numpy(chunk["opacity_logits"]), opacity_threshold)])
        if progress is not None:
            progress((i + 1) / len(ranges), f"scene cache {e}/{n} Gaussians")
    if nets is not None:
        attrs["content_moments"] = {nets.mlp_fingerprint(): moments.to_dict()}
        attrs["opacity_threshold"] = opacity_threshold
    g.attrs.update(attrs)
    return SceneCache(g, out)
