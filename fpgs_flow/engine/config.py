"""``pipeline.yaml``: schema and resolution into a :class:`~.model.Pipeline`.

The file is read by :mod:`.yamlsource` (line numbers, duplicate keys, alias
limits), then resolved step by step: stage types (built-in and plugins),
the schema (plus the keys plan-time dimensions declare), workspace, dataset,
partition values, stages and their inputs, order, ``publish:``. Every error names the file, the line and the YAML path of the offending
field, and says what is allowed, e.g.::

    pipeline.yaml:14: stages[2].params.iterations: Input should be a valid integer
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, create_model, field_validator

from .pipeline_model import MAX_RETRIES, MAX_WORKERS, InputRef, Pipeline, PublishRule, ResolvedStage, SchedulerConfig, ancestors, publisher_of
from .partitions import (
    DatasetNotReady,
    DimensionSource, PlanDimension, dataset_identity, load_dataset, partition_dims, partition_spelling,
    partitioning_problem, plan_dimensions,
)
from .artifacts import partition_value_problem
from .write_paths import client_folder, path_problem, publish_path, remote_workspace, resolve_workspace, workspace_problem
from .publish import publish_rules
from .kinds import UNTYPED, artifact_kinds, kind_mismatch, outputs_meant
from .stage import StageType
from .yamlsource import MAX_EXPANDED_NODES, PipelineError, YAMLSourceError, load_yaml_with_lines, located_error, pydantic_error, shown

#: names other modules import from here (the pipeline's resolved model lives in .model)
__all__ = [
    "MAX_EXPANDED_NODES", "MAX_RETRIES", "MAX_WORKERS", "InputRef", "Pipeline", "PipelineError", "PublishRule",
    "ResolvedStage", "SchedulerConfig", "YAMLSourceError", "ancestors", "load_pipeline", "load_yaml_with_lines",
    "publish_path", "publisher_of", "workspace_problem",
]


# ---------------------------------------------------------------------------
# Schema

#: Stages a pipeline may have: the largest of the project has 23; the bound
#: keeps a hostile file's graph checks and error lines small.
MAX_STAGES = 500
#: a plugin: an importable module name (a relative or empty one is not)
_MODULE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*")


class StageConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(pattern=r"^[A-Za-z_][A-Za-z0-9_\-]*$", max_length=100)  # it names artifact folders
    uses: str
    params: dict[str, Any] = Field(default_factory=dict)
    #: input name -> "stage" or "stage.output"
    inputs: dict[str, str] = Field(default_factory=dict)
    #: a partitioning the stage type supports: "none", a dimension, or the
    #: dimensions it combines ("sequence_style" or [sequence, style])
    partition: str | list[str] | None = None

    @field_validator("params", mode="before")
    @classmethod
    def _none_params(cls, v: Any) -> Any:
        return {} if v is None else v

    @field_validator("partition")
    @classmethod
    def _spelling(cls, v: str | list[str] | None) -> str | None:
        if v is None:
            return None
        v = partition_spelling(v)
        problem = partitioning_problem(v) if len(v) <= 100 else f"{shown(v)} is not a partitioning"
        if problem:
            raise ValueError(problem)
        return v


class PipelineConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    workspace: str = ".fpgs"
    #: fsspec options of an object-store workspace (endpoint_url, profile...); kept out of keys and records
    storage_options: dict[str, Any] = Field(default_factory=dict)
    dataset: str | None = None
    #: extra modules that register stage types (importable names; the
    #: pipeline's folder is on the import path)
    plugins: list[str] = Field(default_factory=list)
    stages: list[StageConfig]
    scheduler: SchedulerConfig = Field(default_factory=SchedulerConfig)
    #: stable paths for results: destination (relative to this file, with
    #: {dimension} fields) -> "stage.output"; linked after each run
    publish: dict[str, str] = Field(default_factory=dict)
    #: allow publish destinations outside the pipeline's folder (absolute
    #: paths, ``../``); off by default so a pipeline cannot write anywhere
    publish_outside_project: bool = Field(False, strict=True)


def pipeline_schema(dims: Mapping[str, PlanDimension]) -> type[PipelineConfig]:
    """PipelineConfig plus the top-level key each plan-time dimension reads
    (``styles:`` for the style dimension, ...)."""
    extra: dict[str, Any] = {d.key: (d.schema if d.schema is not None else Any, None) for d in dims.values() if d.key}
    if not extra:
        return PipelineConfig
    return create_model("PipelineConfig", __base__=PipelineConfig, **extra)


# ---------------------------------------------------------------------------
# Resolution, step by step


def load_pipeline(path: str | Path, overrides: Mapping[str, Any] | None = None, workspace: str | None = None) -> Pipeline:
    """Read, validate and resolve a pipeline file. Raises PipelineError.

    ``overrides`` maps a plan-time dimension to a replacement its provider
    understands (the command line's ``--styles`` is ``{"style": ...}``).
    Loading writes nothing: a dataset that must be made first raises
    :class:`~.partitions.DatasetNotReady` (:func:`.prepare.load_prepared`
    makes it, as run, resume and batch-stylize do). ``workspace`` replaces
    the file's ``workspace:`` (the command line's ``--workspace``)."""
    cfg_path = Path(path)
    data, lines = _read(cfg_path)
    base = cfg_path.resolve().parent
    types = _stage_types(data, base, cfg_path, lines)  # first: plugins may add pipeline keys
    dims = plan_dimensions()
    try:
        cfg = pipeline_schema(dims).model_validate(data)
    except ValidationError as exc:
        raise pydantic_error(cfg_path, lines, exc) from None
    written = cfg.workspace if workspace is None else workspace
    try:
        remote = remote_workspace(written, cfg.storage_options)
        workspace = client_folder(remote) if remote else resolve_workspace(written, base)
    except ValueError as exc:
        raise located_error(cfg_path, lines, ("workspace",), str(exc)) from None
    problem = None if remote else workspace_problem(workspace, base)
    if problem:
        raise located_error(cfg_path, lines, ("workspace",), problem)
    dataset_path, dataset = _dataset(cfg, base, cfg_path, lines)
    values = _partition_values(cfg, dims, dict(overrides or {}), cfg_path, lines, dataset, dataset_path)
    resolved = _resolve_stages(cfg, types, values, cfg_path, lines)
    pipeline = Pipeline(
        path=cfg_path.resolve(),
        workspace=workspace,
        remote=remote,
        dataset_path=dataset_path,
        dataset=dataset,
        dataset_keyed=dataset_identity(dataset),
        plugins=cfg.plugins,
        partition_values=values,
        stages=_topological_order(resolved, cfg_path, lines),
        scheduler=cfg.scheduler,
        publish=publish_rules(cfg.publish, cfg.publish_outside_project, resolved, base, cfg_path, lines),
        publish_outside_project=cfg.publish_outside_project,
    )
    _check_published_dimensions(pipeline, cfg_path, lines)
    return pipeline


def _read(cfg_path: Path) -> tuple[dict[str, Any], dict[tuple, int]]:
    if not cfg_path.exists():
        raise PipelineError(f"{cfg_path}: pipeline file not found")
    data, lines = load_yaml_with_lines(cfg_path)
    if not isinstance(data, dict):
        raise PipelineError(f"{cfg_path}: a pipeline must be a YAML mapping with a 'stages' list")
    stages = data.get("stages")
    if isinstance(stages, list) and len(stages) > MAX_STAGES:
        raise located_error(cfg_path, lines, ("stages",), f"{len(stages):,} stages; a pipeline may have at most {MAX_STAGES}")
    return data, lines


def _stage_types(data: Mapping[str, Any], base: Path, cfg_path: Path, lines: Mapping[tuple, int]) -> Mapping[str, StageType]:
    """The built-in stage types and those of the pipeline's ``plugins:``."""
    from .discovery import load_stage_types  # late: imports the stage modules

    try:
        plugins = TypeAdapter(list[str]).validate_python(data.get("plugins") or [])
    except ValidationError as exc:
        raise pydantic_error(cfg_path, lines, exc, ("plugins",)) from None
    for i, name in enumerate(plugins):
        if not _MODULE.fullmatch(name):
            raise located_error(cfg_path, lines, ("plugins", i),
                                f"{shown(name)} is not a module name (dotted Python names, e.g. my_stages or lab.stages)")
    try:
        return load_stage_types(plugins, base)
    except ImportError as exc:
        raise located_error(cfg_path, lines, ("plugins",), f"cannot import plugin: {exc}") from None
    except SyntaxError as exc:  # the user's own module: where, not a traceback
        raise located_error(cfg_path, lines, ("plugins",),
                            f"cannot import plugin: {exc.msg} ({exc.filename}:{exc.lineno})") from None


def _dataset(cfg: PipelineConfig, base: Path, cfg_path: Path, lines: Mapping[tuple, int],
             ) -> tuple[Path | None, dict[str, Any] | None]:
    if cfg.dataset is None:
        return None, None
    problem = path_problem(cfg.dataset)
    if problem:
        raise located_error(cfg_path, lines, ("dataset",), problem)
    try:
        return load_dataset(cfg.dataset, base)
    except DatasetNotReady as exc:
        line = lines.get(("dataset",))
        raise exc.located(f"{cfg_path}:{line}: dataset" if line else f"{cfg_path}: dataset") from None
    except (FileNotFoundError, ValueError) as exc:
        raise located_error(cfg_path, lines, ("dataset",), str(exc).splitlines()[0]) from None
    except (RuntimeError, OSError) as exc:  # a symbolic link loop, a name too long...
        raise located_error(cfg_path, lines, ("dataset",), f"{shown(cfg.dataset)} cannot be read: {exc}") from None


def _partition_values(cfg: PipelineConfig, dims: Mapping[str, PlanDimension], overrides: dict[str, Any],
                      cfg_path: Path, lines: Mapping[tuple, int], dataset: dict[str, Any] | None,
                      dataset_path: Path | None) -> dict[str, dict[str, list[Path]]]:
    """Each plan-time dimension's values and their files, from its provider."""
    unknown = sorted(set(overrides) - set(dims))
    if unknown:
        raise PipelineError(f"{cfg_path}: no plan-time partition dimension {unknown[0]!r} to override;"
                            f" known: {', '.join(sorted(dims)) or 'none'}")
    out: dict[str, dict[str, list[Path]]] = {}
    for name, dim in dims.items():
        source = DimensionSource(
            value=getattr(cfg, dim.key) if dim.key else None, override=overrides.get(name),
            path=cfg_path, lines=lines, dataset=dataset, dataset_path=dataset_path,
        )
        out[name] = {str(v): [Path(f) for f in files] for v, files in dim.provider(source).items()}
        for value in out[name]:
            problem = partition_value_problem(value)
            if problem:
                raise _value_error(name, dim, value, problem, cfg, name in overrides, cfg_path, lines, dataset_path)
    return out


def _value_error(name: str, dim: PlanDimension, value: str, problem: str, cfg: PipelineConfig, overridden: bool,
                 cfg_path: Path, lines: Mapping[tuple, int], dataset_path: Path | None) -> PipelineError:
    """A partition value that cannot name a folder, located where it came
    from: the dimension's pipeline key (the key that is the value), the
    command line, or the dataset manifest."""
    what = f"{name} value {shown(value)} {problem}"
    if overridden:
        return PipelineError(f"{cfg_path}: the command line's {name} values: {what}")
    written = getattr(cfg, dim.key) if dim.key else None
    if isinstance(written, Mapping):
        key = next((k for k in written if str(k) == value), None)
        return located_error(cfg_path, lines, (dim.key,) if key is None else (dim.key, key), what)
    if written is not None:
        return located_error(cfg_path, lines, (dim.key,), what)
    if dataset_path is not None:
        return located_error(cfg_path, lines, ("dataset",), f"{dataset_path}: {what}")
    return PipelineError(f"{cfg_path}: {what}")


def _resolve_stages(cfg: PipelineConfig, types: Mapping[str, StageType], values: Mapping[str, dict[str, list[Path]]],
                    cfg_path: Path, lines: Mapping[tuple, int]) -> dict[str, ResolvedStage]:
    names = [s.name for s in cfg.stages]
    seen: set[str] = set()
    for i, name in enumerate(names):
        if name in seen:
            raise located_error(cfg_path, lines, ("stages", i, "name"), f"duplicate stage name {shown(name)}")
        seen.add(name)
    resolved: dict[str, ResolvedStage] = {}
    for i, sc in enumerate(cfg.stages):
        loc = ("stages", i)
        st = types.get(sc.uses)
        if st is None:
            known = ", ".join(sorted(types)) or "none registered"
            raise located_error(cfg_path, lines, loc + ("uses",), f"unknown stage type {shown(sc.uses)}; known: {known}")
        try:
            params = st.params_model.model_validate(sc.params)
        except ValidationError as exc:
            raise pydantic_error(cfg_path, lines, exc, loc + ("params",)) from None
        part = _partitioning(sc, st, values, loc, cfg_path, lines)
        inputs = _inputs(sc, st, cfg, types, loc, cfg_path, lines)
        resolved[sc.name] = ResolvedStage(
            index=i, name=sc.name, type=st, params=params, inputs=inputs, partition=part, line=lines.get(loc),
        )
    return resolved


def _partitioning(sc: StageConfig, st: StageType, values: Mapping[str, dict[str, list[Path]]], loc: tuple,
                  cfg_path: Path, lines: Mapping[tuple, int]) -> str:
    part = sc.partition or st.default_partitioning
    if part not in st.partitionings:
        raise located_error(
            cfg_path, lines, loc + ("partition",),
            f"stage type {st.name!r} does not support partition {shown(part)}; allowed: {', '.join(st.partitionings)}",
        )
    dims = plan_dimensions()
    for d in partition_dims(part):
        if d in values and not values[d]:
            raise located_error(cfg_path, lines, loc + ("partition",), f"partitioned per {d} but {dims[d].missing}")
    return part


def _inputs(sc: StageConfig, st: StageType, cfg: PipelineConfig, types: Mapping[str, StageType], loc: tuple,
            cfg_path: Path, lines: Mapping[tuple, int]) -> dict[str, InputRef]:
    names = [s.name for s in cfg.stages]
    inputs: dict[str, InputRef] = {}
    for in_name, ref in sc.inputs.items():
        iloc = loc + ("inputs", in_name)
        if in_name not in st.inputs:
            allowed = ", ".join(st.inputs) or "none"
            raise located_error(cfg_path, lines, iloc, f"stage type {st.name!r} has no input {shown(in_name)}; allowed: {allowed}")
        up, _, out = ref.partition(".")
        if up not in names:
            raise located_error(cfg_path, lines, iloc, f"refers to unknown stage {shown(up)}; stages: {_listed(names)}")
        if up == sc.name:
            raise located_error(cfg_path, lines, iloc, "a stage cannot consume its own output")
        up_type = types[cfg.stages[names.index(up)].uses]
        if out and out not in up_type.outputs:
            allowed = ", ".join(up_type.outputs) or "none declared"
            raise located_error(cfg_path, lines, iloc, f"stage {up!r} has no output {shown(out)}; outputs: {allowed}")
        problem = _kind_problem(st.input_kinds.get(in_name), up_type, ref, out or None)
        if problem:
            raise located_error(cfg_path, lines, iloc, problem)
        inputs[in_name] = InputRef(stage=up, output=out or None)
    for in_name, required in st.inputs.items():
        if required and in_name not in inputs:
            raise located_error(cfg_path, lines, loc + ("inputs",), f"missing required input {in_name!r} of stage type {st.name!r}")
    return inputs


def _kind_problem(expected: str | None, up_type: StageType, ref: str, out: str | None) -> str | None:
    """Why an upstream output cannot feed an input expecting ``expected``
    (a whole-artifact reference needs one output of that kind), or None."""
    unknown = sorted({k for k in (expected, *up_type.output_kinds.values()) if k is not None} - set(artifact_kinds()))
    if unknown:
        return f"artifact kind {unknown[0]!r} is not registered (by the stage modules or plugins)"
    if expected is None or expected in UNTYPED:
        return None
    if out is not None:
        actual = up_type.output_kinds.get(out, "file")
        return f"expects {_a(expected)} artifact, {ref} is {actual}" if kind_mismatch(expected, actual) else None
    found = outputs_meant(up_type.output_kinds, expected)
    if found is None or len(found) == 1:
        return None
    listed = ", ".join(f"{o} ({k})" for o, k in up_type.output_kinds.items()) or "none"
    if not found:
        return f"expects {_a(expected)} artifact, {ref} has no {expected} output (outputs: {listed})"
    return f"{ref} has {len(found)} {expected} outputs ({listed}); name one as {ref}.OUTPUT"


def _listed(names: list[str], most: int = 20) -> str:
    """``names`` joined for an error line, the first ``most`` of them."""
    return ", ".join(names[:most]) + (f" ... ({len(names)} in all)" if len(names) > most else "")


def _a(word: str) -> str:
    return ("an " if word[:1] in "aeiou" else "a ") + word


def _topological_order(stages: dict[str, ResolvedStage], cfg_path: Path, lines: Mapping[tuple, int]) -> list[ResolvedStage]:
    """The stages, each after its inputs (depth first, in file order); a
    cycle is an error naming it. Iterative: a chain of stages as long as
    MAX_STAGES must not reach Python's recursion limit."""
    state: dict[str, int] = {}  # 1 visiting (on the path), 2 done
    order: list[ResolvedStage] = []
    for root in sorted(stages, key=lambda n: stages[n].index):
        if state.get(root) == 2:
            continue
        state[root] = 1
        path: list[str] = [root]  # the stages being visited, each with the inputs it has yet to visit
        pending = [iter([r.stage for r in stages[root].inputs.values()])]
        while pending:
            up = next(pending[-1], None)
            if up is None:
                done = path.pop()
                pending.pop()
                state[done] = 2
                order.append(stages[done])
            elif state.get(up) == 1:
                cycle = path[path.index(up):] + [up]
                first = stages[cycle[0]]
                shown_cycle = " -> ".join(cycle if len(cycle) <= 12 else cycle[:6] + [f"... ({len(cycle) - 1} stages)"] + cycle[-2:])
                raise located_error(cfg_path, lines, ("stages", first.index, "inputs"), f"cycle: {shown_cycle}")
            elif state.get(up) is None:
                state[up] = 1
                path.append(up)
                pending.append(iter([r.stage for r in stages[up].inputs.values()]))
    return order



def _check_published_dimensions(p: Pipeline, cfg_path: Path, lines: Mapping[tuple, int]) -> None:
    """Every dimension a stage is partitioned by that no plan-time provider
    supplies must be published by an ancestor."""
    for s in p.stages:
        for d in s.dims:
            if d in p.partition_values:
                continue
            if publisher_of(p, s.name, d) is None:
                raise located_error(
                    cfg_path, lines, ("stages", s.index, "partition"),
                    f"partitioned per {d} but no upstream stage publishes {d} partitions",
                )
