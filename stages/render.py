"""Stage ``render``: render the evaluation views of a Gaussian store (the
original scene, or one stylised scene per style partition)."""

from __future__ import annotations

from typing import Literal

from pydantic import field_validator

from fpgs_flow.engine import StageContext, StageError, StageParams, stage
from fpgs_flow.params import RGB, bool_field, float_field, int_field
from fpgs_flow.recorded_paths import relative_path

from ._kinds import write_json


class RenderParams(StageParams):
    split: Literal["test", "train", "all", "none"] = "test"
    max_views: int | None = int_field(None, ge=1)
    #: render resolution relative to the frames' (0.5 = half width and height)
    scale: float = float_field(1.0, gt=0, le=4)
    #: runs of consecutive frames for the warp error (0: none)
    trajectory_runs: int = int_field(1, ge=0, le=10_000)
    #: rendered views per run; (i, i+5) needs 6
    trajectory_length: int = int_field(6, ge=2, le=10_000)
    #: rendered poses per captured frame interval (>1 interpolates)
    trajectory_substeps: int = int_field(1, ge=1, le=1000)
    #: SH degree cap; the paper evaluates consistency with degree 0
    sh_degree: int | None = int_field(None, ge=0, le=3)
    background: RGB = (0.0, 0.0, 0.0)
    #: auto, cpu, numba, torch, dense, gsplat or a plugin's registered backend
    backend: str = "auto"
    render_latents: bool = bool_field(True)

    @field_validator("backend")
    @classmethod
    def _backend(cls, v: str) -> str:
        if v in ("auto", "cpu", "numba", "torch", "dense", "gsplat"):
            return v  # the built-ins: loading a pipeline imports no torch
        from fpgs_flow.gaussians.render.backends import check_backend_name

        return check_backend_name(v)


@stage(
    "render",
    version="3",  # 3: a dataset root outside the workspace recorded against the project folder
    params=RenderParams,
    inputs={"store": "gaussians", "manifest": "manifest"},
    outputs={"views": "views", "views.parquet": "file"},
    partitioning=("none", "style", "chunk", "chunk_style"),
)
def render_views(ctx: StageContext[RenderParams]) -> None:
    """Render the test views and trajectory runs to PNG + depth/alpha .npy
    (partitioned by ``chunk``: one part of them; ``collect_views`` joins the parts)."""
    from fpgs_flow.evaluation.views import (instance_transforms_by_frame, render_view_set, select_views, views_of_chunk,
                                            write_index)
    from fpgs_flow.gaussians.tensors import GaussianTensors

    p = ctx.params
    manifest = ctx.load_one("manifest")
    store = ctx.load_one("store")
    views = select_views(manifest.frame_rows(), split=p.split, max_views=p.max_views, scale=p.scale,
                         trajectory_runs=p.trajectory_runs, trajectory_length=p.trajectory_length,
                         trajectory_substeps=p.trajectory_substeps)
    if not views:
        raise StageError(f"{manifest.path}: no views to render (split {p.split!r} is empty and no trajectory fits)")
    if "chunk" in ctx.partition:  # a chunk beyond the views renders none
        views = views_of_chunk(views, ctx.partition["chunk"])
    # a spatially indexed store is read view by view (what each view sees);
    # otherwise the whole scene is held as tensors
    gaussians = store if store.row_bounds is not None else GaussianTensors.from_store(store)
    out = ctx.output("views")
    rows = render_view_set(gaussians, views, out, sh_degree=p.sh_degree, background=p.background, backend=p.backend,
                           render_latents=p.render_latents, instance_transforms=instance_transforms_by_frame(manifest.objects),
                           progress=ctx.progress)
    secs = [r["render_seconds"] for r in rows] or [0.0]
    # timings go to the run's record (_meta.json), never into the artifact: two builds of one key match byte for byte
    rows = [{**r, "render_seconds": None} for r in rows]
    write_index(rows, ctx.output("views.parquet"))
    # recorded as ctx.paths says (ViewSet.dataset_root resolves them): the bytes do not depend on the workspace's place
    info = {"dataset_root": ctx.paths.record(manifest.root, out), "reader": manifest.info.get("reader"),
            "store": relative_path(store.path, out),
            "n_gaussians": store.n, "sh_degree": store.sh_degree, "stylized": store.attrs.get("stylized"),
            "partition": dict(ctx.partition), "params": p.model_dump(mode="json")}
    write_json(out / "_info.json", info)
    if store.row_bounds is not None and rows:
        ctx.record(bytes_read_per_view=int(sum(r["bytes_read"] for r in rows) / len(rows)),
                   bytes_drawn_per_view=int(sum(r["bytes_drawn"] for r in rows) / len(rows)))
    ctx.record(views=len(rows), test_views=sum(r["kind"] == "test" for r in rows),
               trajectory_views=sum(r["kind"] == "trajectory" for r in rows),
               seconds_per_view=round(sum(secs) / len(secs), 4), n_gaussians=store.n)
