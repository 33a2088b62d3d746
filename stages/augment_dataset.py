"""Stages ``augment_frames`` and ``augment_dataset`` (its collector): a 4D
scene (original or stylised) written out as an augmented KITTI-360 dataset.

- ``augment_frames``: every posed frame of the chosen cameras rendered at
  the source resolution with the frame's boxes, named as KITTI-360 names
  them (``image_0X/data_rect/<frame:010d>.png``). Partitioned with
  ``chunk`` (the pipeline's ``view_chunks: N``), each task renders every
  N-th frame of its sequence, so the chunks run in parallel. Inputs:
  ``store`` (``stylize`` or ``reconstruct_4d``), ``boxes`` (the
  ``reconstruct_4d`` artifact), ``manifest``.
- ``augment_dataset``: the chunks of every sequence (of one style)
  assembled into a KITTI-360 tree, ``dataset/``: the renders at
  ``data_2d_raw/<seq>/image_0X/data_rect/`` (hard links into the chunks),
  calibration, poses, timestamps, 2D labels, 3D boxes and LiDAR maps the
  source's, hard-linked (copied across file systems), and
  ``augmentation.json`` listing the source images that were not rendered
  (no pose, or outside the ingested frames) with the reason. Inputs:
  ``frames`` (augment_frames), ``manifest`` (the ingest). Partitioned per
  ``style`` (one tree holding every sequence), or per (sequence, style).
  The tree reads back through the kitti360 reader as the source does.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal, Mapping

from pydantic import (
    Field,
    SerializationInfo,
    SerializerFunctionWrapHandler,
    field_validator,
    model_serializer,
)

from fpgs_flow.engine import StageContext, StageParams, stage
from fpgs_flow.gaussians.far import FarOptions
from fpgs_flow.params import RGB, int_field, shared


class AugmentFramesParams(StageParams):
    #: the KITTI-360 perspective cameras to render
    cameras: list[str] = Field(default_factory=lambda: ["00", "01"])
    sh_degree: int | None = int_field(None, ge=0, le=3)
    background: RGB = (0.0, 0.0, 0.0)
    #: far plane of every image in metres (null: none)
    far: float | None = shared(FarOptions, "far")

    @model_serializer(mode="wrap")
    def _dump(self, handler: SerializerFunctionWrapHandler, info: SerializationInfo) -> dict[str, Any]:
        # left out of the dump (so of the key) while unset: existing artifacts keep their keys
        d = handler(self)
        if self.far is None:
            d.pop("far", None)
        return d

    @field_validator("cameras")
    @classmethod
    def _cameras(cls, v: list[str]) -> list[str]:
        from fpgs_flow.data.kitti360_tree import check_cameras

        return list(check_cameras(v))


@stage("augment_frames", version="1", params=AugmentFramesParams,
       inputs={"store": "gaussians", "boxes": "boxes", "manifest": "manifest"},
       outputs={"frames": "frames"},
       partitioning=("sequence_style_chunk", "sequence_style", "sequence_chunk", "sequence", "chunk", "none"))
def augment_frames(ctx: StageContext[AugmentFramesParams]) -> None:
    """Render one chunk of a sequence's posed frames, the chosen cameras, with each frame's boxes."""
    from fpgs_flow.dynamic.augment import posed_frames, render_augmented_frames
    from fpgs_flow.evaluation.views import chunk_part
    from fpgs_flow.gaussians.tensors import GaussianTensors

    p = ctx.params
    store = ctx.load_one("store")
    tracks = ctx.load_one("boxes")
    m = ctx.load_one("manifest")
    seq = ctx.partition.get("sequence") or tracks.sequence or (m.sequences[0] if len(m.sequences) == 1 else None)
    rows = posed_frames(m.frame_rows(), seq, p.cameras, where=str(m.path))
    part = chunk_part(ctx.partition["chunk"]) if "chunk" in ctx.partition else (0, 1)
    # a spatially indexed store (index_scene) is read frame by frame, what each camera sees;
    # otherwise the whole scene is held as tensors
    gaussians = store if store.row_bounds is not None else GaussianTensors.from_store(store)
    done = render_augmented_frames(gaussians, tracks, rows, ctx.output("frames"),
                                   sequence=str(seq or rows[0]["sequence"]), part=part, progress=ctx.progress,
                                   sh_degree=p.sh_degree, background=p.background, far=p.far)
    ctx.record(images=len(done), cameras=p.cameras, part=list(part), n_gaussians=store.n,
               **({"far": p.far} if p.far is not None else {}))


class AugmentDatasetParams(StageParams):
    #: hard: source files hard-linked where the file system allows (else
    #: copied); copy: always copied (a tree that shares no inode with the source)
    link: Literal["hard", "copy"] = "hard"


def _linked_source_files(params: AugmentDatasetParams, dataset: Mapping[str, Any] | None,
                         partition: Mapping[str, str]) -> list[Path]:
    """The dataset's files the tree links (calibration, poses, labels, boxes,
    LiDAR maps): their content is the tree's, so they are in its key."""
    from fpgs_flow.data.kitti360_files import CAMERAS
    from fpgs_flow.data.kitti360_tree import companion_files

    root = (dataset or {}).get("root")
    if not root:  # a dataset made by a stage: its artifact's key covers it
        return []
    sequences = [partition["sequence"]] if partition.get("sequence") else list((dataset or {}).get("sequences") or [])
    return [Path(root) / f for s in sequences for f in companion_files(root, s, CAMERAS)]


@stage("augment_dataset", version="1", params=AugmentDatasetParams,
       inputs={"frames": "frames", "manifest": "manifest"}, outputs={"dataset": "dataset"},
       external_inputs=_linked_source_files,
       partitioning=("style", "none", "sequence_style", "sequence"))
def augment_dataset(ctx: StageContext[AugmentDatasetParams]) -> None:
    """Assemble the rendered chunks into one KITTI-360 tree with the source's other files."""
    from fpgs_flow.dynamic.augment import assemble_augmented_dataset, sources_of

    given = ctx.path("frames")
    parts = list(given.values()) if isinstance(given, dict) else [given]
    manifests = list(ctx.load_by("manifest", "sequence").values())
    summary = assemble_augmented_dataset(ctx.output("dataset"), sources_of(manifests), parts,
                                         style=ctx.partition.get("style"), link=ctx.params.link, progress=ctx.progress)
    ctx.record(files=summary["files"], **{f"{k}_{s}": v for s, d in summary["sequences"].items()
                                          for k, v in (("images", d["images"]), ("not_rendered", len(d["not_rendered"])))})
