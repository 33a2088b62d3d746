"""Gaussians as torch tensors, loaded from and written to a Gaussian store."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .layout import DEFAULT_CHUNK_ROWS

if TYPE_CHECKING:  # torch is imported where tensors are made
    import torch

    from .store import GaussianStore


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

        dc = np.asarray(data["sh_dc"])[:, None, :]
        # without ``sh_rest`` (a read that needs no view-dependent colour) the SH are of degree 0
        sh = np.concatenate([dc, np.asarray(data["sh_rest"])], axis=1) if data.get("sh_rest") is not None else dc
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
        from .store import GaussianStore  # store.py imports this module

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
        from .store import GaussianStore  # store.py imports this module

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
