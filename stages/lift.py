"""Stage ``lift``: a 16-d semantic latent on every Gaussian (``average``:
training-free render-weighted average; ``distill``: L1 optimisation through
the rasterizer), written to a new store; plus debug pictures."""

from __future__ import annotations

from typing import Literal

from fpgs_flow.engine import Input, StageContext, StageError, StageParams, stage
from fpgs_flow.params import MAX_STEPS, bool_field, float_field, float_item, int_field, seed_field

from ._kinds import context_dataset_root

Fraction = float_item(ge=0.0, le=1.0)


class LiftParams(StageParams):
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
    #: Debug pictures from this frame (default: first test frame, else first frame); None/"" disables with debug=False.
    debug: bool = bool_field(True)
    debug_frame: str | None = None
    #: Reference patch for the similarity heatmap: a frame of the feature store and a position (fractions).
    query_frame: str | None = None
    query_xy: tuple[Fraction, Fraction] = (0.5, 0.5)


@stage("lift", version="1", params=LiftParams,
       inputs={"gaussians": "gaussians", "manifest": "manifest", "features": "features", "autoencoder": "autoencoder",
               "sums": Input("lift_sums", required=False)},
       outputs={"store": "gaussians", "report.json": "json", "debug": "figures"}, partitioning=("none", "block", "sequence"))
def lift(ctx: StageContext) -> None:
    """Encode each training view's features with the scene autoencoder, lift them onto the Gaussians
    (with ``sums``: reduce this block's rows from the view parts of ``lift_views`` instead)."""
    import json
    import time

    import numpy as np
    import torch

    from fpgs_flow.gaussians.store import GaussianStore

    from fpgs_flow.gaussians.tensors import GaussianTensors
    from fpgs_flow.gaussians.streaming import copy_row_range
    from fpgs_flow.gaussians.visible import read_view
    from fpgs_flow.semantics import debug
    from fpgs_flow.semantics.features import camera_at, read_manifest_frames
    from fpgs_flow.semantics.lifting import lift as run_lift
    from fpgs_flow.semantics.lift_store import lift_average_store, lift_from_sums
    from fpgs_flow.semantics.lifting import render_weight
    from fpgs_flow.semantics.views import EncodedViews, read_instance_transforms

    p: LiftParams = ctx.params  # type: ignore[assignment]
    for name in ("gaussians", "features", "autoencoder"):
        if isinstance(ctx.inputs[name], dict):
            raise StageError(f"lift: input {name!r} has several partitions; run lift per partition")
    try:
        src = ctx.load_one("gaussians")
        feats = ctx.load_one("features")
        ae = ctx.load_one("autoencoder")
        model = ae.model()
        ae_encoder = (ae.extra().get("encoder") or {}).get("encoder")
        manifest = ctx.path("manifest")  # the library's readers take the folder
        rows = [f.row for f in read_manifest_frames(manifest, splits=p.splits, dataset_root=context_dataset_root(ctx))]
        transforms = read_instance_transforms(manifest)
    except (FileNotFoundError, ValueError, KeyError) as e:
        raise StageError(str(e)) from None
    if ae_encoder is not None and ae_encoder != feats.encoder.get("encoder"):
        raise StageError(f"lift: autoencoder was trained on {ae_encoder} features but the feature store holds "
                         f"{feats.encoder.get('encoder')}")
    have = set(feats.frame_ids)
    rows = [r for r in rows if str(r["frame_id"]) in have]
    if not rows:
        raise StageError(f"lift: no frames of splits {p.splits} have features in {feats.path}")
    block_range = _block_range(src, ctx.partition)
    sums = _view_sums(ctx, src) if ctx.inputs.get("sums") is not None else None
    if sums is not None and p.method != "average":
        raise StageError(f"lift: input 'sums' holds the views' share of an average lift; method {p.method!r} cannot use it")
    # a spatially indexed scene is lifted view by view from what each view
    # sees (out of core); otherwise the whole scene is held as tensors
    streamed = p.method == "average" and src.row_bounds is not None
    if block_range is not None and not streamed:
        raise StageError("lift: lifting one block of a whole scene needs method 'average' and a spatially indexed "
                         "store (put an index_scene stage before lift)")
    if block_range is not None and sums is None:  # encode only the views that can see this block
        rows = _views_meeting(src, rows, block_range, (feats.height, feats.width))
    cache = ctx.out_dir / "_latent_maps.npy"
    if sums is None:
        ctx.progress(0.0, f"encoding {len(rows)} views")
        views = EncodedViews(feats, rows, model, cache_file=cache, instance_transforms=transforms,
                             progress=lambda f, m: ctx.progress(0.1 * f, m))
    t0 = time.perf_counter()
    kwargs = {"backend": p.backend, "progress": lambda f, m: ctx.progress(0.1 + 0.8 * f, m)}
    if sums is not None:
        res = lift_from_sums(sums, block_range or (0, src.n))
    elif streamed:
        res = lift_average_store(src, views, rows=block_range, **kwargs)
    else:
        g = GaussianTensors.from_store(src)
        if p.method == "distill":
            kwargs.update(iterations=p.iterations, lr=p.lr, lr_final=p.lr_final, init=p.init, seed=p.seed,
                          optimizer=p.optimizer)
        res = run_lift(p.method, g, views, **kwargs)
    lift_s = time.perf_counter() - t0
    latents = res.latents.numpy().astype(np.float32)
    # total render weight per Gaussian (0 = no training view sees it)
    weight_t = res.weight if p.method == "average" else render_weight(g, views, backend=p.backend)
    weight = weight_t.numpy().astype(np.float32)
    overrides = {"latents": latents, "semantic_weight": weight}
    if block_range is not None:
        copy_row_range(src, ctx.output("store"), *block_range, overrides=overrides)
    else:
        src.copy_to(ctx.output("store"), overrides=overrides)
    out = GaussianStore.open(ctx.output("store"), mode="r+")
    out.update_attrs(semantic={"method": p.method, "encoder": feats.encoder, "latent_dim": int(latents.shape[1])})

    dbg = ctx.output("debug")
    dbg.mkdir(parents=True, exist_ok=True)
    pictures = {}
    if p.debug:
        all_rows = [f.row for f in read_manifest_frames(manifest, dataset_root=context_dataset_root(ctx))]
        pick = next((r for r in all_rows if str(r["frame_id"]) == p.debug_frame), None) if p.debug_frame else \
            next((r for r in all_rows if r.get("split") == "test"), all_rows[0])
        if pick is None:
            raise StageError(f"lift: debug_frame {p.debug_frame!r} is not in the manifest")
        cam = camera_at(pick, (feats.height, feats.width))
        g = read_view(out, cam).gaussians  # the lifted Gaussians that view can see
        if g.n == 0:  # one block's Gaussians, all outside the debug view
            pictures["skipped"] = "the debug view sees none of these Gaussians"
        else:
            lat_t = g.latents
            opac = torch.sigmoid(g.opacity_logits)
            pictures["rgb"] = str(debug.write_png(dbg / "rgb.png", debug.render_rgb(g, cam, p.backend)).name)
            pictures["pca"] = str(debug.write_png(dbg / "pca.png", debug.render_pca(g, lat_t, cam, opac, p.backend)).name)
            qf = p.query_frame or str(pick["frame_id"])
            if qf in have:
                query = debug.reference_patch_feature(feats.read(feats.index_of(qf)), *p.query_xy)
                sim = debug.gaussian_similarity(lat_t, model.decode, query)
                heat = debug.render_similarity(g, sim, cam, rgb=debug.render_rgb(g, cam, p.backend), backend=p.backend)
                pictures["similarity"] = str(debug.write_png(dbg / "similarity.png", heat).name)
                pictures["query"] = {"frame": qf, "xy": list(p.query_xy)}
        pictures["view"] = str(pick["frame_id"])
    cache.unlink(missing_ok=True)
    report = {"method": p.method, "encoder": feats.encoder, "gaussians": out.n,
              "views": res.views_used if sums is not None else len(views),
              "views_used": res.views_used, "streamed": streamed, "from_view_sums": sums is not None,
              "rows": list(block_range) if block_range is not None else None,
              "seen_fraction": float((weight_t > 0).double().mean()),
              "iterations": res.iterations, "final_loss": res.final_loss, "debug": pictures}
    ctx.output("report.json").write_text(json.dumps(report, indent=2))
    ctx.record(method=p.method, encoder=feats.encoder.get("encoder"), gaussians=out.n, lift_seconds=round(lift_s, 3),
               streamed=streamed)


def _view_sums(ctx: StageContext, store) -> list:
    """The ``lift_views`` parts (one per view chunk), checked to be of this store."""
    try:
        loaded = ctx.load("sums")
    except (FileNotFoundError, ValueError, KeyError) as e:
        raise StageError(f"input 'sums': {e}") from None
    parts = [loaded[k] for k in sorted(loaded)] if isinstance(loaded, dict) else [loaded]
    for part in parts:
        if part.n_rows != store.n:
            raise StageError(f"input 'sums': sums over a store of {part.n_rows} rows, but {store.path} has {store.n} "
                             f"(give lift_views the same gaussians input as lift)")
    return parts


def _block_range(store, partition) -> tuple[int, int] | None:
    """Rows of this task's block when a block-partitioned lift reads a whole
    block-sorted scene (``block_rows`` of index_scene); None otherwise (a
    per-block store, or no block partition)."""
    rows = store.attrs.get("block_rows")
    if "block" not in partition or not rows:
        return None
    if partition["block"] not in rows:
        return (0, 0)  # a block that owns no Gaussians
    a, b = rows[partition["block"]]
    return int(a), int(b)


def _views_meeting(store, rows: list[dict], block_range: tuple[int, int], size: tuple[int, int]) -> list[dict]:
    """The frames whose frustum meets the box of one of rows [a, b) (its mean
    +- 3 sigma: the test read_view applies per Gaussian, so no view that
    would reach one of these rows is dropped; one box around the block would
    not do, a block's sky discs make it kilometres wide). Keeps the first
    frame when none does, so that an unseen block still gets latents of the
    right width."""
    from fpgs_flow.gaussians.spatial import boxes_in_frustum, frustum_planes, gaussian_extent
    from fpgs_flow.semantics.features import camera_at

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
