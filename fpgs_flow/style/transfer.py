"""The streamed stylisation of a Gaussian store (:func:`stylize_store`).

It computes what :func:`fpgs_flow.style.dense.stylize_dense` computes, with
at most two shards of the scene in memory (the one being finished and the
next, already being computed): global statistics are merged
exactly across chunks (Chan), and the statistics of iteration t+1 are
accumulated while iteration t is written, so T iterations cost T passes. The
per-chunk arithmetic is :class:`fpgs_flow.style.kernel.TransferKernel`, run
on sub-chunks spread over torch's thread count of single-threaded workers
(:class:`fpgs_flow.style.workers.ChunkWorkers`) while the main thread reads
and writes; the scene-only work comes from a
:class:`fpgs_flow.style.scene_cache.SceneCache`.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from fpgs_flow.errors import UserInputError

from .adain import MatchedMoments, RunningMoments
from .dense import dc_to_rgb, opaque_mask
from .dictionary import StyleDictionary, dictionary_global_code
from .kernel import TransferKernel, bf16_matmul_supported, linear_act
from .networks import StyleNets
from .options import Progress, StylizeOptions
from .scene_cache import SceneCache, row_chunks
from .workers import ChunkWorkers

#: rows of one compute sub-chunk: its (rows, 128) float32 temporaries (2 MB)
#: stay in one core's L2 (on the 2-core EPYC 8,192 rows took about 25 % more CPU time)
COMPUTE_ROWS = 4096
#: rows read at a time (the scene cache's and the store's chunk rows): compute
#: starts on the first piece while the rest of a shard is read
PIECE_ROWS = 65536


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
    content_mean_before: float  # mean over channels of the input's content mean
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
            raise UserInputError(f"dictionary keys are {keys.shape[1]}-d but the scene's semantic features are {basis.shape[0]}-d "
                                 "(different semantic encoders for scene and references?)")
        self.cosine = opt.attention == "cosine"
        k = torch.nn.functional.normalize(keys, dim=-1) if self.cosine else keys
        self.proj_t = ((k @ basis) / opt.temperature).contiguous()  # (T, r): the logits' linear layer
        self.offset = (mean @ k.T) / opt.temperature  # (T,)
        self.cache = cache

    def block(self, bs: int, be: int) -> Callable[[int, int], Tensor]:
        """Read rows [bs, be) of the cache once; return weights(s, e), the
        attention (e - s, T) of sub-ranges of that block."""
        coeffs = np.asarray(self.cache.group["coeffs"][bs:be])
        norms = np.asarray(self.cache.group["norms"][bs:be]) if self.cosine else None

        def weights(s: int, e: int) -> Tensor:
            logits = linear_act(torch.from_numpy(coeffs[s:e]).float(), self.proj_t, self.offset)
            if norms is not None:
                logits = logits / torch.from_numpy(norms[s:e]).clamp_min(1e-12)[:, None]
            return torch.softmax(logits, dim=-1)

        return weights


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


def _moments_of(kernel: TransferKernel, f: Tensor, opaque: Tensor, attn: Tensor | None, t_rows: int | None,
                need_moments: bool = True) -> tuple[RunningMoments | None, MatchedMoments | None]:
    """One sub-chunk's content moments (its opaque rows), and per dictionary row
    with ``t_rows`` (``matched``); merged in order by the caller."""
    f = f.float()
    if not bool(opaque.all()):  # with threshold 0 every finite opacity passes: no gather
        f, attn = f[opaque], None if attn is None else attn[opaque]
    moments = RunningMoments.of(f) if need_moments else None
    rows = MatchedMoments.empty(t_rows, kernel.channels).add(attn, f) if t_rows else None
    return moments, rows


def _merge(total: tuple[RunningMoments | None, MatchedMoments | None],
           part: tuple[RunningMoments | None, MatchedMoments | None]) -> tuple[RunningMoments | None, MatchedMoments | None]:
    m, r = total
    if m is not None and part[0] is not None:
        m = m.merge(part[0])
    if r is not None and part[1] is not None:
        r = MatchedMoments(r.weight + part[1].weight, r.s1 + part[1].s1, r.s2 + part[1].s2)
    return m, r


def _scan_input(store: Any, kernel: TransferKernel, attention: _AttentionFromCache | None, t_rows: int, rows: int,
                opacity_threshold: float, need_moments: bool, workers: ChunkWorkers) -> tuple[RunningMoments, MatchedMoments | None]:
    """A pass over the input colours: their content moments (when not cached)
    and, given the attention, their moments per dictionary row (``matched``)."""
    total = (RunningMoments.empty(kernel.channels), MatchedMoments.empty(t_rows, kernel.channels) if attention is not None else None)
    for bs, be in row_chunks(store.n, max(rows, int(store.shard_rows))):
        blk = store.read(["sh_dc", "opacity_logits"], bs, be)
        weights = attention.block(bs, be) if attention is not None else None

        def work(r: tuple[int, int]) -> tuple[RunningMoments | None, MatchedMoments | None]:
            s, e = r
            f = kernel.features(dc_to_rgb(torch.from_numpy(blk["sh_dc"][s:e])))
            opaque = opaque_mask(torch.from_numpy(blk["opacity_logits"][s:e]), opacity_threshold)
            return _moments_of(kernel, f, opaque, weights(s, e) if weights is not None else None,
                               t_rows if weights is not None else None, need_moments)

        for part in workers.map(work, row_chunks(be - bs, rows)):
            total = _merge(total, part)
    return total


def _transfer_rows(kernel: TransferKernel, piece: dict[str, np.ndarray], out: np.ndarray, weights: Any, s: int, e: int,
                   opacity_threshold: float, stats: bool, t_rows: int | None) -> tuple[RunningMoments | None, MatchedMoments | None]:
    """One sub-chunk, rows [s, e) of a piece (``weights``: its attention; ``out``:
    the piece's rows of the new colours), and with ``stats`` the moments of the
    new colours' features for the next iteration."""
    attn = weights(s, e) if weights is not None else None
    dc = kernel.transfer(kernel.features(dc_to_rgb(torch.from_numpy(piece["sh_dc"][s:e]))), attn)
    out[s:e] = dc.numpy()  # rows of its own: the threads never write the same ones
    if not stats:
        return None, None
    opaque = opaque_mask(torch.from_numpy(piece["opacity_logits"][s:e]), opacity_threshold)
    return _moments_of(kernel, kernel.features(dc_to_rgb(dc)), opaque, attn, t_rows)


def _transfer_pass(
    src: Any, out: Any, kernel: TransferKernel, attention: _AttentionFromCache | None, io_ranges: list[tuple[int, int]],
    rows: int, opacity_threshold: float, *, next_stats: tuple[int, int | None] | None, zero_rest: int,
    ply_writer: Any, progress: Progress | None, workers: ChunkWorkers,
) -> tuple[RunningMoments | None, MatchedMoments | None, Any]:
    """One iteration: read ``src``'s colours shard by shard, transfer them with
    the kernel's current statistics, write them to ``out`` (and the .ply).
    With ``next_stats`` = (channels, dictionary rows or None) the moments of
    the new colours for the next iteration are accumulated on the way.

    The compute threads wait for I/O only at the start and the end of a
    pass: a shard's sub-chunks are queued piece by piece as its rows are
    read, and the next shard is read and queued before this one is written."""
    nxt = RunningMoments.empty(next_stats[0]) if next_stats else None
    nxt_rows = MatchedMoments.empty(next_stats[1], next_stats[0]) if next_stats and next_stats[1] else None

    def queue(bs: int, be: int) -> tuple[int, int, np.ndarray, list[Any]]:
        # piece by piece: the threads start on the first piece while the rest is read
        new_dc = np.empty((be - bs, 3), np.float32)
        jobs = []
        for ps, pe in row_chunks(be - bs, max(rows, PIECE_ROWS)):
            piece = src.read(["sh_dc", "opacity_logits"], bs + ps, bs + pe)
            weights = attention.block(bs + ps, bs + pe) if attention is not None else None
            jobs += [workers.submit(_transfer_rows, kernel, piece, new_dc[ps:pe], weights, s, e, opacity_threshold,
                                    nxt is not None, next_stats[1] if nxt_rows is not None else None)
                     for s, e in row_chunks(pe - ps, rows)]
        return bs, be, new_dc, jobs

    pending = queue(*io_ranges[0]) if io_ranges else None
    for i in range(len(io_ranges)):
        bs, be, new_dc, jobs = pending
        pending = queue(*io_ranges[i + 1]) if i + 1 < len(io_ranges) else None
        for job in jobs:  # in order: the merged statistics are a sequential run's
            nxt, nxt_rows = _merge((nxt, nxt_rows), job.result())
        write = {"sh_dc": new_dc}
        if zero_rest:
            write["sh_rest"] = np.zeros((be - bs, zero_rest, 3), np.float32)
        out.write_rows(bs, write)
        if ply_writer is not None:
            ply_writer = _write_template_ply(ply_writer, new_dc, src.read(["means"], bs, be)["means"])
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
    options: StylizeOptions | None = None,
    chunk_rows: int | None = None,
    ply_path: str | Path | None = None,
    ply_template: str | Path | None = None,
    progress: Progress | None = None,
) -> tuple[Any, StylizeReport]:
    """Stylise ``store`` into a new store at ``out_path`` (and optionally a .ply).

    ``ply_template``, the input store's own .ply (written once per scene with
    the scene cache), lets the .ply be written by replacing its colour
    columns instead of reading every field of the new store back.

    Semantic mode needs ``cache`` (from :func:`fpgs_flow.style.scene_cache.build_scene_cache`) with
    semantics; without semantics the dictionary's global code is used."""
    opt = options or StylizeOptions()
    semantic = opt.semantic and dictionary.size > 1
    if semantic and (cache is None or not cache.has_semantics):
        raise UserInputError("semantic stylisation needs a scene cache built from the store's latents "
                             "and the scene's AE decoder (or run with semantic off)")
    if cache is not None and cache.n != store.n:
        raise UserInputError(f"scene cache {cache.path} has {cache.n} rows, store {store.path} has {store.n}")
    # compute in small sub-chunks (they stay in CPU caches: elementwise work
    # on 65,536 x 128 tensors is memory-bound here), read/write whole shards
    rows = int(chunk_rows or COMPUTE_ROWS)
    n = store.n
    t_start = time.perf_counter()
    num_rest = store.array("sh_rest").shape[1]
    rewritten = {"sh_dc"} | ({"sh_rest"} if opt.zero_sh_rest and num_rest else set())
    out = store.clone_for_rewrite(out_path, rewritten)
    attention = _AttentionFromCache(cache, dictionary, opt) if semantic else None
    kernel = TransferKernel(nets, opt.precision)
    if semantic:  # style code per dictionary row, picked by each Gaussian's attention
        style_mean, style_std = dictionary.mu.float(), dictionary.sigma.float()
    else:
        style_mean, style_std = dictionary_global_code(dictionary)

    matched = attention is not None and opt.content_stats == "matched"
    dim = kernel.channels
    moments = cache.content_moments(nets.mlp_fingerprint()) if cache is not None else None
    if moments is not None and cache.group.attrs.get("opacity_threshold", 0.0) != opt.opacity_threshold:
        moments = None
    used_cached = moments is not None
    with ChunkWorkers() as workers:  # compute threads: torch's thread count, restored after
        rows_stats = None
        if moments is None or matched:  # first streaming pass: statistics of the input colours
            scan, rows_stats = _scan_input(store, kernel, attention if matched else None, dictionary.size, rows,
                                           opt.opacity_threshold, need_moments=moments is None, workers=workers)
            moments = moments or scan
        if moments.n < 2:  # no content statistics to normalise by
            raise UserInputError(f"{store.path}: {moments.n:g} Gaussians have opacity > {opt.opacity_threshold}, "
                                 "the content statistics need at least 2; lower opacity_threshold")
        mean_before = moments.mean.tolist()
        pass_seconds = []
        io_ranges = row_chunks(n, max(rows, int(out.shard_rows)))  # write whole shards: no read-modify-write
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
                    zero_rest=num_rest if (it == 0 and "sh_rest" in rewritten) else 0, ply_writer=ply_writer, workers=workers,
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
        content_mean_before=float(np.mean(mean_before)), used_cached_stats=used_cached, precision=opt.precision,
        warning=(None if opt.precision == "float32" or bf16_matmul_supported() else
                 "precision bfloat16 on a CPU without native bfloat16 matmuls: float32 is faster here"),
    )
    return out, report
