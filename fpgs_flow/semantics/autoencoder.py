"""Per-scene semantic autoencoder 384 -> 16 -> 384 (FPGS, after LangSplat).

Architecture as the official code (1x1 convolutions, i.e. per-pixel linear
layers, with ReLU): encoder 384 -> 384, 384, 384, 384 -> 16, decoder
16 -> 512, 512, 512, 512 -> 384. Loss: mean squared error + 1.0 x (1 - cosine).
Adam, lr 1e-3 (the official code; the paper's appendix says 1e-4), 5 epochs.
Weights start from He initialisation (a choice of ours; it converges faster on
the small scenes we test).

**Deviation:** the official code trains on random H/4 x W/4 crops; we draw
pixels uniformly over the whole frame. Crops reach the frame's border rows
far less often than its centre, and the sky lies along the top edge: on the
sample city a crop-trained autoencoder decoded the sky as vegetation on 2 of
3 seeds (docs/semantics.md).

Training streams frames from a feature store: one frame map is in memory at a
time (plus the pixels drawn from it), so scenes with thousands of frames train
in constant memory. A class-id store's step (the ``labels`` encoder's maps)
runs the network on each distinct class of its pixels once, weighted by its
pixel count: the same loss and gradient as per pixel (up to float rounding)
from the same draws, at a few rows instead of thousands (docs/dynamic.md,
issue 34: 0.29 s of CPU a step on the long drive down to 12 ms).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from fpgs_flow.errors import UserInputError
from fpgs_flow.torch_threads import torch_threads
from fpgs_flow.torchfiles import torch_load

from ..os_failures import torch_save
from .ae_config import AETrainConfig

FORMAT = "fpgs_flow.semantic_autoencoder"
#: the file the ``autoencoder`` stage writes into its artifact folder
AUTOENCODER_FILE = "autoencoder.pt"


def _mlp(dims: Sequence[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class SemanticAutoencoder(nn.Module):
    """Per-pixel autoencoder; works on any tensor whose last dim is ``in_dim``."""

    def __init__(self, in_dim: int = 384, latent_dim: int = 16,
                 encoder_hidden: Sequence[int] = (384, 384, 384, 384),
                 decoder_hidden: Sequence[int] = (512, 512, 512, 512)) -> None:
        super().__init__()
        self.in_dim, self.latent_dim = int(in_dim), int(latent_dim)
        self.encoder_hidden, self.decoder_hidden = tuple(encoder_hidden), tuple(decoder_hidden)
        self.encoder = _mlp([in_dim, *encoder_hidden, latent_dim])
        self.decoder = _mlp([latent_dim, *decoder_hidden, in_dim])
        # He init keeps activations at scale through the 5 ReLU layers; with
        # PyTorch's default init the small unit-norm features shrink layer by
        # layer and training needed ~3x more steps in our tests.
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
                nn.init.zeros_(m.bias)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        return self.encoder(x)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        return self.decoder(z)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.decode(self.encode(x))

    def config(self) -> dict:
        return {"in_dim": self.in_dim, "latent_dim": self.latent_dim,
                "encoder_hidden": list(self.encoder_hidden), "decoder_hidden": list(self.decoder_hidden)}


def save_autoencoder(model: SemanticAutoencoder, path: str | Path, extra: dict | None = None) -> None:
    """Save config + weights (+ JSON-able facts such as the encoder used)."""
    torch_save({"format": FORMAT, "format_version": 1, "config": model.config(),
                "state_dict": model.state_dict(), "extra": dict(extra or {})}, path)  # full disk: ENOSPC


def autoencoder_file(path: str | Path) -> Path:
    """The autoencoder file that ``path`` names: the file itself, or in a
    folder (the ``autoencoder`` stage's artifact) its ``autoencoder.pt``; a
    folder without one gives its first .pt/.pth file, also one level down."""
    p = Path(path)
    if not p.is_dir():
        return p
    if (p / AUTOENCODER_FILE).is_file():
        return p / AUTOENCODER_FILE
    found = sorted(p.glob("*.pt")) + sorted(p.glob("*.pth")) + sorted(p.glob("*/*.pt"))
    if not found:
        raise FileNotFoundError(f"{p}: no autoencoder file in this folder (expected {AUTOENCODER_FILE} or another .pt/.pth)")
    return found[0]


def load_autoencoder(path: str | Path, device: str = "cpu") -> SemanticAutoencoder:
    """Load a saved autoencoder from a file or a folder (see :func:`autoencoder_file`)."""
    p = autoencoder_file(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: autoencoder file not found")
    blob = torch_load(p, map_location=device)
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise UserInputError(f"{p}: not a semantic autoencoder file (format={blob.get('format') if isinstance(blob, dict) else type(blob).__name__!r})")
    model = SemanticAutoencoder(**blob["config"])
    model.load_state_dict(blob["state_dict"], strict=True)
    return model.to(device).eval()


def autoencoder_extra(path: str | Path) -> dict:
    """The facts saved with an autoencoder (e.g. which encoder fed it)."""
    p = autoencoder_file(path)
    return dict(torch_load(p).get("extra") or {})


def autoencoder_loss(recon: torch.Tensor, target: torch.Tensor, cos_weight: float = 1.0) -> torch.Tensor:
    """MSE + cos_weight * (1 - cosine similarity), both averaged over pixels."""
    return F.mse_loss(recon, target) + cos_weight * (1.0 - F.cosine_similarity(recon, target, dim=-1)).mean()


def weighted_autoencoder_loss(recon: torch.Tensor, target: torch.Tensor, counts: torch.Tensor,
                              cos_weight: float = 1.0) -> torch.Tensor:
    """:func:`autoencoder_loss` of the batch in which row k of ``target`` is
    ``counts[k]`` pixels: each row's terms weighted by its share of them."""
    share = counts.to(recon.dtype) / counts.sum()
    sq = ((recon - target) ** 2).mean(-1)
    return (share * sq).sum() + cos_weight * (share * (1.0 - F.cosine_similarity(recon, target, dim=-1))).sum()


@dataclass
class AETrainResult:
    model: SemanticAutoencoder
    losses: list[float] = field(default_factory=list)
    steps: int = 0
    epochs: int = 0


class FrameSource(Protocol):
    """Anything with ``read(i) -> (h, w, C) float32``; a FeatureStore qualifies.
    A source whose ``class_ids_coded`` is true also has ``read_ids(i) -> (h,
    w)`` class ids, the maps being their rows of the labels encoder's table:
    then pixels are drawn and evaluated per class id, with the same results."""

    def read(self, i: int) -> np.ndarray: ...


def _coded(source: FrameSource) -> bool:
    return bool(getattr(source, "class_ids_coded", False))


def _frame_pixels(source: FrameSource, i: int, count: int, rng: np.random.Generator) -> np.ndarray:
    """:func:`sample_pixels` of frame ``i`` (the same draws), without expanding a class-id map."""
    if not _coded(source):
        return sample_pixels(source.read(i), count, rng)
    from .labels import class_embedding_table

    return class_embedding_table()[_frame_ids(source, i, count, rng)]


def _frame_ids(source: FrameSource, i: int, count: int, rng: np.random.Generator) -> np.ndarray:
    """The class ids of :func:`_frame_pixels`' pixels (a class-id source)."""
    ids = source.read_ids(i).reshape(-1)  # type: ignore[attr-defined]
    idx = _pixel_draw(ids.size, count, rng)
    return ids if idx is None else ids[idx]


def _step_loss(model: SemanticAutoencoder, rows: np.ndarray, per_class: bool, cos_weight: float) -> torch.Tensor:
    """The loss of one step's pixels: feature rows, or a class-id source's ids."""
    if rows.ndim == 2:
        x = torch.from_numpy(rows)
        return autoencoder_loss(model(x), x, cos_weight)
    from .labels import class_embedding_table

    if not per_class:  # the per-pixel reference
        x = torch.from_numpy(class_embedding_table()[rows])
        return autoencoder_loss(model(x), x, cos_weight)
    ids, counts = np.unique(rows, return_counts=True)
    x = torch.from_numpy(class_embedding_table()[ids])
    return weighted_autoencoder_loss(model(x), x, torch.from_numpy(counts), cos_weight)


def train_autoencoder(source: FrameSource, frames: Sequence[int], cfg: AETrainConfig | None = None,
                      progress: Callable[[float, str], None] | None = None, per_class: bool = True) -> AETrainResult:
    """Train on the feature maps of ``frames`` read one at a time from ``source``.

    ``per_class=False`` runs a class-id source's steps pixel by pixel (the
    reference its per-class steps are tested against)."""
    cfg = cfg or AETrainConfig()
    if not frames:
        raise ValueError("autoencoder: no training frames")
    gen = torch.Generator().manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    torch.manual_seed(cfg.seed)  # layer init
    in_dim = _frame_pixels(source, frames[0], 1, np.random.default_rng(0)).shape[-1]
    model = SemanticAutoencoder(in_dim=in_dim, latent_dim=cfg.latent_dim)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    result = AETrainResult(model=model)
    per_step, per_frame = cfg.frames_per_step, cfg.pixels_per_frame
    if cfg.max_steps is not None and cfg.epochs * -(-len(frames) // per_step) > cfg.max_steps:
        # more frames than the step budget: each step pools a few frames, and
        # draws from each only its share of the step's pixels (not 8,192 to drop)
        per_step = -(-cfg.epochs * len(frames) // cfg.max_steps)
        per_frame = min(per_frame, -(-cfg.max_pixels_per_step // per_step))
    steps_per_epoch = -(-len(frames) // per_step)
    epochs = max(cfg.epochs, -(-cfg.min_steps // steps_per_epoch))
    result.epochs = epochs
    total = epochs * len(frames)
    done = 0
    draw = _frame_ids if _coded(source) else _frame_pixels
    # a class-id step multiplies a few rows: a second thread only waits on
    # the first (about 7x the step's time on 2 busy cores, docs/dynamic.md), and
    # one thread's sums do not depend on the machine's thread count
    with torch_threads(1 if per_class and _coded(source) else None):
        for epoch in range(epochs):
            order = rng.permutation(len(frames))
            for s in range(0, len(order), per_step):
                batch = []
                for j in order[s : s + per_step]:
                    batch.append(draw(source, frames[int(j)], per_frame, rng))
                    done += 1
                rows = np.concatenate(batch)
                if rows.shape[0] > cfg.max_pixels_per_step:  # the subset picked before expanding ids to features
                    rows = rows[torch.randperm(rows.shape[0], generator=gen)[: cfg.max_pixels_per_step].numpy()]
                loss = _step_loss(model, rows, per_class, cfg.cos_weight)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                result.losses.append(float(loss.detach()))
                result.steps += 1
                if progress is not None:
                    progress(done / total, f"epoch {epoch + 1}/{epochs} loss {result.losses[-1]:.4f}")
    model.eval()
    return result


def sample_pixels(fmap: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """``count`` feature vectors of an (h, w, C) map, every pixel equally likely (no repeats)."""
    h, w, c = fmap.shape
    flat = fmap.reshape(-1, c)
    idx = _pixel_draw(flat.shape[0], count, rng)
    return (flat if idx is None else flat[idx]).astype(np.float32, copy=False)


def _pixel_draw(n: int, count: int, rng: np.random.Generator) -> np.ndarray | None:
    """Sorted indices of ``count`` of ``n`` pixels without repeats (None: take all)."""
    return None if count >= n else np.sort(rng.choice(n, size=count, replace=False))


@torch.no_grad()
def _evaluate_per_class(model: SemanticAutoencoder, source: FrameSource, frames: Sequence[int],
                        rows_per_step: int) -> dict[str, float]:
    """:func:`evaluate_autoencoder` of a class-id source: the same sums and
    the same strided samples for the percentile, from one pass per class."""
    from .labels import class_embedding_table

    table = torch.from_numpy(class_embedding_table().copy())
    rec = model(table)
    cos_c = F.cosine_similarity(rec, table, dim=-1).double().numpy()
    err_c = ((rec - table) ** 2).sum(-1).double().numpy()
    total, count, sq = 0.0, 0, 0.0
    lows = []
    for i in frames:
        ids = source.read_ids(i).reshape(-1).astype(np.int64)  # type: ignore[attr-defined]
        hist = np.bincount(ids, minlength=len(cos_c))
        total += float(hist @ cos_c)
        sq += float(hist @ err_c)
        count += ids.size
        for s in range(0, ids.size, rows_per_step):
            block = ids[s : s + rows_per_step]
            lows.append(cos_c[block[:: max(1, block.size // 4096)]].astype(np.float32))
    return _cosine_summary(total, count, sq, lows, model.in_dim)


def _cosine_summary(total: float, count: int, sq: float, lows: list[np.ndarray], in_dim: int) -> dict[str, float]:
    return {"cosine_mean": total / count, "cosine_p05": float(np.percentile(np.concatenate(lows), 5)),
            "mse": sq / (count * in_dim), "pixels": count}


@torch.no_grad()
def evaluate_autoencoder(model: SemanticAutoencoder, source: FrameSource, frames: Sequence[int],
                         rows_per_step: int = 65536) -> dict[str, float]:
    """Mean (and 5th percentile) reconstruction cosine over every pixel of ``frames``."""
    if not frames:
        raise ValueError("autoencoder evaluation: no held-out frames")
    if _coded(source):  # identical pixels give identical results: each class id once, weighted by its pixels
        return _evaluate_per_class(model, source, frames, rows_per_step)
    total, count, sq = 0.0, 0, 0.0
    lows = []
    for i in frames:
        x = torch.from_numpy(source.read(i).reshape(-1, model.in_dim))
        for s in range(0, x.shape[0], rows_per_step):
            xb = x[s : s + rows_per_step]
            rec = model(xb)
            cos = F.cosine_similarity(rec, xb, dim=-1)
            total += float(cos.sum())
            count += cos.numel()
            sq += float(((rec - xb) ** 2).sum())
            lows.append(cos[:: max(1, cos.numel() // 4096)].numpy())
    return _cosine_summary(total, count, sq, lows, model.in_dim)


@torch.no_grad()
def encode_map(model: SemanticAutoencoder, fmap: np.ndarray, rows_per_step: int = 65536) -> np.ndarray:
    """(h, w, C) feature map -> (h, w, latent) float32 latents."""
    h, w, c = fmap.shape
    x = torch.from_numpy(np.ascontiguousarray(fmap, dtype=np.float32).reshape(-1, c))
    out = torch.cat([model.encode(x[s : s + rows_per_step]) for s in range(0, x.shape[0], rows_per_step)])
    return out.reshape(h, w, -1).numpy()
