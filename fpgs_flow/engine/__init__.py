"""The pipeline engine: configuration, cache, planning and dask execution.

It knows no domain: stage types plug in through :mod:`.stage` (found via the
``fpgs_flow.stages`` entry-point group, see :mod:`.discovery`), partition
dimensions and the dataset reader through :mod:`.partitions`."""

from .partitions import dataset_loader, dimension, partition_dims
from .kinds import ArtifactKind, PathKind, artifact_kinds, get_kind, register_kind
from .stage import (
    Input,
    NoParams,
    Output,
    StageContext,
    StageError,
    StageParams,
    StageType,
    get_stage_type,
    registry,
    stage,
)

__all__ = [
    "ArtifactKind",
    "Input",
    "PathKind",
    "artifact_kinds",
    "get_kind",
    "register_kind",
    "dataset_loader",
    "dimension",
    "partition_dims",
    "NoParams",
    "Output",
    "StageContext",
    "StageError",
    "StageParams",
    "StageType",
    "get_stage_type",
    "registry",
    "stage",
]
