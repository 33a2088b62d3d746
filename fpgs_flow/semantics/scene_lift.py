"""A scene's semantic lift as one call: the training views' features encoded
with the scene autoencoder and lifted onto the Gaussians (``average`` or
``distill``; for one block of a block-sorted scene, from the views whose
frustum meets it, or from the view parts' sums of ``lift_views``), written
to a new store, plus the debug pictures of one view. The ``lift`` stage
loads its inputs and calls :func:`lift_scene`."""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict

from fpgs_flow.errors import UserInputError
from fpgs_flow.params import MAX_STEPS, bool_field, float_field, float_item, int_field, seed_field

Fraction = float_item(ge=0.0, le=1.0)
Progress = Callable[[float, str], None]


class LiftOptions(BaseModel):
    """The lift's knobs (the ``lift`` stage's params are these)."""

    model_config = ConfigDict(extra="forbid")

    method: Literal["average", "distill"] = "average"
    #: Frames whose maps are lifted (frames.parquet split).
    splits: list[str] = ["train"]
    # distill only. Official: randn init, Adam lr 0.0025, constant. Ours by
    # default: zero init, lr 0.05 decayed log-linearly to 0.005 (on the
    # synthetic city with the labels encoder this reaches 99% class accuracy
    # in ~100 iterations, the official settings 88% after 2,000; see
    # docs/semantics.md). ``optimizer: sparse_adam`` updates only the
    # Gaussians each view reaches.
    iterations: int = int_field(300, ge=1, le=MAX_STEPS)
    lr: float = float_field(0.05, gt=0, le=100)
    lr_final: float | None = float_field(0.005, gt=0, le=100)
    init: Literal["randn", "zeros"] = "zeros"
    optimizer: Literal["adam", "sparse_adam"] = "adam"
    seed: int = seed_field()
    backend: str = "auto"
    #: Debug pictures of the first test frame (else the first frame).
    debug: bool = bool_field(True)
    #: Reference patch for the similarity heatmap: a frame of the feature store and a position (fractions).
    query_frame: str | None = None
    query_xy: tuple[Fraction, Fraction] = (0.5, 0.5)


@dataclass(frozen=True)
class LiftInputs:
    """What a lift reads: the scene, its features and autoencoder, the
    manifest's frames, and optionally the view parts' sums of this block."""

    store: Any  # GaussianStore
    features: Any  # FeatureStore
    model: Any  # SemanticAutoencoder, eval mode
    manifest: Path
    #: the encoder the autoencoder was trained on (None: not recorded)
    ae_encoder: str | None = None
    dataset_root: str | None = None
    #: this task's block (None: not block-partitioned)
    block: str | None = None
    #: lift_views parts (LiftSums), or None
    sums: Sequence[Any] | None = None


@dataclass(frozen=True)
class LiftOutcome:
    report: dict[str, Any]
    lift_seconds: float
    streamed: bool
    gaussians: int


def lift_scene(inp: LiftInputs, out_store: Path, debug_dir: Path, work_dir: Path, opt: LiftOptions,
               progress: Progress | None = None) -> LiftOutcome:
    """Lift ``inp`` into a new store at ``out_store`` (debug pictures in
    ``debug_dir``, the encoded views' cache in ``work_dir``, removed at the
    end). Raises UserInputError for inputs that do not fit together."""
    import numpy as np

    from fpgs_flow.gaussians.store import GaussianStore
    from fpgs_flow.gaussians.streaming import copy_row_range

    from .lifting import render_weight

    report_progress = progress or (lambda f, m: None)
    src, feats = inp.store, inp.features
    rows = _lift_rows(inp, opt)
    block_range = block_rows(src, inp.block)
    if inp.sums is not None:
        check_sums(inp.sums, src, opt.method)
    # a spatially indexed scene is lifted view by view from what each view
    # sees (out of core); otherwise the whole scene is held as tensors
    streamed = opt.method == "average" and src.row_bounds is not None
    if block_range is not None and not streamed:
        raise UserInputError("lift: lifting one block of a whole scene needs method 'average' and a spatially "
                             "indexed store (put an index_scene stage before lift)")
    if block_range is not None and inp.sums is None:  # encode only the views that can see this block
        rows = views_meeting(src, rows, block_range, (feats.height, feats.width))
    cache = Path(work_dir) / "_latent_maps.npy"
    t0 = time.perf_counter()
    res, views, g = _run(inp, opt, rows, block_range, streamed, cache, report_progress)
    lift_s = time.perf_counter() - t0
    latents = res.latents.numpy().astype(np.float32)
    # total render weight per Gaussian (0 = no training view sees it)
    weight_t = res.weight if opt.method == "average" else render_weight(g, views, backend=opt.backend)
    overrides = {"latents": latents, "semantic_weight": weight_t.numpy().astype(np.float32)}
    if block_range is not None:
        copy_row_range(src, out_store, *block_range, overrides=overrides)
    else:
        src.copy_to(out_store, overrides=overrides)
    out = GaussianStore.open(out_store, mode="r+")
    out.update_attrs(semantic={"method": opt.method, "encoder": feats.encoder, "latent_dim": int(latents.shape[1])})
    Path(debug_dir).mkdir(parents=True, exist_ok=True)
    pictures = debug_pictures(out, inp, opt, Path(debug_dir)) if opt.debug else {}
    cache.unlink(missing_ok=True)
    report = {"method": opt.method, "encoder": feats.encoder, "gaussians": out.n,
              "views": res.views_used if inp.sums is not None else len(views),
              "views_used": res.views_used, "streamed": streamed, "from_view_sums": inp.sums is not None,
              "rows": list(block_range) if block_range is not None else None,
              "seen_fraction": float((weight_t > 0).double().mean()),
              "iterations": res.iterations, "final_loss": res.final_loss, "debug": pictures}
    return LiftOutcome(report, lift_s, streamed, out.n)


def _lift_rows(inp: LiftInputs, opt: LiftOptions, who: str = "lift") -> list[dict]:
    """The manifest's frames of ``opt.splits`` that have features, checked
    against the autoencoder's encoder."""
    from .features import read_manifest_frames

    feats = inp.features
    rows = [f.row for f in read_manifest_frames(inp.manifest, splits=opt.splits, dataset_root=inp.dataset_root)]
    if inp.ae_encoder is not None and inp.ae_encoder != feats.encoder.get("encoder"):
        raise UserInputError(f"{who}: autoencoder was trained on {inp.ae_encoder} features but the feature store "
                             f"holds {feats.encoder.get('encoder')}")
    have = set(feats.frame_ids)
    rows = [r for r in rows if str(r["frame_id"]) in have]
    if not rows:
        raise UserInputError(f"{who}: no frames of splits {opt.splits} have features in {feats.path}")
    return rows


def lift_view_sums(inp: LiftInputs, out_sums: Path, work_dir: Path, opt: LiftOptions, *,
                   pick: Callable[[list[dict]], list[dict]] | None = None, partition: Mapping[str, str] | None = None,
                   progress: Progress | None = None) -> tuple[dict[str, Any], float]:
    """One view part's share of an average lift (``lift_views``): the views
    ``pick`` keeps (all: None; a view chunk's) encoded and rendered once from
    what each sees of a spatially indexed store, their render-weighted latent
    sums saved to ``out_sums``. Returns (report, seconds spent summing)."""
    from .lift_store import lift_sums_store
    from .views import EncodedViews, read_instance_transforms

    report_progress = progress or (lambda f, m: None)
    src = inp.store
    rows = _lift_rows(inp, opt, "lift_views")
    if pick is not None:  # a chunk beyond the views lifts none
        rows = pick(rows)
    if src.row_bounds is None:
        raise UserInputError(f"lift_views: {src.path} is not spatially indexed (put an index_scene stage before it)")
    cache = Path(work_dir) / "_latent_maps.npy"
    report_progress(0.0, f"encoding {len(rows)} views")
    views = EncodedViews(inp.features, rows, inp.model, cache_file=cache,
                         instance_transforms=read_instance_transforms(inp.manifest),
                         progress=lambda f, m: report_progress(0.1 * f, m))
    before, t0 = src.bytes_read, time.perf_counter()
    sums = lift_sums_store(src, views, backend=opt.backend, latent_dim=inp.model.latent_dim,
                           progress=lambda f, m: report_progress(0.1 + 0.85 * f, m))
    seconds = time.perf_counter() - t0
    sums.save(out_sums)
    del views
    cache.unlink(missing_ok=True)
    report = {"views": len(rows), "views_used": sums.views_used, "gaussians": src.n, "touched": len(sums.rows),
              "bytes_read": int(src.bytes_read - before), "partition": dict(partition or {})}
    return report, seconds


def _run(inp: LiftInputs, opt: LiftOptions, rows: list[dict], block_range: tuple[int, int] | None, streamed: bool,
         cache: Path, progress: Progress) -> tuple[Any, Any, Any]:
    """(lift result, encoded views or None, the scene's tensors or None)."""
    from fpgs_flow.gaussians.tensors import GaussianTensors

    from .lift_store import lift_average_store, lift_from_sums
    from .lifting import lift as run_lift
    from .views import EncodedViews, read_instance_transforms

    src = inp.store
    if inp.sums is not None:
        return lift_from_sums(inp.sums, block_range or (0, src.n)), None, None
    progress(0.0, f"encoding {len(rows)} views")
    views = EncodedViews(inp.features, rows, inp.model, cache_file=cache,
                         instance_transforms=read_instance_transforms(inp.manifest),
                         progress=lambda f, m: progress(0.1 * f, m))
    kwargs: dict[str, Any] = {"backend": opt.backend, "progress": lambda f, m: progress(0.1 + 0.8 * f, m)}
    if streamed:
        return lift_average_store(src, views, rows=block_range, **kwargs), views, None
    g = GaussianTensors.from_store(src)
    if opt.method == "distill":
        kwargs.update(iterations=opt.iterations, lr=opt.lr, lr_final=opt.lr_final, init=opt.init, seed=opt.seed,
                      optimizer=opt.optimizer)
    return run_lift(opt.method, g, views, **kwargs), views, g


def check_sums(parts: Sequence[Any], store: Any, method: str) -> None:
    """The ``lift_views`` parts must be sums over this store, for an average lift."""
    if method != "average":
        raise UserInputError(f"lift: input 'sums' holds the views' share of an average lift; method {method!r} "
                             "cannot use it")
    for part in parts:
        if part.n_rows != store.n:
            raise UserInputError(f"input 'sums': sums over a store of {part.n_rows} rows, but {store.path} has "
                                 f"{store.n} (give lift_views the same gaussians input as lift)")


def block_rows(store: Any, block: str | None) -> tuple[int, int] | None:
    """Rows of ``block`` when a block-partitioned lift reads a whole
    block-sorted scene (``block_rows`` of index_scene); None otherwise (a
    per-block store, or no block partition)."""
    rows: Mapping[str, Sequence[int]] | None = store.attrs.get("block_rows")
    if block is None or not rows:
        return None
    if block not in rows:
        return (0, 0)  # a block that owns no Gaussians
    a, b = rows[block]
    return int(a), int(b)


def views_meeting(store: Any, rows: list[dict], block_range: tuple[int, int], size: tuple[int, int]) -> list[dict]:
    """The frames whose frustum meets the box of one of rows [a, b) (its mean
    +- 3 sigma: the test read_view applies per Gaussian, so no view that
    would reach one of these rows is dropped; one box around the block would
    not do, a block's sky discs make it kilometres wide). Keeps the first
    frame when none does, so that an unseen block still gets latents of the
    right width."""
    from fpgs_flow.gaussians.spatial import boxes_in_frustum, frustum_planes, gaussian_extent

    from .features import camera_at

    a, b = block_range
    if b <= a or not rows:
        return rows[:1]
    d = store.read(["means", "log_scales"] + (["instance_id"] if "instance_id" in store.fields else []), a, b)
    if "instance_id" in d and (d["instance_id"] >= 0).any():
        return rows  # moving instances are drawn wherever their box puts them
    lo, hi = gaussian_extent(d["means"], d["log_scales"])
    step = 1 << 18  # rows per test: bounded memory for a block of millions

    def sees(r: dict) -> bool:
        planes = frustum_planes(camera_at(r, size))
        return any(boxes_in_frustum(lo[i:i + step], hi[i:i + step], planes).any() for i in range(0, len(lo), step))

    kept = [r for r in rows if sees(r)]
    return kept or rows[:1]


def debug_pictures(out: Any, inp: LiftInputs, opt: LiftOptions, folder: Path) -> dict[str, Any]:
    """RGB, latent PCA and query-similarity pictures of the lifted store
    ``out`` from the first test frame (else the first frame), written into
    ``folder``; what was written, by name."""
    import torch

    from fpgs_flow.gaussians.visible import read_view

    from . import debug
    from .features import camera_at, read_manifest_frames

    feats = inp.features
    all_rows = [f.row for f in read_manifest_frames(inp.manifest, dataset_root=inp.dataset_root)]
    pick = next((r for r in all_rows if r.get("split") == "test"), all_rows[0])
    cam = camera_at(pick, (feats.height, feats.width))
    g = read_view(out, cam).gaussians  # the lifted Gaussians that view can see
    pictures: dict[str, Any] = {}
    if g.n == 0:  # one block's Gaussians, all outside the debug view
        pictures["skipped"] = "the debug view sees none of these Gaussians"
    else:
        lat_t = g.latents
        opac = torch.sigmoid(g.opacity_logits)
        pictures["rgb"] = str(debug.write_png(folder / "rgb.png", debug.render_rgb(g, cam, opt.backend)).name)
        pictures["pca"] = str(debug.write_png(folder / "pca.png", debug.render_pca(g, lat_t, cam, opac, opt.backend)).name)
        qf = opt.query_frame or str(pick["frame_id"])
        if qf in set(feats.frame_ids):
            query = debug.reference_patch_feature(feats.read(feats.index_of(qf)), *opt.query_xy)
            sim = debug.gaussian_similarity(lat_t, inp.model.decode, query)
            heat = debug.render_similarity(g, sim, cam, rgb=debug.render_rgb(g, cam, opt.backend), backend=opt.backend)
            pictures["similarity"] = str(debug.write_png(folder / "similarity.png", heat).name)
            pictures["query"] = {"frame": qf, "xy": list(opt.query_xy)}
    pictures["view"] = str(pick["frame_id"])
    return pictures
