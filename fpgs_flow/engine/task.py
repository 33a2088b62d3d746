"""What runs on a dask worker: one stage partition, written atomically."""

from __future__ import annotations

import logging
import os
import shutil
import socket
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fpgs_flow.oserrors import with_path

from .artifacts import ArtifactStore, commit, write_meta_last
from .hashing import digest_of_files, file_digests
from .lock import holds
from .stage import InputSource, StageContext, StageError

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
    inject_failure: bool = False
    #: the run's workspace-lock token: commit only while the run holds the
    #: workspace (an orphan of a dead client must not write into a later run's)
    fence: str | None = None
    #: input name -> {"ref", "output", "outputs": {name: kind}} of its
    #: upstream (how ctx.load resolves it; not part of the key)
    sources: dict[str, dict[str, Any]] = field(default_factory=dict)


def _emit_progress(task_id: str, fraction: float, message: str) -> None:
    try:
        from distributed import get_worker

        get_worker().log_event(PROGRESS_TOPIC, {"task": task_id, "fraction": fraction, "message": message})
    except (ImportError, ValueError):  # not on a dask worker
        pass


def execute_task(spec: TaskSpec, *upstream: Any) -> dict[str, Any]:
    """Run one stage partition into a temporary folder, then rename it into
    place. ``upstream`` only orders the task after its dependencies."""
    from .discovery import load_stage_types
    from .pathmap import localize

    spec = localize(spec)  # a worker that mounts the workspace elsewhere
    types = load_stage_types(spec.plugins, Path(spec.base))
    st = types[spec.stage_type]
    final = Path(spec.artifact_dir)
    store = ArtifactStore(final.parents[3])
    if not spec.force:
        meta = store.valid(spec.stage, final.parent.name, spec.key)
        if meta is not None:  # done meanwhile (a retried or duplicated task)
            return {"task": spec.task_id, "status": "cached", "published": meta.get("published", {}), "seconds": 0.0}

    if spec.inject_failure:
        raise StageError(f"injected failure in {spec.task_id} (FPGS_FLOW_FAIL)")

    threads = spec.num_threads
    if spec.share_threads:  # a task alone on the machine gets every core, two share them
        from .cluster import TorchThreads, busy_local_workers, share_of_cores

        threads = share_of_cores(busy_local_workers())
        TorchThreads.set_threads(threads, numba_too=True)
    tmp = final.parent / f".tmp-{spec.key[:12]}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir(parents=True)
    try:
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
            sources={k: InputSource(**v) for k, v in spec.sources.items()},
            num_threads=threads,
            log=logging.getLogger(f"fpgs_flow.stage.{spec.stage}"),
            _progress=lambda f, m: _emit_progress(spec.task_id, f, m),
        )
        started = time.time()
        st.func(ctx)
        finished = time.time()
        missing = [o for o in st.outputs if not (tmp / o).exists()]
        if missing:
            raise StageError(f"stage {spec.stage!r} did not write its declared output(s): {', '.join(missing)}")
        files = file_digests(tmp)  # per file, so `fpgs-flow verify` can name the one that changed
        meta = {
            "key": spec.key,
            "stage": spec.stage,
            "stage_type": spec.stage_type,
            "partition": spec.partition,
            "identity": spec.identity,
            "outputs": list(st.outputs),
            "outputs_digest": digest_of_files(files),
            "outputs_files": files,
            "published": ctx._published,
            "record": ctx._extra_meta,
            "started": started,
            "finished": finished,
            "seconds": round(finished - started, 4),
            "host": socket.gethostname(),
            "pid": os.getpid(),
        }
        write_meta_last(tmp, meta)
        if spec.fence is not None and not holds(store.workspace, spec.fence):
            raise StageError(
                f"run {spec.fence} no longer holds the workspace {store.workspace}; result discarded"
            )
        commit(tmp, final, replace=spec.force)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        with_path(exc, final)  # a full disk's write errors name no file: name the artifact
        raise
    return {"task": spec.task_id, "status": "executed", "published": meta["published"], "seconds": meta["seconds"]}
