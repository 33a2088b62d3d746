"""A task of an object-store workspace, on a worker that shares no folder
with the client: fetch the input artifacts into the worker's own cache, run
the stage into local scratch space, upload the result as one attempt and
commit it (engine/remote_artifacts.py)."""

from __future__ import annotations

import dataclasses
import hashlib
import os
import shutil
import tempfile
import uuid
from pathlib import Path
from collections.abc import Callable
from typing import Any

from fpgs_flow.recorded_paths import aliased

from .hooks import run_before_task
from .objectstore import Location
from .remote_artifacts import RemoteArtifactStore, fetch_inputs
from .remote_lock import holds
from .shipping import receive
from .worker_cache import Leases, cache_budget, trim_after_task
from .worker_paths import map_paths
from .stage import StageError

#: where a process keeps the artifacts it fetched and its scratch folders
CACHE_ENV = "FPGS_FLOW_CACHE"


def worker_cache() -> Path:
    """This process's cache folder: ``FPGS_FLOW_CACHE``, else the dask
    worker's own local directory, else a folder under the system's temp."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    try:
        from distributed import get_worker

        return Path(get_worker().local_directory) / "fpgs-flow-cache"
    except (ImportError, ValueError):
        return Path(tempfile.gettempdir()) / f"fpgs-flow-cache-{os.getuid()}"


def execute_remote_task(spec: Any, st: Any, run_into: Callable[..., dict[str, Any]]) -> dict[str, Any]:
    """:func:`.task.execute_task` for a spec whose ``storage`` names an
    object-store workspace; ``run_into`` is :func:`.task.run_into` (passed
    in: the task module imports this one)."""
    workspace = Location(spec.storage["url"], spec.storage.get("options") or {})
    store = RemoteArtifactStore(workspace)
    artifact = Location(spec.artifact_dir, workspace.options)
    if not spec.force:
        meta = store.read_meta(artifact)
        if meta is not None and meta.get("key") == spec.key:  # done meanwhile (a retried or duplicated task)
            return {"task": spec.task_id, "status": "cached", "published": meta.get("published", {}), "seconds": 0.0}
    run_before_task(spec)
    cache = worker_cache()
    cache_budget()  # a bad FPGS_FLOW_CACHE_MAX_BYTES fails the task before it fetches anything
    leases = Leases()  # every cache entry this task uses, held until it has committed and trimmed the cache
    try:
        res = _fetch_run_commit(spec, st, run_into, workspace, store, artifact, cache, leases)
    finally:
        try:
            evicted = trim_after_task(cache)  # a failed task trims too
        finally:
            leases.release()
    if evicted:  # the run record's (the commit record was written before)
        res["transfer"].update(evicted)
    return res


def _fetch_run_commit(spec: Any, st: Any, run_into: Callable[..., dict[str, Any]], workspace: Location,
                      store: RemoteArtifactStore, artifact: Location, cache: Path, leases: Leases) -> dict[str, Any]:
    pairs: list[tuple[str, str]] = []
    if spec.shipped:  # the client's dataset folder and partition files, laid out in this worker's cache
        pairs = sorted(receive(spec.shipped, workspace, cache, leases), key=lambda p: -len(p[0]))
        spec = dataclasses.replace(spec, dataset=map_paths(spec.dataset, pairs),
                                   partition_files=map_paths(spec.partition_files, pairs))
    # this worker's mirror of the workspace: inputs and the task's scratch folder where they are on disk
    mirror = cache / "workspaces" / hashlib.sha256(workspace.url.encode()).hexdigest()[:16]
    inputs, downloaded = fetch_inputs(spec.inputs, store.root, mirror, leases)
    label = spec.artifact_dir.rstrip("/").rsplit("/", 2)[1]
    tmp = mirror / "artifacts" / spec.stage / label / f".tmp-{spec.key[:12]}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir(parents=True)
    try:
        with aliased(pairs):  # paths are recorded as the client names them
            meta = run_into(dataclasses.replace(spec, inputs=inputs), st, tmp, mirror)
        meta["transfer"] = {"downloaded_bytes": downloaded}
        if spec.fence is not None and not holds(workspace, spec.fence):
            raise StageError(f"run {spec.fence} no longer holds the workspace {workspace.url}; result discarded")
        committed, uploaded = store.commit(artifact, tmp, meta, replace=spec.force)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    status = "executed" if committed else "cached"
    return {"task": spec.task_id, "status": status, "published": meta["published"], "seconds": meta["seconds"],
            "usage": meta.get("usage"), "memory": meta.get("memory"),
            "transfer": {"downloaded_bytes": downloaded, "uploaded_bytes": uploaded}}
