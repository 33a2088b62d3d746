"""The stage contract: how a stage type is declared, registered and called.

A stage type is a pure function of its declared inputs. It is registered under
a name with :func:`stage`, declares a pydantic parameter model, named inputs
(other stages' outputs), named outputs (files or folders it creates inside the
directory the engine hands it), the partitionings it supports and a version
string that is part of every cache key (bump it when the code's results
change).

The engine knows nothing about what a stage computes; stages know nothing
about dask. Heavy libraries (torch, cv2, zarr) are imported inside the stage
function, so that reading a pipeline and checking the cache stays fast.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict

from fpgs_flow.errors import FpgsFlowError

from .partitions import partitioning_problem


class NoParams(BaseModel):
    """Parameter model of a stage that takes none."""

    model_config = ConfigDict(extra="forbid")


class StageParams(BaseModel):
    """Base class for stage parameter models: unknown keys are errors."""

    model_config = ConfigDict(extra="forbid")


class StageError(FpgsFlowError, RuntimeError):
    """A stage failed for a reason the user can act on (bad input, missing
    weights). Its message is shown as the one-line error of the task."""


@dataclass
class StageContext:
    """What a stage run may use. A stage reads only ``inputs``, ``dataset``,
    ``partition_files`` and ``upstream_meta`` and writes only under ``out_dir``."""

    stage_name: str
    params: BaseModel
    #: input name -> path of the upstream output. When the upstream stage has
    #: several partitions that feed this one (a merge over blocks), the value
    #: is a dict partition label -> path, e.g. {"block=b000": Path(...)}.
    inputs: Mapping[str, Path | dict[str, Path]]
    out_dir: Path
    #: This task's partition, e.g. {"block": "b003"} or {} for "none".
    partition: Mapping[str, str]
    #: The loaded dataset manifest (data_manifests/*.yaml) with ``root``
    #: resolved to an absolute path, or None when the pipeline names none.
    dataset: Mapping[str, Any] | None = None
    #: Files attached to this partition's values, e.g. the reference images
    #: of a style: {"style": [Path, ...]}.
    partition_files: Mapping[str, list[Path]] = field(default_factory=dict)
    #: Only for a stage declared with ``reads_upstream_meta=True``: the
    #: recorded facts of every task upstream of this one, direct or not, by
    #: task id: {"merge[_]": {"stage", "partition", "seconds", "started",
    #: "finished", "host", "record"}}. They are part of this task's key.
    upstream_meta: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    #: Threads this task may use (torch.set_num_threads is already applied).
    num_threads: int = 1
    log: logging.Logger = field(default_factory=lambda: logging.getLogger("fpgs_flow.stage"))
    _progress: Callable[[float, str], None] | None = None
    _published: dict[str, list[str]] = field(default_factory=dict)
    _extra_meta: dict[str, Any] = field(default_factory=dict)

    def output(self, name: str) -> Path:
        """Path of a declared output inside this task's directory."""
        return self.out_dir / name

    def single_input(self, name: str) -> Path | None:
        """The one upstream path of an input (a one-entry partition dict is
        unwrapped); None when the input is not connected."""
        v = self.inputs.get(name)
        if v is None:
            return None
        if isinstance(v, dict):
            if len(v) != 1:
                raise StageError(f"input {name!r}: expected one artifact, got partitions {sorted(v)}")
            v = next(iter(v.values()))
        return Path(v)

    def inputs_by(self, name: str, dimension: str) -> dict[str, Path]:
        """An input keyed by one partition dimension's value, e.g. style name
        -> path, whether the upstream is partitioned by it (a dict) or this
        task's own partition picks one artifact ('' when neither says)."""
        v = self.inputs.get(name)
        if v is None:
            return {}
        if isinstance(v, dict):
            out = {}
            for label, path in v.items():
                parts = dict(kv.split("=", 1) for kv in label.split(",") if "=" in kv)
                out[parts.get(dimension, label)] = Path(path)
            return out
        return {self.partition.get(dimension, ""): Path(v)}

    def progress(self, fraction: float, message: str = "") -> None:
        """Report progress in [0, 1] for long work."""
        if self._progress is not None:
            self._progress(max(0.0, min(1.0, float(fraction))), message)

    def publish_partitions(self, dimension: str, values: Sequence[str]) -> None:
        """Declare the partition values this artifact defines for downstream
        stages (e.g. the block ids a partitioner produced)."""
        self._published[dimension] = [str(v) for v in values]

    def record(self, **info: Any) -> None:
        """Attach JSON-serialisable facts to the artifact's metadata (which
        encoder or weights were used, metrics...)."""
        self._extra_meta.update(info)


#: Returns the external files a task depends on (fingerprinted into its key).
ExternalInputs = Callable[[BaseModel, "Mapping[str, Any] | None", Mapping[str, str]], list[Path]]


@dataclass(frozen=True)
class StageType:
    name: str
    version: str
    func: Callable[[StageContext], None]
    params_model: type[BaseModel]
    inputs: Mapping[str, bool]  # input name -> required
    outputs: tuple[str, ...]
    partitionings: tuple[str, ...]
    external_inputs: ExternalInputs | None = None
    #: Partition dimensions this stage's artifacts define for downstream
    #: stages (through StageContext.publish_partitions).
    publishes: tuple[str, ...] = ()
    #: The stage reads the recorded facts of its upstream tasks
    #: (StageContext.upstream_meta); they become part of its key.
    reads_upstream_meta: bool = False
    doc: str = ""

    @property
    def default_partitioning(self) -> str:
        return self.partitionings[0]


_REGISTRY: dict[str, StageType] = {}


def stage(
    name: str,
    *,
    version: str,
    params: type[BaseModel] = NoParams,
    inputs: Mapping[str, bool] | Sequence[str] = (),
    outputs: Sequence[str] = (),
    partitioning: str | Sequence[str] = "none",
    external_inputs: ExternalInputs | None = None,
    publishes: Sequence[str] = (),
    reads_upstream_meta: bool = False,
) -> Callable[[Callable[[StageContext], None]], Callable[[StageContext], None]]:
    """Register a stage type.

    ``inputs`` is a list of required input names or a mapping name ->
    required. ``partitioning`` is one partitioning or a sequence of the
    supported ones, the first being the default; a partitioning is ``none``
    or the dimensions it combines joined by ``_`` (``sequence_style``), each
    supplied at plan time (:func:`fpgs_flow.engine.dimension`) or published
    by an upstream stage. ``publishes`` names the
    partition dimensions (e.g. ``block``) that this stage defines for its
    downstream stages. ``reads_upstream_meta`` hands the stage the recorded
    facts (timings, host, ``ctx.record`` facts) of every task upstream of it
    as ``ctx.upstream_meta`` and makes them part of its key, so it is expanded
    once those tasks have finished and runs again when their facts change.
    """
    parts = (partitioning,) if isinstance(partitioning, str) else tuple(partitioning)
    for p in parts:
        problem = partitioning_problem(p)
        if problem:
            raise ValueError(f"stage {name!r}: {problem}")
    ins = {n: True for n in inputs} if not isinstance(inputs, Mapping) else dict(inputs)

    def register(func: Callable[[StageContext], None]) -> Callable[[StageContext], None]:
        if name in _REGISTRY and _REGISTRY[name].func is not func:
            existing = _REGISTRY[name].func
            if (existing.__module__, existing.__qualname__) != (func.__module__, func.__qualname__):
                raise ValueError(f"stage type {name!r} is registered twice ({existing.__module__} and {func.__module__})")
        _REGISTRY[name] = StageType(
            name=name,
            version=str(version),
            func=func,
            params_model=params,
            inputs=ins,
            outputs=tuple(outputs),
            partitionings=parts,
            external_inputs=external_inputs,
            publishes=tuple(publishes),
            reads_upstream_meta=bool(reads_upstream_meta),
            doc=(func.__doc__ or "").strip(),
        )
        return func

    return register


def registry() -> Mapping[str, StageType]:
    return _REGISTRY


def get_stage_type(name: str) -> StageType:
    try:
        return _REGISTRY[name]
    except KeyError:
        raise KeyError(name) from None
