"""Stage ``ingest``: read a COLMAP, KITTI-360 or nerfstudio dataset into the
parquet ``manifest`` folder (frames / objects / points + dataset.json).

The dataset root is the ``dataset`` input when given (a ``synth`` output),
else the pipeline dataset's ``root``. Reader options default to the dataset
manifest's fields (reader, sequences, frames, cameras, test_every). With the
``sequence`` partitioning each task ingests one KITTI-360 sequence.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal, Mapping

from fpgs_flow.engine import Input, StageContext, StageError, StageParams, stage
from fpgs_flow.params import int_field


class IngestParams(StageParams):
    reader: Literal["colmap", "kitti360", "nerfstudio"] | None = None
    sequences: list[str] | None = None
    frames: str | None = None
    cameras: list[str] | None = None
    #: every n-th frame is a test frame (0: none); None: the dataset manifest's
    test_every: int | None = int_field(None, ge=0, le=1_000_000)
    #: opencv: distorted COLMAP / nerfstudio cameras are undistorted to pinhole
    #: (the pipeline's renderers are pinhole) into the artifact's undistorted/;
    #: carry: keep the coefficients, for a distortion-aware renderer of your own
    undistort: Literal["opencv", "carry"] = "opencv"


def _resolve(params: IngestParams, dataset: Mapping[str, Any] | None, partition: Mapping[str, str], root: Path | None) -> dict[str, Any]:
    ds = dict(dataset or {})
    if root is None:
        if not ds.get("root"):
            raise StageError("ingest needs a 'dataset' input or a pipeline dataset with a root")
        root = Path(ds["root"])
    from fpgs_flow.data.ingest import detect_reader

    reader = params.reader or ds.get("reader")
    if reader is None:
        try:
            reader = detect_reader(root)
        except ValueError as e:
            raise StageError(str(e)) from None
    seqs = [partition["sequence"]] if "sequence" in partition else (params.sequences or ds.get("sequences") or [])
    return {
        "root": root,
        "reader": reader,
        "sequences": list(seqs),
        "frames": params.frames if params.frames is not None else ds.get("frames"),
        "cameras": params.cameras or ds.get("cameras"),
        "test_every": params.test_every if params.test_every is not None else int(ds.get("test_every", 8)),
    }


def _external_inputs(params: IngestParams, dataset: Mapping[str, Any] | None, partition: Mapping[str, str]) -> list[Path]:
    if not dataset or not dataset.get("root"):
        return []
    from fpgs_flow.data.ingest import dataset_files

    try:
        opts = _resolve(params, dataset, partition, None)
    except StageError:
        return []
    seqs = opts["sequences"] if opts["reader"] == "kitti360" else [None]
    return [f for s in (seqs or [None]) for f in dataset_files(opts["reader"], opts["root"], sequence=s)]


@stage(
    "ingest",
    version="1",
    params=IngestParams,
    inputs={"dataset": Input("dataset", required=False)},
    outputs={"manifest": "manifest"},
    partitioning=("none", "sequence"),
    external_inputs=_external_inputs,
)
def ingest(ctx: StageContext) -> None:
    """Write frames.parquet (+ objects/points) for the dataset."""
    from fpgs_flow.data.ingest import ingest as run_ingest
    from fpgs_flow.data.ingest import ingest_sequences

    p: IngestParams = ctx.params  # type: ignore[assignment]
    given = ctx.path("dataset")  # a synth artifact's dataset folder
    if isinstance(given, dict):
        raise StageError("ingest takes a single dataset input, not a partitioned one")
    opts = _resolve(p, ctx.dataset, ctx.partition, Path(given) if given is not None else None)
    out = ctx.output("manifest")
    try:
        if opts["reader"] == "kitti360":
            if not opts["sequences"]:
                raise StageError(f"{opts['root']}: kitti360 ingest needs a sequence (dataset 'sequences' or param 'sequences')")
            m = ingest_sequences(
                opts["root"], opts["sequences"], out, frames=opts["frames"], cameras=tuple(opts["cameras"] or ("00", "01")), test_every=opts["test_every"], progress=ctx.progress
            )
        elif opts["reader"] == "colmap":
            m = run_ingest("colmap", opts["root"], out, test_every=opts["test_every"], undistort=p.undistort, cache_dir=out / "undistorted", progress=ctx.progress)
        else:
            m = run_ingest("nerfstudio", opts["root"], out, test_every=opts["test_every"], undistort=p.undistort, cache_dir=out / "undistorted", progress=ctx.progress)
    except (ValueError, FileNotFoundError, OSError) as e:
        raise StageError(str(e).splitlines()[0]) from None
    ctx.record(
        reader=opts["reader"],
        frames=m.n_frames,
        sequences=m.sequences,
        objects=m.objects.num_rows if m.objects is not None else 0,
        points=m.points.num_rows if m.points is not None else 0,
        skipped=m.info.get("skipped", {}),
    )
