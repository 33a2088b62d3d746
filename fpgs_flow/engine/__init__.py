"""The pipeline engine: configuration, cache, planning and dask execution.

It knows nothing about Gaussians; stages plug in through :mod:`.stage`."""

from .stage import (
    PARTITIONINGS,
    NoParams,
    StageContext,
    StageError,
    StageParams,
    StageType,
    get_stage_type,
    registry,
    stage,
)

__all__ = [
    "PARTITIONINGS",
    "NoParams",
    "StageContext",
    "StageError",
    "StageParams",
    "StageType",
    "get_stage_type",
    "registry",
    "stage",
]
