"""Feed-forward stylisation of a Gaussian store, streamed in row chunks.

Equations (paper sec. 5.2-5.3), per Gaussian i and iteration t:

    F_i    = D_AE(latent_i)                              (384-d semantic feature)
    A_i    = softmax(F_i K^T / temperature)              (T dictionary rows)
    M_w,i  = A_i mu,  S_w,i = A_i sigma
    f_i^t  = E_VGG(clamp(C0 * dc_i^t + 0.5, 0, 1))       (MLP VGGNet)
    mu_c^t, sigma_c^t = mean / unbiased std of f^t over Gaussians with opacity > thr
    dc_i^{t+1} = (D_VGG(S_w,i (f_i^t - mu_c^t) / (sigma_c^t + eps) + M_w,i) - 0.5) / C0

``content_stats: matched`` (beyond the official code, which normalises every
Gaussian by the global mu_c, sigma_c) gives each dictionary row k its own
content statistics, the attention-weighted moments of the content features
m_k = sum_i A_ik f_i / sum_i A_ik (and the same for the std), and each
Gaussian mu_c,i = A_i m, sigma_c,i = A_i s: every semantic part's content
distribution is mapped onto its own part of the references. With the global
statistics a part whose content mean differs from the scene's keeps that
offset, scaled by its style std, on top of its style mean.

:func:`stylize_dense` evaluates exactly that on in-memory tensors (the
reference). :func:`stylize_store` streams it: never more than one chunk of the
scene in memory, global statistics merged exactly across chunks (Chan), and
the statistics of iteration t+1 accumulated while iteration t is written, so
T iterations cost T passes.

Scene-only work is cached once per scene (:func:`build_scene_cache`): the
384-d decoded semantic features are the expensive part (the AE decoder costs
~2 MFLOP per Gaussian) and too big to keep (1.5 KB per Gaussian), so the cache
holds their projection on a PCA basis (rank r, default 32, float16) plus the
basis and mean: attention logits are then ``coeffs @ (B^T K^T) + mean K^T``,
exact when ``rank=None`` (full basis, float32) and otherwise an approximation
whose captured variance is recorded. The cache also holds the iteration-0
content statistics. Each extra style then costs only the style-dependent work.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import Tensor

from fpgs_flow.gaussians.store import SH_C0

from .adain import RunningMoments, local_adain, style_attention
from .decoder import ColorDecoder
from .dictionary import StyleDictionary
from .kernel import Precision, TransferKernel, bf16_matmul_supported
from .vgg import MLPVGG

COMPUTE_ROWS = 8192

#: (n, latent_dim) latents -> (n, D) decoded semantic features
LatentDecoder = Callable[[Tensor], Tensor]
Progress = Callable[[float, str], None]


class StylizeOptions(BaseModel):
    """Options of the transfer itself (shared by the stage, CLI and library)."""

    model_config = ConfigDict(extra="forbid")
    iterations: int = Field(2, ge=1, le=1000, description="iterative transfer passes (paper: 2)")
    temperature: float = Field(100.0, gt=0, description="softmax temperature of the style attention")
    attention: Literal["dot", "cosine"] = "dot"
    eps: float = Field(0.01, ge=0, description="added to sigma_c in AdaIN (official: 0.01)")
    opacity_threshold: float = Field(0.0, ge=0, lt=1, description="statistics use Gaussians with opacity > this")
    zero_sh_rest: bool = False
    semantic: bool = True
    content_stats: Literal["global", "matched"] = Field(
        "global", description="content mean/std of AdaIN: global over the scene (official) or per matched dictionary row")
    precision: Precision = Field(
        "float32", description="float32, or bfloat16 hidden layers (faster on CPUs with AMX / AVX512-BF16; colours within ~2e-3)")


@dataclass
class StyleNets:
    """The two fixed networks: MLP VGGNet (RGB -> relu2_1) and D_VGG."""

    mlp_vgg: MLPVGG
    decoder: ColorDecoder

    def fingerprint(self) -> str:
        h = hashlib.sha256()
        for m in (self.mlp_vgg, self.decoder):
            for k, v in m.state_dict().items():
                h.update(k.encode())
                h.update(v.detach().float().cpu().numpy().tobytes())
        return h.hexdigest()[:16]

    def mlp_fingerprint(self) -> str:
        h = hashlib.sha256()
        for k, v in self.mlp_vgg.state_dict().items():
            h.update(k.encode())
            h.update(v.detach().float().cpu().numpy().tobytes())
        return h.hexdigest()[:16]


def dc_to_rgb(dc: Tensor) -> Tensor:
    return (SH_C0 * dc + 0.5).clamp(0.0, 1.0)


def rgb_to_dc(rgb: Tensor) -> Tensor:
    return (rgb - 0.5) / SH_C0


def _opaque(opacity_logits: Tensor, threshold: float) -> Tensor:
    return torch.sigmoid(opacity_logits.reshape(-1)) > threshold


# =========================================================================== dense reference
@torch.no_grad()
def stylize_dense(
    sh_dc: Tensor,
    opacity_logits: Tensor,
    latents: Tensor | None,
    dictionary: StyleDictionary,
    nets: StyleNets,
    ae_decode: LatentDecoder | None,
    options: StyleOptionsLike = None,
) -> Tensor:
    """The paper's equations on whole in-memory tensors: returns the new SH DC (N, 3).

    Reference implementation for tests; :func:`stylize_store` must match it."""
    opt = options or StylizeOptions()
    mu, sigma = dictionary.mu.float(), dictionary.sigma.float()
    attn = None
    if opt.semantic and dictionary.size > 1:
        if latents is None or ae_decode is None:
            raise ValueError("semantic stylisation needs latents and an AE decoder")
        attn = style_attention(ae_decode(latents.float()), dictionary.keys.float(), opt.temperature, opt.attention)
        mean_w, std_w = attn @ mu, attn @ sigma
    else:
        mean_w, std_w = _global_code(dictionary, opt)
    mask = _opaque(opacity_logits, opt.opacity_threshold)
    dc = sh_dc.float()
    for _ in range(opt.iterations):
        f = nets.mlp_vgg(dc_to_rgb(dc))
        fo = f[mask].double()
        mu_c, sd_c = fo.mean(0).float(), fo.std(0, unbiased=True).float()
        if attn is not None and opt.content_stats == "matched":
            rows = MatchedMoments.empty(attn.shape[1], f.shape[1]).add(attn[mask], f[mask])
            row_mean, row_std = rows.finalize(mu_c, sd_c)
            mu_c, sd_c = attn @ row_mean, attn @ row_std
        dc = rgb_to_dc(nets.decoder(local_adain(f, mu_c, sd_c, mean_w, std_w, opt.eps)))
    return dc


@dataclass
class MatchedMoments:
    """Attention-weighted content moments per dictionary row (``content_stats:
    matched``): sums of A_ik, A_ik f_i and A_ik f_i^2 in float64, merged across
    chunks by addition."""

    weight: Tensor  # (T,)
    s1: Tensor  # (T, C)
    s2: Tensor  # (T, C)

    @classmethod
    def empty(cls, rows: int, dim: int) -> MatchedMoments:
        z = torch.zeros(rows, dim, dtype=torch.float64)
        return cls(torch.zeros(rows, dtype=torch.float64), z, z.clone())

    def add(self, attn: Tensor, f: Tensor) -> MatchedMoments:
        """Accumulate rows (opaque Gaussians only): attention (n, T), features (n, C)."""
        a, x = attn.double(), f.double()
        return MatchedMoments(self.weight + a.sum(0), self.s1 + a.T @ x, self.s2 + a.T @ (x * x))

    def finalize(self, fallback_mean: Tensor, fallback_std: Tensor) -> tuple[Tensor, Tensor]:
        """(T, C) mean and std (weighted, with the n/(n-1) correction of an
        unbiased std); rows that almost no Gaussian attends to take the global
        statistics (their weight in any Gaussian's mix is negligible anyway)."""
        w = self.weight[:, None]
        mean = self.s1 / w.clamp_min(1e-12)
        var = (self.s2 / w.clamp_min(1e-12) - mean * mean).clamp_min(0.0) * (w / (w - 1.0).clamp_min(1e-12))
        used = self.weight > 1.0
        mean = torch.where(used[:, None], mean, fallback_mean.double()[None])
        std = torch.where(used[:, None], var.sqrt(), fallback_std.double()[None])
        return mean.float(), std.float()


StyleOptionsLike = StylizeOptions | None


def _global_code(dictionary: StyleDictionary, opt: StylizeOptions) -> tuple[Tensor, Tensor]:
    """Style code used without semantics: the dictionary's single row, or the
    pixel-weighted mean of its rows when a multi-row dictionary is given."""
    if dictionary.size == 1:
        return dictionary.mu[0].float(), dictionary.sigma[0].float()
    w = torch.from_numpy(np.asarray(dictionary.pixel_fraction, dtype=np.float64)).float()
    w = w / w.sum()
    return w @ dictionary.mu.float(), w @ dictionary.sigma.float()


# =========================================================================== scene cache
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
        if not (path / "zarr.json").is_file():
            raise FileNotFoundError(f"scene style cache not found: {path}")
        g = zarr.open_group(str(path), mode=mode, zarr_format=3)
        if g.attrs.get("kind") != "fpgs_flow.style.scene_cache":
            raise ValueError(f"{path}: not a scene style cache")
        return cls(g, path)

    def basis(self) -> tuple[Tensor, Tensor]:
        return torch.from_numpy(np.asarray(self.group["basis"][:])), torch.from_numpy(np.asarray(self.group["mean"][:]))

    def content_moments(self, mlp_fingerprint: str) -> RunningMoments | None:
        d = self.group.attrs.get("content_moments", {}).get(mlp_fingerprint)
        return RunningMoments.from_dict(d) if d else None


def _chunks(n: int, rows: int) -> list[tuple[int, int]]:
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
    ranges = _chunks(n, rows)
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
    t0 = time.perf_counter()
    for i, (s, e) in enumerate(ranges):
        chunk = store.read(fields, s, e)
        if semantic:
            f = ae_decode(torch.from_numpy(chunk["latents"]).float())
            coeffs[s:e] = ((f - mean32) @ basis32).numpy().astype(dtype)
            norms[s:e] = f.norm(dim=1).numpy()
        if nets is not None:
            fc = nets.mlp_vgg(dc_to_rgb(torch.from_numpy(chunk["sh_dc"])))
            moments = moments.add(fc[_opaque(torch.from_numpy(chunk["opacity_logits"]), opacity_threshold)])
        if progress is not None:
            progress((i + 1) / len(ranges), f"scene cache {e}/{n} Gaussians")
    if nets is not None:
        attrs["content_moments"] = {nets.mlp_fingerprint(): moments.to_dict()}
        attrs["opacity_threshold"] = opacity_threshold
    attrs["build_seconds"] = time.perf_counter() - t0
    g.attrs.update(attrs)
    return SceneCache(g, out)


# =========================================================================== streamed transfer
@dataclass
class StylizeReport:
    n: int
    iterations: int
    semantic: bool
    dictionary_rows: int
    seconds: float
    pass_seconds: list[float]
    gaussians_per_s: float
    flops: float
    content_mean_before: list[float]
    used_cached_stats: bool
    precision: str = "float32"
    warning: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def _transfer_flops(nets: StyleNets, rank: int, t_rows: int, semantic: bool, matched: bool, iterations: int,
                    scan_pass: bool) -> float:
    """Matmul FLOPs per Gaussian of a whole transfer (2 * MACs), for throughput
    reports: every pass evaluates MLP VGGNet, the style lookup and D_VGG, every
    pass but the last MLP VGGNet once more for the next statistics, and a scan
    pass (when the input's statistics are not cached, or matched) MLP VGGNet."""
    mlp = sum(p.numel() for n_, p in nets.mlp_vgg.named_parameters() if n_.endswith("weight"))
    dec = sum(p.numel() for p in nets.decoder.parameters())
    c = nets.mlp_vgg.model[5].out_features
    logits = rank * t_rows if semantic else 0
    lookup = t_rows * c * (4 if matched else 2) if semantic else 0
    rows_moments = 2 * t_rows * c if matched else 0  # A^T f and A^T f^2
    macs = iterations * (mlp + logits + lookup + dec) + (iterations - 1) * (mlp + rows_moments)
    if scan_pass:
        macs += mlp + (logits + rows_moments if matched else 0)
    return 2.0 * macs


class _AttentionFromCache:
    """Attention rows over one style dictionary, from the rows of a cache."""

    def __init__(self, cache: SceneCache, dictionary: StyleDictionary, opt: StylizeOptions) -> None:
        basis, mean = cache.basis()
        keys = dictionary.keys.float()
        if keys.shape[1] != basis.shape[0]:
            raise ValueError(f"dictionary keys are {keys.shape[1]}-d but the scene's semantic features are {basis.shape[0]}-d "
                             "(different semantic encoders for scene and references?)")
        self.cosine = opt.attention == "cosine"
        k = torch.nn.functional.normalize(keys, dim=-1) if self.cosine else keys
        self.proj = (basis.T @ k.T) / opt.temperature  # (r, T)
        self.offset = (mean @ k.T) / opt.temperature  # (T,)
        self.cache = cache

    def block(self, bs: int, be: int) -> Callable[[int, int], Tensor]:
        """Read rows [bs, be) of the cache once; return weights(s, e), the
        attention (e - s, T) of sub-ranges of that block."""
        coeffs = np.asarray(self.cache.group["coeffs"][bs:be])
        norms = np.asarray(self.cache.group["norms"][bs:be]) if self.cosine else None

        def weights(s: int, e: int) -> Tensor:
            logits = torch.from_numpy(coeffs[s:e]).float() @ self.proj + self.offset
            if norms is not None:
                logits = logits / torch.from_numpy(norms[s:e]).clamp_min(1e-12)[:, None]
            return torch.softmax(logits, dim=-1)

        return weights


def _clone_store(src: Any, dst: Path, rewritten: set[str]) -> Any:
    """A copy of the input store at ``dst``, open for writing; the input is
    never opened writable. For local stores the chunk files of arrays that
    stay unchanged are hard links (no bytes copied: a style of a 10M-Gaussian
    scene writes only its colours); metadata files are copied, since zarr
    rewrites them in place, and the chunks of ``rewritten`` arrays are left
    out (they are written whole)."""
    from fpgs_flow.gaussians.store import GaussianStore

    if dst.exists():
        shutil.rmtree(dst)
    src_path = Path(str(src.path))
    if "://" in str(src.path) or not src_path.is_dir():
        src.copy_to(dst)
        return GaussianStore.open(dst, mode="r+")
    for root, _, files in os.walk(src_path):
        rel = Path(root).relative_to(src_path)
        (dst / rel).mkdir(parents=True, exist_ok=True)
        array = rel.parts[0] if rel.parts else None
        for name in files:
            s, d = Path(root) / name, dst / rel / name
            if name == "zarr.json" or array is None:
                shutil.copy2(s, d)
            elif array in rewritten:
                continue
            else:
                try:
                    os.link(s, d)
                except OSError:  # another file system: copy
                    shutil.copy2(s, d)
    return GaussianStore.open(dst, mode="r+")


def _open_template_ply(template: str | Path | None, path: str | Path, out: Any, zero_sh_rest: bool) -> Any:
    """A :class:`TemplatePlyWriter` from the scene's own .ply, or None when
    there is none or it does not fit this store (the .ply is then written
    from the store after the last pass)."""
    from fpgs_flow.gaussians.ply import TemplatePlyWriter

    if template is None or not Path(template).is_file():
        return None
    try:
        return TemplatePlyWriter(template, path, out.n, out.sh_degree, zero_sh_rest=zero_sh_rest)
    except ValueError:
        return None


def _write_template_ply(writer: Any, sh_dc: np.ndarray, means: np.ndarray) -> Any:
    """Append rows to the template .ply; on a mismatch close it and return
    None (the caller then writes the .ply from the store)."""
    try:
        writer.write_rows(sh_dc, means)
        return writer
    except ValueError:
        writer.close()
        return None


def _scan_input(store: Any, kernel: TransferKernel, attention: _AttentionFromCache | None, t_rows: int, rows: int,
                opacity_threshold: float, need_moments: bool) -> tuple[RunningMoments, MatchedMoments | None]:
    """A pass over the input colours: their content moments (when not cached)
    and, given the attention, their moments per dictionary row (``matched``)."""
    scan = RunningMoments.empty(kernel.channels)
    rows_stats = MatchedMoments.empty(t_rows, kernel.channels) if attention is not None else None
    for bs, be in _chunks(store.n, max(rows, int(store.shard_rows))):
        blk = store.read(["sh_dc", "opacity_logits"], bs, be)
        weights = attention.block(bs, be) if attention is not None else None
        for s, e in _chunks(be - bs, rows):
            f = kernel.features(dc_to_rgb(torch.from_numpy(blk["sh_dc"][s:e]))).float()
            opaque = _opaque(torch.from_numpy(blk["opacity_logits"][s:e]), opacity_threshold)
            if need_moments:
                scan = scan.add(f[opaque])
            if weights is not None:
                rows_stats = rows_stats.add(weights(s, e)[opaque], f[opaque])
    return scan, rows_stats


def _transfer_pass(
    src: Any, out: Any, kernel: TransferKernel, attention: _AttentionFromCache | None, io_ranges: list[tuple[int, int]],
    rows: int, opacity_threshold: float, *, next_stats: tuple[int, int | None] | None, zero_rest: int,
    ply_writer: Any, progress: Progress | None,
) -> tuple[RunningMoments | None, MatchedMoments | None, Any]:
    """One iteration: read ``src``'s colours shard by shard, transfer them with
    the kernel's current statistics, write them to ``out`` (and the .ply).
    With ``next_stats`` = (channels, dictionary rows or None) the moments of
    the new colours for the next iteration are accumulated on the way."""
    nxt = RunningMoments.empty(next_stats[0]) if next_stats else None
    nxt_rows = MatchedMoments.empty(next_stats[1], next_stats[0]) if next_stats and next_stats[1] else None
    for i, (bs, be) in enumerate(io_ranges):
        fields = ["sh_dc", "opacity_logits"] + (["means"] if ply_writer is not None else [])
        block = src.read(fields, bs, be)
        weights = attention.block(bs, be) if attention is not None else None
        new_dc = np.empty_like(block["sh_dc"])
        for s, e in _chunks(be - bs, rows):
            attn = weights(s, e) if weights is not None else None
            dc = kernel.transfer(kernel.features(dc_to_rgb(torch.from_numpy(block["sh_dc"][s:e]))), attn)
            new_dc[s:e] = dc.numpy()
            if nxt is not None:
                f2 = kernel.features(dc_to_rgb(dc)).float()
                opaque = _opaque(torch.from_numpy(block["opacity_logits"][s:e]), opacity_threshold)
                nxt = nxt.add(f2[opaque])
                if nxt_rows is not None:
                    nxt_rows = nxt_rows.add(attn[opaque], f2[opaque])
        write = {"sh_dc": new_dc}
        if zero_rest:
            write["sh_rest"] = np.zeros((be - bs, zero_rest, 3), np.float32)
        out.write_rows(bs, write)
        if ply_writer is not None:
            ply_writer = _write_template_ply(ply_writer, new_dc, block["means"])
        if progress is not None:
            progress((i + 1) / len(io_ranges), f"{be}/{out.n}")
    return nxt, nxt_rows, ply_writer


@torch.no_grad()
def stylize_store(
    store: Any,
    out_path: str | Path,
    dictionary: StyleDictionary,
    nets: StyleNets,
    *,
    cache: SceneCache | None = None,
    options: StyleOptionsLike = None,
    chunk_rows: int | None = None,
    ply_path: str | Path | None = None,
    ply_template: str | Path | None = None,
    progress: Progress | None = None,
) -> tuple[Any, StylizeReport]:
    """Stylise ``store`` into a new store at ``out_path`` (and optionally a .ply).

    ``ply_template``, the input store's own .ply (written once per scene with
    the scene cache), lets the .ply be written by replacing its colour
    columns instead of reading every field of the new store back.

    Semantic mode needs ``cache`` (from :func:`build_scene_cache`) with
    semantics; without semantics the dictionary's global code is used."""
    opt = options or StylizeOptions()
    semantic = opt.semantic and dictionary.size > 1
    if semantic and (cache is None or not cache.has_semantics):
        raise ValueError("semantic stylisation needs a scene cache built from the store's latents "
                         "and the scene's AE decoder (or run with semantic off)")
    if cache is not None and cache.n != store.n:
        raise ValueError(f"scene cache {cache.path} has {cache.n} rows, store {store.path} has {store.n}")
    # compute in small sub-chunks (they stay in CPU caches: elementwise work
    # on 65,536 x 128 tensors is memory-bound here), read/write whole shards
    rows = int(chunk_rows or COMPUTE_ROWS)
    n = store.n
    t_start = time.perf_counter()
    num_rest = store.array("sh_rest").shape[1]
    rewritten = {"sh_dc"} | ({"sh_rest"} if opt.zero_sh_rest and num_rest else set())
    out = _clone_store(store, Path(out_path), rewritten)
    attention = _AttentionFromCache(cache, dictionary, opt) if semantic else None
    kernel = TransferKernel(nets, opt.precision)
    if semantic:  # style code per dictionary row, picked by each Gaussian's attention
        style_mean, style_std = dictionary.mu.float(), dictionary.sigma.float()
    else:
        style_mean, style_std = _global_code(dictionary, opt)

    matched = attention is not None and opt.content_stats == "matched"
    dim = kernel.channels
    moments = cache.content_moments(nets.mlp_fingerprint()) if cache is not None else None
    if moments is not None and cache.group.attrs.get("opacity_threshold", 0.0) != opt.opacity_threshold:
        moments = None
    used_cached = moments is not None
    rows_stats = None
    if moments is None or matched:  # first streaming pass: statistics of the input colours
        scan, rows_stats = _scan_input(store, kernel, attention if matched else None, dictionary.size, rows,
                                       opt.opacity_threshold, need_moments=moments is None)
        moments = moments or scan
    mean_before = moments.mean.tolist()
    pass_seconds = []
    io_ranges = _chunks(n, max(rows, int(out.shard_rows)))  # write whole shards: no read-modify-write
    ply_writer = None  # the last pass writes the .ply as it goes: the colours are not read back
    try:
        for it in range(opt.iterations):
            tp = time.perf_counter()
            mu_c = torch.from_numpy(moments.mean).float()
            sd_c = torch.from_numpy(moments.std(unbiased=True)).float()
            if matched:
                kernel.set_matched(style_mean, style_std, *rows_stats.finalize(mu_c, sd_c), eps=opt.eps)
            else:
                kernel.set_global(style_mean, style_std, mu_c, sd_c, eps=opt.eps)
            last = it == opt.iterations - 1
            if last and ply_path is not None:
                ply_writer = _open_template_ply(ply_template, ply_path, out, zero_sh_rest="sh_rest" in rewritten)
            moments, rows_stats, ply_writer = _transfer_pass(
                store if it == 0 else out, out, kernel, attention, io_ranges, rows, opt.opacity_threshold,
                next_stats=None if last else (dim, dictionary.size if matched else None),
                zero_rest=num_rest if (it == 0 and "sh_rest" in rewritten) else 0, ply_writer=ply_writer,
                progress=None if progress is None else (
                    lambda f, msg, it=it: progress((it + f) / opt.iterations, f"iteration {it + 1}/{opt.iterations}: {msg}")))
            pass_seconds.append(time.perf_counter() - tp)
    except BaseException:
        if ply_writer is not None:  # an incomplete .ply must not stay open (or look finished)
            ply_writer.close()
            Path(ply_path).unlink(missing_ok=True)
        raise
    out.update_attrs(stylized=json.dumps({"semantic": semantic, "iterations": opt.iterations,
                                          "temperature": opt.temperature, "content_stats": opt.content_stats if semantic else "global",
                                          "precision": opt.precision, "sources": dictionary.sources}))
    if ply_path is not None:
        if ply_writer is not None:
            ply_writer.close()
        if ply_writer is None or ply_writer.written != n:  # no usable template: write it from the store
            from fpgs_flow.gaussians.ply import export_ply

            export_ply(out, ply_path)
    seconds = time.perf_counter() - t_start
    r = cache.group.attrs.get("rank", 0) if (cache is not None and semantic) else 0
    flops = _transfer_flops(nets, int(r), dictionary.size, semantic, matched, opt.iterations, not used_cached or matched) * n
    report = StylizeReport(
        n=n, iterations=opt.iterations, semantic=semantic, dictionary_rows=dictionary.size, seconds=seconds,
        pass_seconds=pass_seconds, gaussians_per_s=n * opt.iterations / max(sum(pass_seconds), 1e-9), flops=flops,
        content_mean_before=[float(np.mean(mean_before))], used_cached_stats=used_cached, precision=opt.precision,
        warning=(None if opt.precision == "float32" or bf16_matmul_supported() else
                 "precision bfloat16 on a CPU without native bfloat16 matmuls: float32 is faster here"),
    )
    return out, report
