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

import functools
import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Generic, TypeVar

from pydantic import BaseModel

from fpgs_flow.recorded_paths import RecordedPaths

from .declarations import Input, InputSource, NoParams, Output, StageError, StageParams, run_stage
from .kinds import UNTYPED, get_kind, outputs_meant, untyped_kind
from .partitions import partitioning_problem

P = TypeVar("P", bound=BaseModel)
__all__ = ["Input", "InputSource", "NoParams", "Output", "StageContext", "StageError", "StageParams", "StageType",
           "get_stage_type", "registry", "run_stage", "stage"]


@dataclass
class StageContext(Generic[P]):
    """What a stage run may use. A stage reads only ``inputs``, ``dataset``,
    ``partition_files`` and ``upstream_meta`` and writes only under ``out_dir``.
    It is generic in the stage's parameter model, so that a stage declared
    as ``def ingest(ctx: StageContext[IngestParams])`` reads typed params."""

    stage_name: str
    params: P
    #: input name -> path of the upstream output. When the upstream stage has
    #: several partitions that feed this one (a merge over blocks), the value
    #: is a dict partition label -> path, e.g. {"block=b000": Path(...)}.
    inputs: Mapping[str, Path | dict[str, Path]]
    out_dir: Path
    #: This task's partition, e.g. {"block": "b003"} or {} for "none".
    partition: Mapping[str, str]
    #: The loaded dataset manifest with ``root`` made absolute, or None when the pipeline names none.
    dataset: Mapping[str, Any] | None = None
    #: Files attached to this partition's values, e.g. a style's references: {"style": [Path, ...]}.
    partition_files: Mapping[str, list[Path]] = field(default_factory=dict)
    #: Only for a stage declared with ``reads_upstream_meta=True``: the
    #: recorded facts of every task upstream of this one, direct or not, by
    #: task id: {"merge[_]": {"stage", "partition", "seconds", "started",
    #: "finished", "host", "record"}}. They are part of this task's key.
    upstream_meta: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    #: Only for a stage declared with ``reads_pipeline_file=True``: the pipeline file's name
    #: (``pipeline_drive.yaml``; never a path), e.g. for a command that opens its results. In the key.
    pipeline_file: str | None = None
    #: input name -> the artifact kind this stage type expects there (set
    #: by the engine, or by calling the stage function directly)
    input_kinds: Mapping[str, str | None] = field(default_factory=dict)
    #: input name -> where the engine resolved it from; a context built by
    #: hand has none and hands each given path to the kind's loader as it is
    sources: Mapping[str, InputSource] = field(default_factory=dict)
    #: output name -> its artifact kind (what :meth:`save` writes it as; set by the engine or the caller)
    output_kinds: Mapping[str, str] = field(default_factory=dict)
    #: Threads this task may use (torch.set_num_threads is already applied).
    num_threads: int = 1
    #: how to record a path: ``paths.record(p, folder)`` (fpgs_flow.recorded_paths)
    paths: RecordedPaths = field(default_factory=RecordedPaths)
    log: logging.Logger = field(default_factory=lambda: logging.getLogger("fpgs_flow.stage"))
    _progress: Callable[[float, str], None] | None = None
    _published: dict[str, list[str]] = field(default_factory=dict)
    _extra_meta: dict[str, Any] = field(default_factory=dict)

    def output(self, name: str) -> Path:
        """Path of a declared output inside this task's directory."""
        return self.out_dir / name

    def save(self, name: str, value: Any, **options: Any) -> Path:
        """Write a declared output through its kind's handler (``ctx.save(
        "metrics.json", metrics)`` for a ``json`` output; ``options`` are the
        handler's, e.g. ``indent=2``); returns the output's path."""
        kind = self.output_kinds.get(name)
        if kind is None:
            raise StageError(f"stage {self.stage_name!r}: {name!r} is not a declared output")
        handler = get_kind(kind)
        saver = getattr(handler, "save", None)
        if saver is None:
            raise TypeError(f"artifact kind {kind!r} has no save(path, value); write {name!r} under ctx.output()")
        path = self.output(name)
        saver(path, value, **options)
        return path

    def single_input(self, name: str, kind: str | None = None) -> Path | None:
        """The one upstream path of an input (a one-entry partition dict is
        unwrapped), resolved as :meth:`path` does; None when the input is not
        connected."""
        v = self.path(name, kind)
        if v is None:
            return None
        if isinstance(v, dict):
            if len(v) != 1:
                raise StageError(f"input {name!r}: expected one artifact, got partitions {sorted(v)}")
            v = next(iter(v.values()))
        return Path(v)

    def load_one(self, name: str, kind: str | None = None) -> Any:
        """:meth:`load` of an input that must be one artifact (a one-entry
        partition dict is unwrapped); None when the input is not connected."""
        p = self.single_input(name, kind)
        return None if p is None else self._load_with(get_kind(self.kind_of(name, kind)), p)

    def path(self, name: str, kind: str | None = None) -> Path | dict[str, Path] | None:
        """The path(s) of an input's output of ``kind`` (default: the kind the
        input declares): for a reference to a whole upstream artifact
        (``inputs: {x: stage}``) the engine picks that artifact's one output
        of the kind. None when the input is not connected."""
        v = self.inputs.get(name)
        if v is None:
            return None
        if isinstance(v, dict):
            found = {k: self._resolve(name, Path(p), kind) for k, p in v.items()}
            return {k: p for k, p in found.items() if p.exists() or not self._optional(name)}
        p = self._resolve(name, Path(v), kind)
        return None if self._optional(name) and not p.exists() else p

    def _optional(self, name: str) -> bool:
        """Whether ``name`` is connected to an output its stage may leave out."""
        src = self.sources.get(name)
        return src is not None and src.output is not None and src.output in src.optional

    def load(self, name: str, kind: str | None = None) -> Any:
        """An input loaded by its kind's handler (``ctx.load("dictionary")``
        -> a StyleDictionary); a dict label -> object for an input merged
        over partitions; None when the input is not connected. The kind is
        the upstream output's declared one (the input's expected kind when
        the output is untyped or the context was built by hand)."""
        p = self.path(name, kind)
        if p is None:
            return None
        handler = get_kind(self.kind_of(name, kind))
        return {k: self._load_with(handler, x) for k, x in p.items()} if isinstance(p, dict) else self._load_with(handler, p)

    def load_by(self, name: str, dimension: str, kind: str | None = None) -> dict[str, Any]:
        """:meth:`load` keyed by one partition dimension's value (see :meth:`inputs_by`)."""
        items = self.inputs_by(name, dimension)
        if not items:
            return {}
        handler = get_kind(self.kind_of(name, kind))
        return {v: self._load_with(handler, self._resolve(name, p, kind)) for v, p in items.items()}

    def _load_with(self, handler: Any, path: Path) -> Any:
        """``handler.load(path)``, or ``handler.load_in(path, self)`` for a kind
        whose loading depends on the task (a manifest falls back to the
        pipeline's current dataset root, ``self.dataset``)."""
        load_in = getattr(handler, "load_in", None)
        return load_in(path, self) if load_in is not None else handler.load(path)

    def provides(self, name: str, kind: str) -> bool:
        """Whether the engine connected ``name`` to an output of ``kind``
        (e.g. the optional .ply template of a scene cache artifact)."""
        src = self.sources.get(name)
        if src is None or name not in self.inputs:
            return False
        if src.output is not None:
            return src.outputs.get(src.output) == kind
        given = Path("/")  # only which output is meant matters here
        try:
            return self._resolve(name, given, kind) != given
        except StageError:  # several outputs of the kind
            return False

    def kind_of(self, name: str, kind: str | None = None) -> str:
        """The kind ``name`` is loaded as."""
        wanted = kind or self.input_kinds.get(name)
        src = self.sources.get(name)
        if src is not None and src.output is not None:
            actual = src.outputs.get(src.output, "file")
            if actual not in UNTYPED:
                if kind is not None and kind != actual:
                    raise StageError(f"input {name!r}: {src.ref} is {actual}, not {kind}")
                return actual
        if wanted is None:
            raise StageError(f"input {name!r}: no artifact kind declared; declare it in @stage(inputs=...)")
        return wanted

    def _resolve(self, name: str, given: Path, kind: str | None) -> Path:
        rel = self._output_of(name, kind)
        if rel is not None:
            return given / rel
        src = self.sources.get(name)
        wanted = kind or self.input_kinds.get(name)
        if (src is not None and src.output is not None) or wanted is None or wanted in UNTYPED:
            return given
        # A whole artifact of untyped outputs (a plugin's list of names), or a
        # folder given to a context built by hand (tests, tools): the one
        # output named as some stage type names its outputs of this kind.
        names = sorted({o for st in _REGISTRY.values() for o, k in st.output_kinds.items() if k == wanted})
        found = [o for o in names if (o in src.outputs if src is not None else (given / o).exists())]
        return given / found[0] if len(found) == 1 else given

    def _output_of(self, name: str, kind: str | None) -> str | None:
        """The output of a whole upstream artifact that ``name`` means (None:
        the path as given: a named output, or a context built by hand)."""
        src = self.sources.get(name)
        if src is None or src.output is not None:
            return None
        wanted = kind or self.input_kinds.get(name)
        if wanted is None or wanted in UNTYPED:
            return None
        found = outputs_meant(src.outputs, wanted)
        if found is None:
            return None  # an untyped artifact: its folder as it is
        if len(found) == 1:
            return found[0]
        raise StageError(f"input {name!r}: {src.ref} has {len(found)} outputs of kind {wanted}; name one as {src.ref}.OUTPUT")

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


#: Returns the external files a task reads (fingerprinted into its key): a
#: list of paths (dataset files, keyed by their place relative to the
#: pipeline's folder), or a mapping name -> path, None for a file looked for
#: and absent (files found outside the project, e.g. weights: keyed by name).
ExternalInputs = Callable[[BaseModel, "Mapping[str, Any] | None", Mapping[str, str]],
                          "list[Path] | Mapping[str, Path | None]"]
#: The files a stage reads from beside one of its partition files (a
#: reference image's label map): fingerprinted into its key too, absent ones
#: included (a label map added later changes what the stage computes).
Companions = Callable[[Path], list[Path]]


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
    companions: Companions | None = None
    #: Partition dimensions this stage's artifacts define for downstream
    #: stages (through StageContext.publish_partitions).
    publishes: tuple[str, ...] = ()
    #: The stage reads the recorded facts of its upstream tasks
    #: (StageContext.upstream_meta); they become part of its key.
    reads_upstream_meta: bool = False
    #: The stage is handed the pipeline file's name (StageContext.pipeline_file),
    #: part of its key.
    reads_pipeline_file: bool = False
    #: False: the stage is handed no dataset manifest, and none is in its key
    reads_dataset: bool = True
    doc: str = ""
    #: input name -> the artifact kind it expects (None: any)
    input_kinds: Mapping[str, str | None] = field(default_factory=dict)
    #: output name -> its artifact kind (see :mod:`.kinds`)
    output_kinds: Mapping[str, str] = field(default_factory=dict)
    #: the outputs the stage may leave out (declared with Output(optional=True))
    optional_outputs: tuple[str, ...] = ()

    @property
    def default_partitioning(self) -> str:
        return self.partitionings[0]


_REGISTRY: dict[str, StageType] = {}


def stage(
    name: str,
    *,
    version: str,
    params: type[BaseModel] = NoParams,
    inputs: Mapping[str, bool | str | Input] | Sequence[str] = (),
    outputs: Mapping[str, str | Output] | Sequence[str] = (),
    partitioning: str | Sequence[str] = "none",
    external_inputs: ExternalInputs | None = None,
    companions: Companions | None = None,
    publishes: Sequence[str] = (),
    reads_upstream_meta: bool = False,
    reads_pipeline_file: bool = False,
    reads_dataset: bool = True,
) -> Callable[[Callable[[StageContext], None]], Callable[[StageContext], None]]:
    """Register a stage type.

    ``inputs`` is a list of required input names or a mapping name -> the artifact kind it expects
    (required), an :class:`Input`, or a bool (required, any kind). ``outputs`` maps each output name to
    its artifact kind (:mod:`.kinds`) or to an :class:`Output` (``Output("video", optional=True)``: one
    the stage may leave out); a list of names declares untyped outputs (``file`` for a name with a
    suffix, else ``folder``). ``partitioning`` is one partitioning or a sequence of the supported ones,
    the first being the default; a partitioning is ``none`` or the dimensions it combines joined by
    ``_`` (``sequence_style``), each supplied at plan time (:func:`fpgs_flow.engine.dimension`) or
    published by an upstream stage. ``publishes`` names the partition dimensions (e.g. ``block``) that
    this stage defines for its downstream stages. ``reads_upstream_meta`` hands the stage the recorded
    facts (timings, host, ``ctx.record`` facts) of every task upstream of it as ``ctx.upstream_meta``
    and makes them part of its key, so it is expanded once those tasks have finished and runs again
    when their facts change. ``external_inputs`` names the files outside the pipeline's artifacts it
    reads (see :data:`ExternalInputs`), ``companions`` those it reads beside each partition file (see
    :data:`Companions`): every file a stage reads is part of its key. ``reads_pipeline_file`` hands it
    the pipeline file's name as ``ctx.pipeline_file`` (part of its key: renaming the file re-runs it).
    ``reads_dataset=False``: the stage is handed no dataset manifest (``ctx.dataset`` is None), and
    none is part of its key (a sequence added to the manifest leaves it cached).
    """
    parts = (partitioning,) if isinstance(partitioning, str) else tuple(partitioning)
    for p in parts:
        problem = partitioning_problem(p)
        if problem:
            raise ValueError(f"stage {name!r}: {problem}")
    decl = {n: Input() for n in inputs} if not isinstance(inputs, Mapping) else {
        n: v if isinstance(v, Input) else Input(v) if isinstance(v, str) else Input(None, bool(v)) for n, v in inputs.items()}
    out_decl = ({o: v if isinstance(v, Output) else Output(v) for o, v in outputs.items()}
                if isinstance(outputs, Mapping) else {o: Output(untyped_kind(o)) for o in outputs})
    outs = {o: d.kind for o, d in out_decl.items()}
    optional_outs = tuple(o for o, d in out_decl.items() if d.optional)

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
            inputs={n: d.required for n, d in decl.items()},
            outputs=tuple(outs),
            partitionings=parts,
            external_inputs=external_inputs,
            companions=companions,
            publishes=tuple(publishes),
            reads_upstream_meta=bool(reads_upstream_meta),
            reads_pipeline_file=bool(reads_pipeline_file),
            reads_dataset=bool(reads_dataset),
            doc=(func.__doc__ or "").strip(),
            input_kinds={n: d.kind for n, d in decl.items()},
            output_kinds=outs,
            optional_outputs=optional_outs,
        )

        @functools.wraps(func)
        def called_directly(ctx: StageContext) -> None:
            # a context built by hand (tests, tools) learns the input kinds here
            if not ctx.input_kinds:
                ctx.input_kinds = {n: d.kind for n, d in decl.items()}
            if not ctx.output_kinds:
                ctx.output_kinds = dict(outs)
            run_stage(func, ctx)

        return called_directly

    return register


def registry() -> Mapping[str, StageType]:
    return _REGISTRY


def get_stage_type(name: str) -> StageType:
    try:
        return _REGISTRY[name]
    except KeyError:
        raise KeyError(name) from None
