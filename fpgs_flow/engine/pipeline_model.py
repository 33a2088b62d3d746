"""The resolved pipeline: stages in topological order with validated params
and inputs, and the questions the planner asks of it."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from .objectstore import Location

from .partitions import partition_dims
from .stage import StageType

#: The most worker processes and retries of a task (``scheduler:`` and the
#: command line's --workers / --retries alike).
MAX_WORKERS = 1024
MAX_RETRIES = 100


class SchedulerConfig(BaseModel):
    """How tasks are executed. ``workers: 0`` runs in this process; ``N``
    starts a dask LocalCluster of N single-threaded worker processes;
    ``address`` connects to an existing dask.distributed scheduler."""

    model_config = ConfigDict(extra="forbid")
    workers: int = Field(0, ge=0, le=MAX_WORKERS, strict=True)
    address: str | None = None
    retries: int = Field(0, ge=0, le=MAX_RETRIES, strict=True)
    #: torch (and numba) threads per task; default: cores / workers.
    #: ``share``: on a LocalCluster (``workers`` > 0, no address) a task takes
    #: the cores / the workers busy when it starts, so a task alone gets every
    #: core (elsewhere as the default).
    threads_per_task: Annotated[int, Field(ge=1, le=1024, strict=True)] | Literal["share"] | None = None
    #: seconds the scheduler may have no live worker before the run stops
    #: (finite: ``.inf`` would wait for ever on a lost cluster)
    no_workers_timeout: float = Field(60.0, gt=0, le=1_000_000, allow_inf_nan=False)


class InputRef(BaseModel):
    stage: str
    output: str | None = None

    def __str__(self) -> str:
        return self.stage + (f".{self.output}" if self.output else "")


class ResolvedStage(BaseModel):
    model_config = ConfigDict(arbitrary_types_allowed=True)
    index: int
    name: str
    type: StageType
    params: BaseModel
    inputs: dict[str, InputRef]
    partition: str
    line: int | None = None

    @property
    def dims(self) -> tuple[str, ...]:
        return partition_dims(self.partition)


class PublishRule(BaseModel):
    destination: str
    source: InputRef


class Pipeline(BaseModel):
    model_config = ConfigDict(arbitrary_types_allowed=True)
    path: Path
    #: the workspace folder; for an object-store workspace the client's own
    #: memo folder (engine/write_paths.client_folder), and ``remote`` is where it is
    workspace: Path
    remote: Location | None = None
    dataset_path: Path | None
    dataset: dict[str, Any] | None
    #: the dataset's facts that go into every task's key
    dataset_keyed: dict[str, Any] = {}
    plugins: list[str]
    #: plan-time dimension -> value -> the files it stands for (style -> images)
    partition_values: dict[str, dict[str, list[Path]]] = {}
    stages: list[ResolvedStage]  # topologically ordered
    scheduler: SchedulerConfig
    publish: list[PublishRule] = []
    publish_outside_project: bool = False

    def stage(self, name: str) -> ResolvedStage:
        for s in self.stages:
            if s.name == name:
                return s
        raise KeyError(name)

    def downstream(self, names: set[str]) -> set[str]:
        """Names of the stages that depend, directly or not, on ``names``."""
        out = set(names)
        for s in self.stages:  # topological order: one pass suffices
            if any(r.stage in out for r in s.inputs.values()):
                out.add(s.name)
        return out


def ancestors(p: Pipeline, name: str) -> list[str]:
    """Ancestors of a stage, nearest first (breadth-first)."""
    out: list[str] = []
    frontier = [r.stage for r in p.stage(name).inputs.values()]
    while frontier:
        nxt: list[str] = []
        for a in frontier:
            if a not in out:
                out.append(a)
                nxt.extend(r.stage for r in p.stage(a).inputs.values())
        frontier = nxt
    return out


def publisher_of(p: Pipeline, name: str, dim: str) -> str | None:
    for a in ancestors(p, name):
        st = p.stage(a)
        if dim in st.type.publishes:
            return a
        if dim in st.dims:  # an ancestor already partitioned by it knows the values
            return a
    return None
