"""``pipeline.yaml``: schema and resolution into a :class:`~.model.Pipeline`.

The file is read by :mod:`.yamlsource` (line numbers, duplicate keys, alias
limits), then resolved step by step: stage types (built-in and plugins),
the schema (plus the keys plan-time dimensions declare), workspace, dataset,
partition values, stages and their inputs, order, ``publish:``. Every error names the file, the line and the YAML path of the offending
field, and says what is allowed, e.g.::

    pipeline.yaml:14: stages[2].params.iterations: Input should be a valid integer
"""

from __future__ import annotations

import string
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, create_model, field_validator

from .model import MAX_RETRIES, MAX_WORKERS, InputRef, Pipeline, PublishRule, ResolvedStage, SchedulerConfig, ancestors, publisher_of
from .partitions import (
    DimensionSource, PlanDimension, dataset_identity, load_dataset, partition_dims, partition_spelling,
    partitioning_problem, plan_dimensions,
)
from .paths import publish_path, workspace_problem
from .kinds import UNTYPED, artifact_kinds, kind_mismatch, outputs_meant
from .stage import StageType
from .yamlsource import MAX_EXPANDED_NODES, PipelineError, YAMLSourceError, load_yaml_with_lines, located_error, pydantic_error

#: names other modules import from here (the pipeline's resolved model lives in .model)
__all__ = [
    "MAX_EXPANDED_NODES", "MAX_RETRIES", "MAX_WORKERS", "InputRef", "Pipeline", "PipelineError", "PublishRule",
    "ResolvedStage", "SchedulerConfig", "YAMLSourceError", "ancestors", "load_pipeline", "load_yaml_with_lines",
    "publish_path", "publisher_of", "workspace_problem",
]


# ---------------------------------------------------------------------------
# Schema


class StageConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(pattern=r"^[A-Za-z_][A-Za-z0-9_\-]*$")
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
        problem = partitioning_problem(v)
        if problem:
            raise ValueError(problem)
        return v


class PipelineConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    workspace: str = ".fpgs"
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


def load_pipeline(path: str | Path, overrides: Mapping[str, Any] | None = None, *,
                  generate_missing: bool = False) -> Pipeline:
    """Read, validate and resolve a pipeline file. Raises PipelineError.

    ``overrides`` maps a plan-time dimension to a replacement its provider
    understands (the command line's ``--styles`` is ``{"style": ...}``). A
    dataset the loader would have to generate is generated only with
    ``generate_missing`` (the commands that write: run, resume,
    batch-stylize); otherwise it is a one-line error saying so."""
    cfg_path = Path(path)
    data, lines = _read(cfg_path)
    base = cfg_path.resolve().parent
    types = _stage_types(data, base, cfg_path, lines)  # first: plugins may add pipeline keys
    dims = plan_dimensions()
    try:
        cfg = pipeline_schema(dims).model_validate(data)
    except ValidationError as exc:
        raise pydantic_error(cfg_path, lines, exc) from None
    workspace = (base / Path(cfg.workspace).expanduser()).resolve()
    problem = workspace_problem(workspace, base)
    if problem:
        raise located_error(cfg_path, lines, ("workspace",), problem)
    dataset_path, dataset = _dataset(cfg, base, cfg_path, lines, generate_missing)
    values = _partition_values(cfg, dims, dict(overrides or {}), cfg_path, lines, dataset, dataset_path)
    resolved = _resolve_stages(cfg, types, values, cfg_path, lines)
    pipeline = Pipeline(
        path=cfg_path.resolve(),
        workspace=workspace,
        dataset_path=dataset_path,
        dataset=dataset,
        dataset_keyed=dataset_identity(dataset),
        plugins=cfg.plugins,
        partition_values=values,
        stages=_topological_order(resolved, cfg_path, lines),
        scheduler=cfg.scheduler,
        publish=_publish_rules(cfg, resolved, base, cfg_path, lines),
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
    return data, lines


def _stage_types(data: Mapping[str, Any], base: Path, cfg_path: Path, lines: Mapping[tuple, int]) -> Mapping[str, StageType]:
    """The built-in stage types and those of the pipeline's ``plugins:``."""
    from .discovery import load_stage_types  # late: imports the stage modules

    try:
        plugins = TypeAdapter(list[str]).validate_python(data.get("plugins") or [])
    except ValidationError as exc:
        raise pydantic_error(cfg_path, lines, exc, ("plugins",)) from None
    try:
        return load_stage_types(plugins, base)
    except ImportError as exc:
        raise located_error(cfg_path, lines, ("plugins",), f"cannot import plugin: {exc}") from None


def _dataset(cfg: PipelineConfig, base: Path, cfg_path: Path, lines: Mapping[tuple, int],
             generate_missing: bool) -> tuple[Path | None, dict[str, Any] | None]:
    if cfg.dataset is None:
        return None, None
    try:
        return load_dataset(cfg.dataset, base, generate_missing)
    except (FileNotFoundError, ValueError) as exc:
        raise located_error(cfg_path, lines, ("dataset",), str(exc).splitlines()[0]) from None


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
    return out


def _resolve_stages(cfg: PipelineConfig, types: Mapping[str, StageType], values: Mapping[str, dict[str, list[Path]]],
                    cfg_path: Path, lines: Mapping[tuple, int]) -> dict[str, ResolvedStage]:
    names = [s.name for s in cfg.stages]
    seen: set[str] = set()
    for i, name in enumerate(names):
        if name in seen:
            raise located_error(cfg_path, lines, ("stages", i, "name"), f"duplicate stage name {name!r}")
        seen.add(name)
    resolved: dict[str, ResolvedStage] = {}
    for i, sc in enumerate(cfg.stages):
        loc = ("stages", i)
        st = types.get(sc.uses)
        if st is None:
            known = ", ".join(sorted(types)) or "none registered"
            raise located_error(cfg_path, lines, loc + ("uses",), f"unknown stage type {sc.uses!r}; known: {known}")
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
            f"stage type {st.name!r} does not support partition {part!r}; allowed: {', '.join(st.partitionings)}",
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
            raise located_error(cfg_path, lines, iloc, f"stage type {st.name!r} has no input {in_name!r}; allowed: {allowed}")
        up, _, out = ref.partition(".")
        if up not in names:
            raise located_error(cfg_path, lines, iloc, f"refers to unknown stage {up!r}; stages: {', '.join(names)}")
        if up == sc.name:
            raise located_error(cfg_path, lines, iloc, "a stage cannot consume its own output")
        up_type = types[cfg.stages[names.index(up)].uses]
        if out and out not in up_type.outputs:
            allowed = ", ".join(up_type.outputs) or "none declared"
            raise located_error(cfg_path, lines, iloc, f"stage {up!r} has no output {out!r}; outputs: {allowed}")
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


def _a(word: str) -> str:
    return ("an " if word[:1] in "aeiou" else "a ") + word


def _publish_rules(cfg: PipelineConfig, resolved: Mapping[str, ResolvedStage], base: Path, cfg_path: Path,
                   lines: Mapping[tuple, int]) -> list[PublishRule]:
    publish: list[PublishRule] = []
    for dest, ref in cfg.publish.items():
        ploc = ("publish", dest)
        st_name, _, out = ref.partition(".")
        if st_name not in resolved:
            raise located_error(cfg_path, lines, ploc, f"refers to unknown stage {st_name!r}")
        st = resolved[st_name]
        if out and out not in st.type.outputs:
            raise located_error(cfg_path, lines, ploc, f"stage {st_name!r} has no output {out!r}; outputs: {', '.join(st.type.outputs)}")
        fields = {f for _, f, _, _ in string.Formatter().parse(dest) if f}
        if not fields <= set(st.dims):
            raise located_error(cfg_path, lines, ploc, f"fields {sorted(fields - set(st.dims))} are not partition dimensions of {st_name!r} ({', '.join(st.dims) or 'none'})")
        if set(st.dims) - fields:
            raise located_error(cfg_path, lines, ploc, f"{st_name!r} is partitioned by {', '.join(st.dims)}: the destination needs a {{{sorted(set(st.dims) - fields)[0]}}} field")
        try:  # partition values are plain names (no '/'), so checking with each {field} set to 'x' checks every value
            publish_path(base, dest.format(**{f: "x" for f in fields}), cfg.publish_outside_project)
        except ValueError as exc:
            raise located_error(cfg_path, lines, ploc, str(exc)) from None
        publish.append(PublishRule(destination=dest, source=InputRef(stage=st_name, output=out or None)))
    return publish


def _topological_order(stages: dict[str, ResolvedStage], cfg_path: Path, lines: Mapping[tuple, int]) -> list[ResolvedStage]:
    state: dict[str, int] = {}  # 1 visiting, 2 done
    order: list[ResolvedStage] = []
    stack: list[str] = []

    def visit(name: str) -> None:
        if state.get(name) == 2:
            return
        if state.get(name) == 1:
            cycle = stack[stack.index(name):] + [name]
            first = stages[cycle[0]]
            raise located_error(cfg_path, lines, ("stages", first.index, "inputs"), f"cycle: {' -> '.join(cycle)}")
        state[name] = 1
        stack.append(name)
        for ref in stages[name].inputs.values():
            visit(ref.stage)
        stack.pop()
        state[name] = 2
        order.append(stages[name])

    for name in sorted(stages, key=lambda n: stages[n].index):
        visit(name)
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
