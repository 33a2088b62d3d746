"""``pipeline.yaml``: schema, safe loading with line numbers, validation.

Every error names the file, the line and the YAML path of the offending
field, and says what is allowed, e.g.::

    pipeline.yaml:14: stages[2].params.iterations: Input should be a valid integer
"""

from __future__ import annotations

import glob
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from .stage import PARTITIONINGS, StageType

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".webp", ".bmp", ".tif", ".tiff")


class PipelineError(ValueError):
    """A pipeline.yaml problem; the message is one line naming file, line and field."""


# ---------------------------------------------------------------------------
# YAML with source positions

#: Nodes a document may expand to through its aliases: a tiny "billion
#: laughs" file would otherwise expand to billions in pydantic's validation.
#: A bigger document is refused only when aliases make most of it (it expands
#: to more than ALIAS_GROWTH times the nodes written out), so that a long but
#: honest file loads: its expansion stays linear in its size.
MAX_EXPANDED_NODES = 100_000
ALIAS_GROWTH = 2

_MERGE_TAG = "tag:yaml.org,2002:merge"


class YAMLSourceError(PipelineError):
    """A YAML file that cannot be read safely; ``line`` is 1-based or None and
    ``detail`` is the message without the file and line (for callers that
    format positions their own way)."""

    def __init__(self, path: Path, line: int | None, detail: str) -> None:
        self.path, self.line, self.detail = path, line, detail
        super().__init__(f"{path}:{line}: {detail}" if line else f"{path}: {detail}")


def read_utf8(path: Path) -> str:
    """The text of ``path``; a file that is not UTF-8 is a one-line error naming it."""
    raw = path.read_bytes()
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise YAMLSourceError(path, None, f"not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset {exc.start})") from None


def _map_lines(path: Path, root: yaml.Node | None) -> dict[tuple, int]:
    """Map every YAML path to its line, refusing duplicate keys and huge alias
    expansions (see MAX_EXPANDED_NODES). Linear in the file: an alias is the
    node it names (the composer shares it), so a node seen before is neither
    walked nor counted again; its expanded size is memoised by identity."""
    lines: dict[tuple, int] = {}
    sizes: dict[int, int] = {}  # id(node) -> expanded size

    def walk(n: yaml.Node, loc: tuple, line: int) -> int:
        if id(n) in sizes:  # an alias: its line once, its size from the memo
            lines.setdefault(loc, line)
            return sizes[id(n)]
        sizes[id(n)] = 1  # provisional: a recursive alias must not loop
        lines[loc] = line
        size = 1
        if isinstance(n, yaml.MappingNode):
            seen: set[tuple[str, Any]] = set()
            for k, v in n.value:
                key = k.value
                ident = (k.tag, key if isinstance(key, str) else id(k))
                if ident in seen and k.tag != _MERGE_TAG:
                    raise YAMLSourceError(path, k.start_mark.line + 1, f"{_fmt_loc(loc)}: duplicate key {key!r}")
                seen.add(ident)
                # the field's line is its key's (errors point at the key)
                size += walk(v, loc + (key,), k.start_mark.line + 1)
        elif isinstance(n, yaml.SequenceNode):
            for i, v in enumerate(n.value):
                # an alias item's own mark is its anchor's: the list's line is nearer
                size += walk(v, loc + (i,), line if id(v) in sizes else v.start_mark.line + 1)
        # len(sizes): the distinct nodes written out so far (each walked once)
        if size > MAX_EXPANDED_NODES and size > ALIAS_GROWTH * len(sizes):
            raise YAMLSourceError(
                path, line, f"{_fmt_loc(loc)}: aliases expand to more than {MAX_EXPANDED_NODES:,} values; write the data out or reuse less",
            )
        sizes[id(n)] = size
        return size

    if root is not None:
        walk(root, (), root.start_mark.line + 1)
    return lines


def load_yaml_with_lines(path: Path) -> tuple[Any, dict[tuple, int]]:
    """Safe-load a YAML file and map every YAML path (tuple of keys/indices)
    to its 1-based line number. Raises :class:`YAMLSourceError`."""
    text = read_utf8(path)
    loader = yaml.SafeLoader(text)
    try:
        node = loader.get_single_node()
        lines = _map_lines(path, node)  # before constructing: refuse bombs and duplicates first
        data = loader.construct_document(node) if node is not None else None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise YAMLSourceError(path, mark.line + 1 if mark is not None else None, f"invalid YAML: {problem}") from None
    except RecursionError:
        raise YAMLSourceError(path, None, "invalid YAML: nested too deeply") from None
    except ValueError as exc:  # PipelineError, or a constructor's (e.g. an integer of 5,000 digits)
        if isinstance(exc, PipelineError):
            raise
        raise YAMLSourceError(path, None, f"invalid YAML: {str(exc).splitlines()[0]}") from None
    finally:
        loader.dispose()
    return data, lines


def _fmt_loc(loc: tuple) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out or "<top>"


def _line_for(lines: Mapping[tuple, int], loc: tuple) -> int | None:
    loc = tuple(loc)
    while loc:
        if loc in lines:
            return lines[loc]
        loc = loc[:-1]
    return lines.get(())


def located_error(path: Path, lines: Mapping[tuple, int], loc: tuple, message: str) -> PipelineError:
    line = _line_for(lines, loc)
    where = f"{path}:{line}" if line else str(path)
    return PipelineError(f"{where}: {_fmt_loc(loc)}: {message}")


def _pydantic_error(path: Path, lines: Mapping[tuple, int], exc: ValidationError, prefix: tuple = ()) -> PipelineError:
    # a misspelt key usually also makes a required one missing: name the typo
    errors = sorted(exc.errors(), key=lambda e: (e["type"] != "extra_forbidden", _line_for(lines, prefix + tuple(e["loc"])) or 0))
    err = errors[0]
    loc = prefix + tuple(p for p in err["loc"] if not (isinstance(p, str) and p.startswith("function-")))
    msg = err["msg"]
    if err["type"] == "extra_forbidden":
        msg = "unknown key"
    extra = len(exc.errors()) - 1
    suffix = f" (and {extra} more error{'s' if extra > 1 else ''})" if extra else ""
    return located_error(path, lines, loc, msg + suffix)


# ---------------------------------------------------------------------------
# Schema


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
    #: torch threads per task; default: cores / workers.
    threads_per_task: int | None = Field(None, ge=1, le=1024, strict=True)
    #: seconds the scheduler may have no live worker before the run stops
    no_workers_timeout: float = Field(60.0, gt=0)


class StageConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(pattern=r"^[A-Za-z_][A-Za-z0-9_\-]*$")
    uses: str
    params: dict[str, Any] = Field(default_factory=dict)
    #: input name -> "stage" or "stage.output"
    inputs: dict[str, str] = Field(default_factory=dict)
    partition: Literal["none", "block", "sequence", "style", "sequence_style"] | None = None

    @field_validator("params", mode="before")
    @classmethod
    def _none_params(cls, v: Any) -> Any:
        return {} if v is None else v


class PipelineConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    workspace: str = ".fpgs"
    dataset: str | None = None
    #: extra modules that register stage types (importable names; the
    #: pipeline's folder is on the import path)
    plugins: list[str] = Field(default_factory=list)
    #: style name -> image paths/globs, or one folder (each image or
    #: sub-folder of images is one style)
    styles: dict[str, list[str] | str] | str | None = None
    stages: list[StageConfig]
    scheduler: SchedulerConfig = Field(default_factory=SchedulerConfig)
    #: stable paths for results: destination (relative to this file, with
    #: {dimension} fields) -> "stage.output"; linked after each run
    publish: dict[str, str] = Field(default_factory=dict)
    #: allow publish destinations outside the pipeline's folder (absolute
    #: paths, ``../``); off by default so a pipeline cannot write anywhere
    publish_outside_project: bool = Field(False, strict=True)


# ---------------------------------------------------------------------------
# Resolved pipeline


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
        return PARTITIONINGS[self.partition]


class PublishRule(BaseModel):
    destination: str
    source: InputRef


class Pipeline(BaseModel):
    model_config = ConfigDict(arbitrary_types_allowed=True)
    path: Path
    workspace: Path
    dataset_path: Path | None
    dataset: dict[str, Any] | None
    plugins: list[str]
    styles: dict[str, list[Path]]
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


def _load_dataset(ref: str, base: Path, generate_missing: bool = False) -> tuple[Path, dict[str, Any]]:
    path = (base / ref).resolve()
    if not path.exists():
        raise FileNotFoundError(f"dataset manifest {path} does not exist")
    if path.is_dir():  # a dataset root: the reader is detected at ingest
        return path, {"name": path.name, "root": str(path)}
    try:
        from fpgs_flow.data.dataset_spec import load_dataset_spec  # validated reader when present
    except ImportError:  # engine used without the data package
        load_dataset_spec = None
    if load_dataset_spec is not None:
        # a synthetic sample whose root is absent is generated there first,
        # by the commands that write (run, resume); plan and status only say so
        spec = dict(load_dataset_spec(path, generate_missing=generate_missing))
        if spec.get("pending"):
            raise ValueError(spec["pending"])
    else:
        spec = yaml.safe_load(path.read_text()) or {}
        if not isinstance(spec, dict):
            raise PipelineError(f"{path}: a dataset manifest must be a mapping")
    root = spec.get("root")
    if root is not None and not Path(str(root)).is_absolute():
        spec["root"] = str((path.parent / str(root)).resolve())
    return path, spec


def _expand_styles(styles: Any, base: Path, cfg_path: Path, lines: Mapping[tuple, int]) -> dict[str, list[Path]]:
    if styles is None:
        return {}
    out: dict[str, list[Path]] = {}
    if isinstance(styles, str):
        folder = (base / styles).resolve()
        if not folder.is_dir():
            raise located_error(cfg_path, lines, ("styles",), f"styles folder {folder} does not exist")
        for entry in sorted(folder.iterdir()):
            if entry.is_dir():
                # a style folder holds its images, or an images/ folder (beside semantics/)
                holder = entry / "images" if (entry / "images").is_dir() else entry
                imgs = sorted(p for p in holder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
                if imgs:
                    out[entry.name] = imgs
            elif entry.suffix.lower() in IMAGE_SUFFIXES:
                out[entry.stem] = [entry]
        if not out:
            raise located_error(cfg_path, lines, ("styles",), f"styles folder {folder} holds no images")
        return out
    for name, spec in styles.items():
        patterns = [spec] if isinstance(spec, str) else list(spec)
        files: list[Path] = []
        for pat in patterns:
            matches = sorted(Path(p) for p in glob.glob(str(base / pat)))
            if not matches:
                raise located_error(cfg_path, lines, ("styles", name), f"no file matches {pat!r}")
            files.extend(m.resolve() for m in matches)
        out[str(name)] = files
    return out


def _engine_layout(folder: Path) -> bool:
    """A workspace written before the marker existed: artifacts/ and runs/ or cache/."""
    return (folder / "artifacts").is_dir() and ((folder / "runs").is_dir() or (folder / "cache").is_dir())


def workspace_problem(workspace: Path, base: Path) -> str | None:
    """Why ``workspace`` (resolved) may not be the workspace of a pipeline in
    ``base``, or None. ``clean --all`` deletes under it and runs write into
    it, so it must not hold the project or a user's files."""
    from .lock import WORKSPACE_MARKER, has_workspace_marker, only_own_files

    try:
        home: Path | None = Path.home().resolve()
    except (RuntimeError, KeyError):  # no home folder known
        home = None
    where = f"{workspace}"
    if workspace.parent == workspace:
        return f"{where} is the file system root; use a folder of its own such as .fpgs"
    if workspace == home:
        return f"{where} is the home folder; use a folder of its own such as .fpgs"
    if workspace == base:
        return f"{where} is the pipeline's own folder; use a sub-folder such as .fpgs"
    if base.is_relative_to(workspace):
        return f"{where} holds the pipeline's folder {base}; use a folder of its own such as .fpgs"
    try:
        if workspace.exists():
            if not workspace.is_dir():
                return f"{where} exists and is not a folder"
            if not (only_own_files(workspace) or has_workspace_marker(workspace) or _engine_layout(workspace)):
                return (f"{where} is a non-empty folder that is not an fpgs-flow workspace (no {WORKSPACE_MARKER} marker);"
                        " choose a new or empty folder")
    except OSError as exc:  # a name too long, a folder that cannot be listed...
        return f"{where} cannot be used: {exc.strerror or exc}"
    return None


def publish_path(base: Path, dest: str, outside_ok: bool = False) -> Path:
    """Where a (formatted) ``publish:`` destination lands: its parent folder
    resolved (symlinks followed) and the link's name. Unless ``outside_ok``,
    it must stay inside the pipeline's folder ``base``; raises ValueError."""
    import os

    target = base / dest
    if not dest.strip() or target.name in ("", ".", ".."):
        raise ValueError(f"destination {dest!r} must name a file inside the pipeline's folder")
    path = target.parent.resolve() / target.name
    if not outside_ok:
        root = base.resolve()
        lexical = Path(os.path.normpath(target))
        for p in (lexical, path):
            if p == root or not p.is_relative_to(root):
                raise ValueError(f"{dest!r} resolves to {p}, outside the pipeline's folder {root};"
                                 " set publish_outside_project: true to allow it")
    return path


def load_pipeline(path: str | Path, styles: str | list[str] | None = None, *, generate_missing: bool = False) -> Pipeline:
    """Read, validate and resolve a pipeline file. Raises PipelineError.

    ``styles`` replaces the file's ``styles:`` (a folder, or a list of image
    paths/globs, each one style named by its file stem). A synthetic dataset
    that does not exist yet is generated only with ``generate_missing`` (the
    commands that write: run, resume, batch-stylize); otherwise it is a
    one-line error saying so."""
    from .discovery import load_stage_types  # late: imports the stages package

    cfg_path = Path(path)
    if not cfg_path.exists():
        raise PipelineError(f"{cfg_path}: pipeline file not found")
    data, lines = load_yaml_with_lines(cfg_path)
    if not isinstance(data, dict):
        raise PipelineError(f"{cfg_path}: a pipeline must be a YAML mapping with a 'stages' list")
    try:
        cfg = PipelineConfig.model_validate(data)
    except ValidationError as exc:
        raise _pydantic_error(cfg_path, lines, exc) from None
    base = cfg_path.resolve().parent
    workspace = (base / Path(cfg.workspace).expanduser()).resolve()
    problem = workspace_problem(workspace, base)
    if problem:
        raise located_error(cfg_path, lines, ("workspace",), problem)

    try:
        types = load_stage_types(cfg.plugins, base)
    except ImportError as exc:
        raise located_error(cfg_path, lines, ("plugins",), f"cannot import plugin: {exc}") from None

    dataset_path, dataset = None, None
    if cfg.dataset is not None:
        try:
            dataset_path, dataset = _load_dataset(cfg.dataset, base, generate_missing)
        except (FileNotFoundError, ValueError) as exc:
            raise located_error(cfg_path, lines, ("dataset",), str(exc).splitlines()[0]) from None

    styles_cfg: Any = cfg.styles
    if styles is not None:
        if isinstance(styles, str):
            styles_cfg = styles
        else:
            styles_cfg = {}
            for pattern in styles:
                for match in sorted(glob.glob(str(Path(pattern).expanduser()))) or [pattern]:
                    name = Path(match).stem
                    if name in styles_cfg:
                        raise PipelineError(
                            f"--styles: two reference images are both named {name!r} ({styles_cfg[name][0]}, {match});"
                            " rename one or pass a folder of style folders"
                        )
                    styles_cfg[name] = [str(Path(match).resolve())]
        base_for_styles = Path.cwd()
    else:
        base_for_styles = base
    styles = _expand_styles(styles_cfg, base_for_styles, cfg_path, lines)
    if not styles and dataset and dataset.get("references"):
        refs = dataset["references"]
        ref_base = dataset_path.parent if dataset_path else base
        styles = _expand_styles(refs, ref_base, dataset_path or cfg_path, {})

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
            raise _pydantic_error(cfg_path, lines, exc, loc + ("params",)) from None
        part = sc.partition or st.default_partitioning
        if part not in st.partitionings:
            raise located_error(
                cfg_path, lines, loc + ("partition",),
                f"stage type {st.name!r} does not support partition {part!r}; allowed: {', '.join(st.partitionings)}",
            )
        if "style" in PARTITIONINGS[part] and not styles:
            raise located_error(cfg_path, lines, loc + ("partition",), "partitioned per style but the pipeline defines no styles")
        if "sequence" in PARTITIONINGS[part] and not (dataset and dataset.get("sequences")):
            raise located_error(cfg_path, lines, loc + ("partition",), "partitioned per sequence but the dataset manifest lists no sequences")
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
            inputs[in_name] = InputRef(stage=up, output=out or None)
        for in_name, required in st.inputs.items():
            if required and in_name not in inputs:
                raise located_error(cfg_path, lines, loc + ("inputs",), f"missing required input {in_name!r} of stage type {st.name!r}")
        resolved[sc.name] = ResolvedStage(
            index=i, name=sc.name, type=st, params=params, inputs=inputs, partition=part,
            line=lines.get(loc),
        )

    order = _topological_order(resolved, cfg_path, lines)
    publish: list[PublishRule] = []
    for dest, ref in cfg.publish.items():
        ploc = ("publish", dest)
        st_name, _, out = ref.partition(".")
        if st_name not in resolved:
            raise located_error(cfg_path, lines, ploc, f"refers to unknown stage {st_name!r}")
        st = resolved[st_name]
        if out and out not in st.type.outputs:
            raise located_error(cfg_path, lines, ploc, f"stage {st_name!r} has no output {out!r}; outputs: {', '.join(st.type.outputs)}")
        import string

        fields = {f for _, f, _, _ in string.Formatter().parse(dest) if f}
        if not fields <= set(st.dims):
            raise located_error(cfg_path, lines, ploc, f"fields {sorted(fields - set(st.dims))} are not partition dimensions of {st_name!r} ({', '.join(st.dims) or 'none'})")
        if set(st.dims) - fields:
            raise located_error(cfg_path, lines, ploc, f"{st_name!r} is partitioned by {', '.join(st.dims)}: the destination needs a {{{sorted(set(st.dims) - fields)[0]}}} field")
        try:  # partition values are plain names (no '/'): a placeholder stands for any of them
            publish_path(base, dest.format(**{f: "x" for f in fields}), cfg.publish_outside_project)
        except ValueError as exc:
            raise located_error(cfg_path, lines, ploc, str(exc)) from None
        publish.append(PublishRule(destination=dest, source=InputRef(stage=st_name, output=out or None)))
    pipeline = Pipeline(
        path=cfg_path.resolve(),
        workspace=workspace,
        dataset_path=dataset_path,
        dataset=dataset,
        plugins=cfg.plugins,
        styles=styles,
        stages=order,
        scheduler=cfg.scheduler,
        publish=publish,
        publish_outside_project=cfg.publish_outside_project,
    )
    _check_dimensions(pipeline, cfg_path, lines)
    return pipeline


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


def _check_dimensions(p: Pipeline, cfg_path: Path, lines: Mapping[tuple, int]) -> None:
    """Every published dimension a stage is partitioned by must come from an ancestor."""
    for s in p.stages:
        for d in s.dims:
            if d in ("sequence", "style"):
                continue
            if publisher_of(p, s.name, d) is None:
                raise located_error(
                    cfg_path, lines, ("stages", s.index, "partition"),
                    f"partitioned per {d} but no upstream stage publishes {d} partitions",
                )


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
