"""Stage ``reconstruct``: 3DGS training per scene, sequence or block.

Inputs: ``manifest`` (ingest output), optionally ``blocks`` (the
large-scale partitioner's output, read by
:func:`fpgs_flow.blocks.manifest.read_block_cameras`) and
optionally ``prior``: a Gaussian store of the whole scene to fine-tune
instead of starting from points (CityGaussian's coarse global prior; a block
takes the prior's Gaussians in its expanded region plus those beyond every
block, such as the sky). Outputs: the Gaussian ``store`` (zarr) and
``metrics.json`` (held-out PSNR, time, counts).
Checkpoints are written into the output store while training, so a task
that is re-run in the same output folder resumes from its last checkpoint.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Literal

from fpgs_flow.engine import Input, StageContext, StageError, StageParams, stage
from fpgs_flow.params import bool_field, float_field, int_field
from fpgs_flow.recon.config import TrainSchedule

from ._kinds import context_dataset_root


class TrainingParams(StageParams, TrainSchedule):
    """The 3DGS training schedule, shared by the static and 4D reconstructions:
    the knobs of :class:`~fpgs_flow.recon.config.TrainSchedule` (one
    definition, flat in the pipeline; ``train_config()`` hands them to the
    trainer) and how the training starts."""

    #: Image scale for training and evaluation (0.5 = half resolution).
    resolution_scale: float = float_field(1.0, gt=0, le=4)
    #: Cap on initial points (random subset); random init uses this many.
    max_init_points: int = int_field(200_000, ge=1, le=100_000_000)


class ReconstructParams(TrainingParams):
    #: A block starts from the initial points in its expanded region only;
    #: False starts it from all points (it can then model what its cameras
    #: see beyond the block; the merge keeps only its core anyway).
    crop_points_to_block: bool = bool_field(True)
    #: A block's loss skips the pixels whose nearest initial point lies
    #: outside its expanded region (foreign content it would otherwise fit
    #: with floaters); see fpgs_flow.blocks.ownership.
    mask_foreign_pixels: bool = bool_field(True)
    init: Literal["points", "random"] = "points"
    #: Extra Gaussians on a far sphere around the scene for sky/background.
    sky_points: int = int_field(0, ge=0, le=10_000_000)


@stage("reconstruct", version="2", params=ReconstructParams,
       inputs={"manifest": "manifest", "blocks": Input("blocks", required=False),
               "prior": Input("gaussians", required=False)},
       outputs={"store": "gaussians", "metrics.json": "json"},
       partitioning=("none", "sequence", "block"))
def reconstruct(ctx: StageContext[ReconstructParams]) -> None:
    """Train 3D Gaussians on the manifest's train views; report held-out PSNR."""
    from fpgs_flow.recon.trainer import evaluate, train
    from fpgs_flow.recon.views import scene_extent

    p = ctx.params
    manifest = start_training(ctx, "reconstruct")
    frame_ids, bounds, all_bounds = _block(ctx)
    prior = ctx.path("prior")
    if isinstance(prior, dict):
        raise StageError("reconstruct: 'prior' input must be one Gaussian store (an unpartitioned stage's store)")
    train_views, test_views = _views(ctx, manifest, frame_ids)
    center, extent = scene_extent([v.camera for v in train_views])
    init, cfg, foreign_share = _start(ctx, manifest, prior, bounds, all_bounds, train_views, center, extent)

    def progress(frac: float, msg: str) -> None:
        ctx.progress(0.02 + 0.93 * frac, msg)

    with one_torch_thread():
        result = train(train_views, init, cfg, extent, checkpoint_path=ctx.output("store"), progress=progress)
    ctx.progress(0.96, "evaluating held-out views")
    ev = evaluate(result.gaussians, test_views, p.background) if test_views else {"psnr": None, "psnr_per_view": []}
    _done(ctx, ev, result, len(train_views), len(test_views), extent, foreign_share, init.n,
          cfg.schedule_offset if prior is not None else None)


def start_training(ctx: StageContext, name: str) -> Path:
    """The opening of a training stage: torch seeded with ``seed``, the raster
    kernels on this task's thread allowance; returns the ``manifest`` folder
    (the library's readers take the folder)."""
    import torch

    torch.manual_seed(ctx.params.seed)
    use_task_threads(ctx.num_threads)
    manifest = ctx.path("manifest")
    if isinstance(manifest, dict):
        raise StageError(f"{name}: 'manifest' input must be one manifest folder")
    return manifest


def use_task_threads(n: int) -> None:
    """The raster kernels use this task's thread allowance (when numba is there)."""
    try:
        from fpgs_flow.gaussians.render.tiles_numba import set_threads

        set_threads(n)
    except ImportError:
        pass


@contextmanager
def one_torch_thread() -> Iterator[None]:
    """torch on one thread while training: the raster kernels carry the
    parallel work, torch's own ops there are small per-Gaussian ones, and a
    multi-threaded torch pool beside the kernel threads was 3-8x slower on 2
    shared cores (benchmarks/bench_render.py)."""
    import torch

    torch_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(torch_threads)


def _block(ctx: StageContext[ReconstructParams]) -> tuple[list | None, list | None, list]:
    """(frame ids, box, every block's box) of this task's block; (None, None, []) without one."""
    if "block" not in ctx.partition:
        return None, None, []
    blocks = ctx.path("blocks")
    if blocks is None or isinstance(blocks, dict):
        raise StageError("reconstruct: a block partition needs the 'blocks' input (one folder)")
    table = ctx.load("blocks").cameras()  # every block's box: a prior's far Gaussians are those in none
    block = table.block(ctx.partition["block"])
    return block.frame_ids, block.bounds, table.all_bounds()


def _views(ctx: StageContext[ReconstructParams], manifest, frame_ids) -> tuple[list, list]:
    """The train and held-out views of this task's partition."""
    from fpgs_flow.errors import UserInputError
    from fpgs_flow.recon.views import load_views

    p, sequence = ctx.params, ctx.partition.get("sequence")
    try:
        ctx.progress(0.0, "loading views")
        root = context_dataset_root(ctx)  # the fallback of the manifest's recorded root
        train_views = load_views(manifest, "train", sequence, frame_ids, p.resolution_scale, dataset_root=root)
        test_views = load_views(manifest, "test", sequence, None if frame_ids is None else frame_ids,
                                p.resolution_scale, dataset_root=root)
    except (FileNotFoundError, UserInputError) as exc:
        raise StageError(f"reconstruct: {exc}") from exc
    if not train_views:
        raise StageError(f"reconstruct: no train views in {manifest} for partition {dict(ctx.partition) or 'all'}")
    return train_views, test_views


def _start(ctx: StageContext[ReconstructParams], manifest, prior, bounds, all_bounds, train_views, center, extent):
    """(initial Gaussians, trainer config, share of foreign pixels masked):
    the prior's Gaussians to fine-tune, else the manifest's points (cropped
    to the block) or random ones, plus sky points."""
    import numpy as np

    from fpgs_flow.errors import UserInputError
    from fpgs_flow.recon.init import add_sky_points, gaussians_from_points, random_points
    from fpgs_flow.recon.prior import in_box, load_prior
    from fpgs_flow.recon.views import load_points, mask_foreign_pixels

    p = ctx.params
    pts = load_points(manifest, ctx.partition.get("sequence")) if p.init == "points" or prior is not None else None
    foreign_share = None
    if pts is not None and bounds is not None:
        in_block = in_box(pts[0], bounds)
        if p.mask_foreign_pixels:
            ctx.progress(0.01, "masking the pixels of other blocks")
            foreign_share = round(mask_foreign_pixels(train_views, pts[0], in_block), 4)
        if p.crop_points_to_block:
            pts = (pts[0][in_block], pts[1][in_block]) if in_block.any() else None
    cfg = p.train_config()
    if prior is not None:
        try:
            loaded = load_prior(prior, bounds, all_bounds)
        except UserInputError as exc:
            raise StageError(f"reconstruct: {exc}") from exc
        cfg = cfg.model_copy(update={"schedule_offset": loaded.trained_iterations,
                                     "initial_sh_degree": loaded.sh_degree})
        ctx.log.info(f"reconstruct: fine-tuning {loaded.gaussians.n} Gaussians of the prior "
                     f"(trained {loaded.trained_iterations} iterations)")
        if p.sky_points > 0 or p.init != "points":
            ctx.log.warning("reconstruct: sky_points and init do not apply when fine-tuning a prior; ignored")
        return loaded.gaussians, cfg, foreign_share
    if pts is None:
        if p.init == "points":
            ctx.log.warning("reconstruct: no initial points; using random points in the camera bounds")
        lo = np.asarray(bounds[:3]) if bounds else center - extent
        hi = np.asarray(bounds[3:]) if bounds else center + extent
        pts = random_points(p.max_init_points, lo, hi, seed=p.seed)
    xyz, rgb = pts
    if p.sky_points > 0:
        xyz, rgb = add_sky_points(xyz, rgb, train_views, center, extent, p.sky_points, p.seed)
    init = gaussians_from_points(xyz, rgb, sh_degree=p.sh_degree, max_points=p.max_init_points + p.sky_points,
                                 seed=p.seed)
    return init, cfg, foreign_share


def _done(ctx: StageContext[ReconstructParams], ev: dict, result, n_train: int, n_test: int, extent: float,
          foreign_share: float | None, initial: int, prior_iterations: int | None) -> None:
    """metrics.json, the record and the last progress line."""
    ctx.save("metrics.json", {
        "psnr_test": ev["psnr"], "psnr_test_per_view": ev["psnr_per_view"],
        "n_train_views": n_train, "n_test_views": n_test,
        "iterations": result.iterations,
        "resumed_from": result.resumed_from, "n_gaussians": result.n_gaussians,
        "partition": dict(ctx.partition), "extent": extent,
        "foreign_pixel_share": foreign_share,
        "initial_gaussians": initial,
        "prior_iterations": prior_iterations,
    })
    ctx.record(psnr_test=ev["psnr"], n_gaussians=result.n_gaussians, iterations=result.iterations,
               train_seconds=round(result.seconds, 2))
    held_out = f"{ev['psnr']:.2f} dB" if isinstance(ev.get("psnr"), (int, float)) else "not measured"
    ctx.progress(1.0, f"done: {result.n_gaussians} Gaussians, held-out PSNR {held_out}")
