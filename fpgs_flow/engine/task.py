"""What runs on a dask worker: one stage partition, written atomically."""

from __future__ import annotations

import logging
import os
import resource
import shutil
import socket
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fpgs_flow.os_failures import with_path
from fpgs_flow.recorded_paths import RecordedPaths

from . import readtrace
from .artifacts import ArtifactStore, commit, write_meta_last
from .hashing import digest_of_files, file_digests, file_identity, file_sha256
from .hooks import run_before_task
from .integrity import artifact_files
from .lock import holds
from .memory import PeakRSS
from .stage import InputSource, StageContext, StageError, run_stage

PROGRESS_TOPIC = "fpgs-flow-progress"


@dataclass
class TaskSpec:
    """Everything a worker needs; picklable and independent of the client."""

    task_id: str
    stage: str
    stage_type: str
    plugins: list[str]
    base: str  # pipeline folder (plugins import from there)
    params: dict[str, Any]
    partition: dict[str, str]
    inputs: dict[str, Any]
    key: str
    identity: dict[str, Any]
    artifact_dir: str
    outputs: list[str]
    dataset: dict[str, Any] | None
    partition_files: dict[str, list[str]] = field(default_factory=dict)
    num_threads: int = 1
    #: take the cores / the busy local workers at start instead (RunOptions.share_threads)
    share_threads: bool = False
    force: bool = False
    #: the run's workspace-lock token: commit only while the run holds the
    #: workspace (an orphan of a dead client must not write into a later run's)
    fence: str | None = None
    #: input name -> {"ref", "output", "outputs": {name: kind}} of its
    #: upstream (how ctx.load resolves it; not part of the key)
    sources: dict[str, dict[str, Any]] = field(default_factory=dict)
    #: {"url", "options"} of an object-store workspace (engine/remote_task.py);
    #: None for a workspace on a (shared) disk
    storage: dict[str, Any] | None = None
    #: the client's files this task reads, shipped through that store (engine/shipping.py)
    shipped: dict[str, Any] | None = None


def _emit_progress(task_id: str, fraction: float, message: str) -> None:
    try:
        from distributed import get_worker

        get_worker().log_event(PROGRESS_TOPIC, {"task": task_id, "fraction": fraction, "message": message})
    except (ImportError, ValueError):  # not on a dask worker
        pass


def process_usage() -> dict[str, float]:
    """This process's CPU seconds (user, system) and page faults so far; a
    task's are the difference over its run (a worker runs one task at a time,
    so the process's count is the task's, its idle dask threads aside)."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return {"user_s": r.ru_utime, "system_s": r.ru_stime, "minor_faults": r.ru_minflt, "major_faults": r.ru_majflt}


def usage_since(before: dict[str, float]) -> dict[str, float]:
    now = process_usage()
    return {k: round(now[k] - before[k], 3) if k.endswith("_s") else int(now[k] - before[k]) for k in now}


def _artifact_of(path: Path, root: Path) -> Path | None:
    """The artifact folder (``<root>/<stage>/<partition>/<key>``) holding
    ``path``, or None for a path outside the store."""
    try:
        parts = path.relative_to(root).parts
    except ValueError:
        return None
    return root.joinpath(*parts[:3]) if len(parts) >= 3 else None


def input_problem(artifact: Path) -> str | None:
    """Whether an input artifact's files still are the ones its ``_meta.json``
    recorded, as a phrase naming the first that is not; None when they are.
    A file whose (size, mtime, inode, ctime) are as recorded is taken as
    unchanged (the memo of docs/reliability.md 'Cache validity'); any other
    is hashed. An artifact that recorded no per-file digests passes."""
    meta = ArtifactStore.read_meta(artifact)
    files = (meta or {}).get("outputs_files")
    if not isinstance(files, dict):
        return None
    stats = meta.get("outputs_stat") or {}
    present = set(artifact_files(artifact))
    for rel in sorted(present | set(files)):
        if rel not in files:
            return f"{artifact / rel} is not one of its files (added after it was built)"
        if rel not in present:
            return f"{artifact / rel} is missing"
        try:
            st = (artifact / rel).stat()
            if stats.get(rel) == file_identity(st):
                continue
            if file_sha256(artifact / rel) != files[rel]:
                return f"{artifact / rel} no longer matches its recorded digest"
        except OSError as exc:
            return f"{artifact / rel} is unreadable ({exc.strerror or exc})"
    return None


def check_inputs(spec: TaskSpec, root: Path) -> None:
    """Refuse to consume an input artifact whose files changed since it was
    built (a result computed from it would be stored under a key that names
    the intact input): a StageError naming the file, so that ``resume``
    (which re-hashes cached artifacts) rebuilds the input, then this task."""
    seen: set[Path] = set()
    for name, v in sorted(spec.inputs.items()):
        for p in (v.values() if isinstance(v, dict) else [v]):
            artifact = _artifact_of(Path(p), root)
            if artifact is None or artifact in seen:
                continue
            seen.add(artifact)
            problem = input_problem(artifact)
            if problem is not None:
                raise StageError(f"input {name!r}: {problem}; `fpgs-flow resume` rebuilds it")


def run_into(spec: TaskSpec, st: Any, tmp: Path, workspace: Path) -> dict[str, Any]:
    """Run the stage of ``spec`` into the empty folder ``tmp``; the
    artifact's metadata (written last into ``tmp``: its presence marks the
    folder complete). ``workspace``: where recorded paths are relative to."""
    threads = spec.num_threads
    if spec.share_threads:  # a task alone on the machine gets every core, two share them
        from .cluster import TorchThreads, busy_local_workers, share_of_cores

        threads = share_of_cores(busy_local_workers())
        TorchThreads.set_threads(threads, numba_too=True)
    params = st.params_model.model_validate(spec.params)
    inputs = {
        k: ({lk: Path(lv) for lk, lv in v.items()} if isinstance(v, dict) else Path(v))
        for k, v in spec.inputs.items()
    }
    ctx = StageContext(
        stage_name=spec.stage,
        params=params,
        inputs=inputs,
        out_dir=tmp,
        partition=dict(spec.partition),
        dataset=spec.dataset,
        partition_files={k: [Path(p) for p in v] for k, v in spec.partition_files.items()},
        # the facts are in the identity (so in the key) of a stage that reads them
        upstream_meta=spec.identity.get("upstream_meta", {}),
        pipeline_file=spec.identity.get("pipeline_file"),
        input_kinds=dict(st.input_kinds),
        sources={k: InputSource(**{**v, "optional": tuple(v.get("optional", ()))}) for k, v in spec.sources.items()},
        output_kinds=dict(st.output_kinds),
        num_threads=threads,
        # paths outside the workspace are recorded against the project, as the key names them
        paths=RecordedPaths(project=Path(spec.base), workspace=workspace),
        log=logging.getLogger(f"fpgs_flow.stage.{spec.stage}"),
        _progress=lambda f, m: _emit_progress(spec.task_id, f, m),
    )
    started, usage = time.time(), process_usage()
    with PeakRSS() as memory:
        if readtrace.ENABLED:  # the input-closure check of the tests (--workers 0)
            with readtrace.tracing(spec, tmp):
                run_stage(st.func, ctx)
        else:
            run_stage(st.func, ctx)
    finished, usage = time.time(), usage_since(usage)
    missing = [o for o in st.outputs if o not in st.optional_outputs and not (tmp / o).exists()]
    if missing:
        raise StageError(f"stage {spec.stage!r} did not write its declared output(s): {', '.join(missing)}")
    files = file_digests(tmp)  # per file, so `fpgs-flow verify` can name the one that changed
    # what each file's stat was when hashed: a consumer checks its inputs
    # against these without re-reading them (see input_problem)
    stats = {rel: file_identity((tmp / rel).stat()) for rel in files}
    meta = {
        "key": spec.key,
        "stage": spec.stage,
        "stage_type": spec.stage_type,
        "partition": spec.partition,
        "identity": spec.identity,
        "outputs": list(st.outputs),
        "outputs_digest": digest_of_files(files),
        "outputs_files": files,
        "outputs_stat": stats,
        "published": ctx._published,
        "record": ctx._extra_meta,
        "started": started,
        "finished": finished,
        "seconds": round(finished - started, 4),
        # CPU and page faults of the stage (not part of any key): docs/engine.md "Kernel time"
        "usage": usage,
        # this process's resident memory over the stage (not part of any key): engine/memory.py
        "memory": memory.as_dict(),
        "host": socket.gethostname(),
        "pid": os.getpid(),
    }
    write_meta_last(tmp, meta)
    return meta


def execute_task(spec: TaskSpec, *upstream: Any) -> dict[str, Any]:
    """Run one stage partition into a temporary folder, then rename it into
    place. ``upstream`` only orders the task after its dependencies."""
    from .discovery import load_stage_types
    from .worker_paths import localize

    spec = localize(spec)  # a worker that mounts the workspace elsewhere
    types = load_stage_types(spec.plugins, Path(spec.base))
    st = types[spec.stage_type]
    if spec.storage is not None:  # an object-store workspace: nothing of it is on this machine's disk
        from .remote_task import execute_remote_task

        return execute_remote_task(spec, st, run_into)
    final = Path(spec.artifact_dir)
    store = ArtifactStore(final.parents[3])
    if not spec.force:
        meta = store.valid(spec.stage, final.parent.name, spec.key)
        if meta is not None:  # done meanwhile (a retried or duplicated task)
            return {"task": spec.task_id, "status": "cached", "published": meta.get("published", {}), "seconds": 0.0}

    run_before_task(spec)  # a plugin's task hooks (engine/hooks.py)
    check_inputs(spec, store.root)

    tmp = final.parent / f".tmp-{spec.key[:12]}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir(parents=True)
    try:
        meta = run_into(spec, st, tmp, store.workspace)
        if spec.fence is not None and not holds(store.workspace, spec.fence):
            raise StageError(
                f"run {spec.fence} no longer holds the workspace {store.workspace}; result discarded"
            )
        commit(tmp, final, replace=spec.force)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        with_path(exc, final)  # a full disk's write errors name no file: name the artifact
        raise
    return {"task": spec.task_id, "status": "executed", "published": meta["published"], "seconds": meta["seconds"],
            "usage": meta["usage"], "memory": meta["memory"]}
