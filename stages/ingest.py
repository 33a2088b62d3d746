"""Stage ``ingest``: read a dataset with a registered reader
(:mod:`fpgs_flow.data.readers`: COLMAP, KITTI-360, nerfstudio, plugins) into
the parquet ``manifest`` folder (frames / objects / points + dataset.json).

The dataset root is the ``dataset`` input when given (a ``synth`` output),
else the pipeline dataset's ``root``. The reader is the param's, else the
dataset manifest's, else detected from the root. Its options are the fields
of its options model that the params or the dataset manifest set (frames,
cameras, test_every, undistort), then the ``options`` param; a reader with a
``cache_dir`` option writes its undistorted images into the artifact. With
the ``sequence`` partitioning each task ingests one sequence of a
per-sequence reader (KITTI-360).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal, Mapping

from pydantic import SerializationInfo, SerializerFunctionWrapHandler, field_validator, model_serializer

from fpgs_flow.engine import Input, StageContext, StageError, StageParams, stage
from fpgs_flow.params import int_field

#: params the stage hands to a reader whose options model has a field of that name
SHARED_OPTIONS = ("frames", "cameras", "test_every", "undistort")


class IngestParams(StageParams):
    #: a registered reader (colmap, kitti360, nerfstudio or a plugin's); None:
    #: the dataset manifest's, else detected from the dataset root
    reader: str | None = None
    sequences: list[str] | None = None
    frames: str | None = None
    cameras: list[str] | None = None
    #: every n-th frame is a test frame (0: none); None: the dataset manifest's
    test_every: int | None = int_field(None, ge=0, le=1_000_000)
    #: opencv: distorted COLMAP / nerfstudio cameras are undistorted to pinhole
    #: (the pipeline's renderers are pinhole) into the artifact's undistorted/;
    #: carry: keep the coefficients, for a distortion-aware renderer of your own
    undistort: Literal["opencv", "carry"] = "opencv"
    #: further options of the reader, by field name (its options model checks them)
    options: dict[str, Any] | None = None

    @field_validator("reader")
    @classmethod
    def _known(cls, v: str | None) -> str | None:
        from fpgs_flow.data.readers import check_reader_name

        return v if v is None else check_reader_name(v)

    @model_serializer(mode="wrap")
    def _dump(self, handler: SerializerFunctionWrapHandler, info: SerializationInfo) -> dict[str, Any]:
        # Left out of the dump (so of the key) while unset: the artifacts of
        # pipelines that give no reader options keep their keys.
        d = handler(self)
        if self.options is None:
            d.pop("options", None)
        return d


def _resolve(params: IngestParams, dataset: Mapping[str, Any] | None, partition: Mapping[str, str], root: Path | None) -> dict[str, Any]:
    ds = dict(dataset or {})
    if root is None:
        if not ds.get("root"):
            raise StageError("ingest needs a 'dataset' input or a pipeline dataset with a root")
        root = Path(ds["root"])
    from fpgs_flow.data.readers import detect_reader, get_reader

    reader = get_reader(params.reader or ds.get("reader") or detect_reader(root))
    seqs = [partition["sequence"]] if "sequence" in partition else (params.sequences or ds.get("sequences") or [])
    shared = {
        "frames": params.frames if params.frames is not None else ds.get("frames"),
        "cameras": params.cameras or ds.get("cameras"),
        "test_every": params.test_every if params.test_every is not None else int(ds.get("test_every", 8)),
        "undistort": params.undistort,
    }
    fields = reader.options.model_fields
    # a knob set in the params that this reader has no use for is a mistake
    # (the dataset manifest's fields serve every reader: those are dropped)
    unused = sorted(k for k in SHARED_OPTIONS
                    if k not in fields and getattr(params, k) != IngestParams.model_fields[k].get_default())
    if unused:
        raise StageError(f"ingest: reader {reader.name} takes no {', '.join(unused)} (its options: {', '.join(fields)})")
    options = {k: v for k, v in shared.items() if k in fields and v is not None}
    options.update(params.options or {})
    return {"root": root, "reader": reader, "sequences": list(seqs) if reader.per_sequence else None, "options": options}


def _external_inputs(params: IngestParams, dataset: Mapping[str, Any] | None, partition: Mapping[str, str]) -> list[Path]:
    if not dataset or not dataset.get("root"):
        return []
    from fpgs_flow.data.readers import reader_options

    try:
        opts = _resolve(params, dataset, partition, None)
        reader, root = opts["reader"], opts["root"]
        if not root.is_dir():
            return []
        if not opts["sequences"]:
            return reader.files(root, reader_options(reader, opts["options"]))
        return [f for s in opts["sequences"] for f in reader.files(root, reader_options(reader, {**opts["options"], "sequence": s}))]
    except (StageError, ValueError):
        return []  # the run reports it


@stage(
    "ingest",
    version="2",  # 2: dataset.json records a dataset outside the workspace against the project folder
    params=IngestParams,
    inputs={"dataset": Input("dataset", required=False)},
    outputs={"manifest": "manifest"},
    partitioning=("none", "sequence"),
    external_inputs=_external_inputs,
)
def ingest(ctx: StageContext[IngestParams]) -> None:
    """Write frames.parquet (+ objects/points) for the dataset."""
    from fpgs_flow.data.ingest import ingest as run_ingest
    from fpgs_flow.data.readers import CACHE_OPTION

    p = ctx.params
    given = ctx.path("dataset")  # a synth artifact's dataset folder
    if isinstance(given, dict):
        raise StageError("ingest takes a single dataset input, not a partitioned one")
    out = ctx.output("manifest")
    opts = _resolve(p, ctx.dataset, ctx.partition, Path(given) if given is not None else None)
    reader = opts["reader"]
    if reader.per_sequence and not opts["sequences"]:
        raise StageError(f"{opts['root']}: {reader.name} ingest needs a sequence (dataset 'sequences' or param 'sequences')")
    options = dict(opts["options"])
    if CACHE_OPTION in reader.options.model_fields:
        options.setdefault(CACHE_OPTION, out / "undistorted")  # derived images belong to the artifact
    # an artifact holds no stat memo (machine facts): see fpgs_flow.data.ingest
    m = run_ingest(reader.name, opts["root"], out, sequences=opts["sequences"], progress=ctx.progress, memo=False,
                   paths=ctx.paths, **options)
    ctx.record(
        reader=reader.name,
        frames=m.n_frames,
        sequences=m.sequences,
        objects=m.objects.num_rows if m.objects is not None else 0,
        points=m.points.num_rows if m.points is not None else 0,
        skipped=m.info.get("skipped", {}),
    )
