"""Partition dimensions, declared by stages and plugins, not by the engine.

A partitioning is spelled as the dimensions it combines, joined by ``_``:
``none`` (one task), ``block``, ``sequence_style`` (their product)... A
dimension's values come from one of two places:

- **plan time**: a provider registered with :func:`dimension` reads them from
  the resolved pipeline (a top-level key of pipeline.yaml it declares, the
  dataset manifest) and returns ``{value: files}``; the files are handed to
  the stage as ``ctx.partition_files[dimension]`` and fingerprinted into the
  task's key;
- **run time**: an upstream stage that declares ``publishes=(dimension,)``
  calls ``ctx.publish_partitions(dimension, values)``.

The dataset manifest a pipeline names is read by the loader registered with
:func:`dataset_loader` (the data side registers one); without one it is a
plain YAML mapping.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .yamlsource import PipelineError, load_yaml_with_lines, located_error

NONE = "none"
_DIM_NAME = re.compile(r"^[a-z][a-z0-9]*$")


def partition_dims(partitioning: str) -> tuple[str, ...]:
    """The dimensions a partitioning combines: ``"sequence_style"`` ->
    ``("sequence", "style")``, ``"none"`` -> ``()``."""
    return () if partitioning == NONE else tuple(partitioning.split("_"))


def partition_spelling(value: str | list[str] | tuple[str, ...]) -> str:
    """The canonical name of a partitioning given as a name or a list of
    dimensions (``[sequence, style]`` -> ``"sequence_style"``, ``[]`` -> ``"none"``)."""
    if isinstance(value, str):
        return value
    return "_".join(value) if value else NONE


def partitioning_problem(partitioning: str) -> str | None:
    """Why ``partitioning`` is not a valid spelling, or None."""
    if partitioning == NONE:
        return None
    dims = partitioning.split("_")
    bad = [d for d in dims if not _DIM_NAME.match(d) or d == NONE]
    if bad:
        return f"{partitioning!r} is not 'none' or dimension names (lowercase letters and digits) joined by '_'"
    if len(set(dims)) != len(dims):
        return f"{partitioning!r} names a dimension twice"
    return None


# ---------------------------------------------------------------------------
# plan-time dimensions


@dataclass(frozen=True)
class DimensionSource:
    """What a plan-time dimension provider may read."""

    #: the validated value of the provider's pipeline key (None when absent)
    value: Any
    #: a command-line replacement for it (e.g. ``--styles``), or None
    override: Any
    path: Path  # the pipeline file
    lines: Mapping[tuple, int]  # YAML path -> line of the pipeline file
    dataset: Mapping[str, Any] | None
    dataset_path: Path | None

    @property
    def base(self) -> Path:
        """The pipeline's folder: relative paths in it are relative to this."""
        return self.path.resolve().parent

    def error(self, loc: tuple, message: str) -> PipelineError:
        """A one-line error at ``loc`` of the pipeline file."""
        return located_error(self.path, self.lines, loc, message)


#: a provider: the values of its dimension -> the files each value stands for
Provider = Callable[[DimensionSource], Mapping[str, list[Path]]]


@dataclass(frozen=True)
class PlanDimension:
    name: str
    provider: Provider
    #: top-level pipeline.yaml key the provider reads, and its type (pydantic)
    key: str | None = None
    schema: Any = None
    #: completes "partitioned per <name> but ..." when there are no values
    missing: str = "it has no values"
    #: the dataset manifest key that lists the values (``sequences``): a task
    #: partitioned by the dimension is keyed by its own entry of that list only
    dataset_key: str | None = None


_DIMENSIONS: dict[str, PlanDimension] = {}


def dimension(name: str, *, key: str | None = None, schema: Any = None,
              missing: str | None = None, dataset_key: str | None = None) -> Callable[[Provider], Provider]:
    """Register the provider of plan-time dimension ``name``. ``key`` (with
    its pydantic ``schema``) becomes an optional top-level key of
    pipeline.yaml whose value the provider gets as ``source.value``.
    ``dataset_key``: the dataset manifest's list of the values, if that is
    where they come from (see :func:`dataset_for_partition`)."""
    if not _DIM_NAME.match(name):
        raise ValueError(f"dimension {name!r}: use lowercase letters and digits")

    def register(func: Provider) -> Provider:
        old = _DIMENSIONS.get(name)
        if old is not None and (old.provider.__module__, old.provider.__qualname__) != (func.__module__, func.__qualname__):
            raise ValueError(f"dimension {name!r} is registered twice ({old.provider.__module__} and {func.__module__})")
        if key is not None and any(d.key == key and d.name != name for d in _DIMENSIONS.values()):
            raise ValueError(f"dimension {name!r}: pipeline key {key!r} is already read by another dimension")
        _DIMENSIONS[name] = PlanDimension(name, func, key, schema, missing or "it has no values", dataset_key)
        return func

    return register


def plan_dimensions() -> Mapping[str, PlanDimension]:
    """The registered plan-time dimensions, by name."""
    return _DIMENSIONS


# ---------------------------------------------------------------------------
# the dataset manifest

#: path -> the manifest's facts
DatasetReader = Callable[[Path], dict[str, Any]]


class DatasetNotReady(PipelineError):
    """The dataset a manifest names must first be made by another pipeline
    (``recipe``, a pipeline mapping to be written at ``recipe_path`` and run):
    loading only says so, and the commands that write run it (see
    :mod:`.prepare`). Generation is then a cached, recorded stage like any
    other, and a killed generation leaves no half dataset behind."""

    def __init__(self, message: str, recipe_path: Path, recipe: Mapping[str, Any], comment: str = ""):
        super().__init__(message)
        self.recipe_path = Path(recipe_path)
        self.recipe = dict(recipe)
        self.comment = comment  # the recipe file's leading comment lines

    def located(self, where: str) -> DatasetNotReady:
        return DatasetNotReady(f"{where}: {self}", self.recipe_path, self.recipe, self.comment)


@dataclass(frozen=True)
class DatasetLoader:
    read: DatasetReader
    #: keys of the manifest that say where files are, not what they hold:
    #: left out of every task's key so that a moved project keeps its cache
    #: ("block.key" leaves out one key of a mapping, e.g. "scene.ply")
    unkeyed: tuple[str, ...] = ()


_DATASET_LOADER: list[DatasetLoader] = []


def dataset_loader(*, unkeyed: tuple[str, ...] = ()) -> Callable[[DatasetReader], DatasetReader]:
    """Register the reader of dataset manifests: ``read(path)`` returns the
    manifest as a dict or raises ValueError (a one-line message), or
    :class:`DatasetNotReady` when the dataset must be made first. Reading
    writes nothing. The last registration wins."""

    def register(func: DatasetReader) -> DatasetReader:
        _DATASET_LOADER[:] = [DatasetLoader(func, tuple(unkeyed))]
        return func

    return register


def _plain_yaml(path: Path) -> dict[str, Any]:
    spec = load_yaml_with_lines(path)[0] or {}  # the pipeline's loader and its bounds
    if not isinstance(spec, dict):
        raise PipelineError(f"{path}: a dataset manifest must be a mapping")
    return spec


def current_dataset_loader() -> DatasetLoader:
    return _DATASET_LOADER[0] if _DATASET_LOADER else DatasetLoader(_plain_yaml)


def load_dataset(ref: str, base: Path) -> tuple[Path, dict[str, Any]]:
    """The manifest ``ref`` (relative to ``base``): its resolved path and facts."""
    path = (base / ref).resolve()
    if not path.exists():
        raise FileNotFoundError(f"dataset manifest {path} does not exist")
    return path, dict(current_dataset_loader().read(path))


def dataset_identity(dataset: Mapping[str, Any] | None) -> dict[str, Any]:
    """The facts of a dataset that go into every task's key."""
    unkeyed = current_dataset_loader().unkeyed
    out: dict[str, Any] = {}
    for k, v in (dataset or {}).items():
        inner = {u.split(".", 1)[1] for u in unkeyed if u.startswith(f"{k}.")}
        if k not in unkeyed:
            out[k] = {a: b for a, b in v.items() if a not in inner} if inner and isinstance(v, Mapping) else v
    return out


def dataset_for_partition(dataset: Mapping[str, Any] | None, partition: Mapping[str, str]) -> dict[str, Any] | None:
    """``dataset`` as a task of ``partition`` sees it: the list of each
    dimension it is partitioned by (a dimension with a ``dataset_key``) holds
    only the task's own entry, so that adding a sequence to the manifest
    leaves the keys of the other sequences' tasks as they were. A task not
    partitioned by the dimension sees, and is keyed by, the whole list."""
    if dataset is None:
        return None
    out = dict(dataset)
    for d in _DIMENSIONS.values():
        k = d.dataset_key
        if k and d.name in partition and isinstance(out.get(k), list):
            out[k] = [q for q in out[k] if str(q.get("name") if isinstance(q, Mapping) else q) == partition[d.name]]
    return out
