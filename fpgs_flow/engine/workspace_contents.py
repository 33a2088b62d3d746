"""What the workspace holds for a pipeline: one row per stage partition."""

from __future__ import annotations

import contextlib
import os
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from .artifacts import META_FILE, ArtifactStore
from .config import Pipeline, PipelineError
from .lock import WORKSPACE_MARKER, has_workspace_marker
from .plan import Planner
from .runrecord import latest_record
from .task_states import RowState, TaskStatus


@dataclass
class StatusRow:
    stage: str
    partition: str
    state: RowState
    seconds: float | None = None
    key: str | None = None
    detail: str = ""
    #: bytes the task moved through an object-store workspace ({"uploaded_bytes", "downloaded_bytes"})
    transfer: dict[str, int] | None = None
    #: the task's peak resident memory when it was built (engine/memory.py); None before it recorded one
    peak_rss_bytes: int | None = None

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def pipeline_status(p: Pipeline) -> list[StatusRow]:
    """done: built by the latest run; cached: built earlier and still valid;
    failed: the latest run failed it (the error is the detail); missing:
    never built, stale or skipped; waiting: partitions unknown yet.
    Writes nothing into the workspace."""
    planner = Planner(p, read_only=True)
    last = latest_record(p.remote or p.workspace) or {"tasks": {}}
    rows: list[StatusRow] = []
    for s in p.stages:
        if not planner.can_expand(s):
            entry = last["tasks"].get(f"{s.name}[*]", {})
            detail = entry.get("error") or "partitions known once " + ", ".join(planner.waiting_on(s)) + " has run"
            rows.append(StatusRow(s.name, "*", RowState.WAITING, detail=detail))
            continue
        for t in planner.expand(s):
            entry = last["tasks"].get(t.id, {})
            if t.cached:
                built_now = entry.get("status") == TaskStatus.EXECUTED and entry.get("key") == t.key
                state = RowState.DONE if built_now else RowState.CACHED
                rows.append(StatusRow(s.name, t.label, state, t.cached_meta.get("seconds"), t.key,
                                      transfer=t.cached_meta.get("transfer"),
                                      peak_rss_bytes=(t.cached_meta.get("memory") or {}).get("peak_rss_bytes")))
            elif entry.get("status") == TaskStatus.FAILED and entry.get("key") == t.key:
                rows.append(StatusRow(s.name, t.label, RowState.FAILED, None, t.key, entry.get("error", "")))
            else:
                why = entry.get("error") if entry.get("status") == TaskStatus.SKIPPED else t.reason
                rows.append(StatusRow(s.name, t.label, RowState.MISSING, None, t.key, why or ""))
    return rows


@dataclass
class CleanResult:
    """What ``clean`` did: folders removed, and entries it left because
    fpgs-flow did not write them (path, why), which it only reports."""

    removed: int = 0
    kept: list[tuple[Path, str]] = field(default_factory=list)
    #: objects of an object-store workspace's ``inputs/`` deleted (``--all`` only)
    inputs_removed: int = 0


def clean_workspace(p: Pipeline, everything: bool = False) -> CleanResult:
    """Delete artifacts the current pipeline does not use (older keys,
    removed stages, temporary folders); with ``everything``, all of them.
    Call under the workspace lock. Deletes only in a folder that carries the
    workspace marker (one that fpgs-flow made or adopted; anything else is a
    PipelineError), and there only what fpgs-flow wrote: an artifact folder
    whose ``_meta.json`` names its key and that holds no file its meta does
    not list, or a run's ``.tmp-`` / ``.old-`` folder. Anything else under
    ``artifacts/`` is kept and reported."""
    res = CleanResult()
    if p.remote is not None:
        return _clean_remote(p, everything)
    if not p.workspace.is_dir():
        return res
    require_marked_workspace(p.workspace)
    planner = Planner(p)
    root = planner.store.root
    if not root.is_dir():
        return res
    res.removed = planner.store.remove_incomplete()
    keep: dict[str, set[str]] = {}
    unknown_stages: set[str] = set()
    if not everything:
        for s in p.stages:
            if planner.can_expand(s):
                keep[s.name] = {str(t.artifact_dir) for t in planner.expand(s)}
            else:
                unknown_stages.add(s.name)  # partitions unknown: keep what is there
    for stage_dir in sorted(root.iterdir()):
        if stage_dir.name in unknown_stages and stage_dir.is_dir():
            continue
        if stage_dir.is_symlink() or not stage_dir.is_dir():
            res.kept.append((stage_dir, "not a stage folder of fpgs-flow's"))
            continue
        for part in sorted(stage_dir.iterdir()):
            if part.is_symlink() or not part.is_dir():
                res.kept.append((part, "not a partition folder of fpgs-flow's"))
                continue
            for art in sorted(part.iterdir()):
                if str(art) in keep.get(stage_dir.name, ()):
                    continue
                why = _not_an_artifact(art)
                if why:
                    res.kept.append((art, why))
                    continue
                # out of sight whole first: a folder that cannot be renamed away
                # (permissions, an immutable parent) is kept intact, never half deleted
                gone = art.with_name(f".old-clean-{os.getpid()}-{art.name}")
                try:
                    os.replace(art, gone)
                except OSError as exc:
                    res.kept.append((art, f"could not be removed: {exc.strerror or exc}"))
                    continue
                shutil.rmtree(gone, ignore_errors=True)  # what is left is an .old- folder: removed by the next run
                res.removed += 1
            _remove_if_empty(part)
        _remove_if_empty(stage_dir)
    if everything:
        _remove_if_empty(root)
    return res


def _clean_remote(p: Pipeline, everything: bool) -> CleanResult:
    """:func:`clean_workspace` on an object store: one listing of the
    artifacts; an unused one loses its commit record first, then its
    objects. Objects outside the layout are kept and reported. With
    ``everything``, the shipped client files (``inputs/``) go too."""
    from . import objectstore as obj
    from .remote_artifacts import ATTEMPT_PREFIX

    assert p.remote is not None
    if obj.read_json(p.remote / WORKSPACE_MARKER) is None:
        raise PipelineError(f"workspace {p.remote.url} has no {WORKSPACE_MARKER} marker, so clean deletes nothing there")
    planner = Planner(p)
    res = CleanResult(removed=planner.store.remove_incomplete())
    keep: dict[str, set[str]] = {}
    for s in p.stages if not everything else ():
        if not planner.can_expand(s):
            keep[s.name] = {"*"}  # partitions unknown: keep what is there
        else:
            keep[s.name] = {t.artifact_dir.url for t in planner.expand(s)}
    root = planner.store.root
    base = root.path.rstrip("/")
    try:
        names = root.fs().find(base)
    except Exception as exc:
        raise obj.store_failure(root, exc) from None
    artifacts: set[str] = set()
    for name in names:
        parts = name[len(base) + 1:].split("/")
        if len(parts) >= 4 and (parts[3] == META_FILE or parts[3].startswith(ATTEMPT_PREFIX)):
            artifacts.add("/".join(parts[:3]))
        else:
            res.kept.append((Path(name), "not an object of an fpgs-flow artifact"))
    for rel in sorted(artifacts):
        stage = rel.split("/", 1)[0]
        art = root.child(rel)
        if "*" in keep.get(stage, set()) or art.url in keep.get(stage, set()):
            continue
        planner.store.set_aside(art)
        res.removed += 1
    if everything:  # the client files shipped for tasks: the next run sends what it needs again
        from .shipping import empty_inputs

        res.inputs_removed = empty_inputs(p.remote)
    return res


def _not_an_artifact(art: Path) -> str | None:
    """Why ``art`` is not an artifact folder fpgs-flow wrote (so ``clean``
    keeps it), or None."""
    if art.is_symlink() or not art.is_dir():
        return "not an artifact folder"
    meta = ArtifactStore.read_meta(art)
    if not isinstance(meta, dict) or meta.get("key") != art.name:
        return f"no {META_FILE} of fpgs-flow's naming it"
    listed = meta.get("outputs_files")
    if isinstance(listed, dict):  # artifacts from before per-file digests list none
        for dirpath, _dirs, files in os.walk(art):
            for fn in sorted(files):
                rel = (Path(dirpath) / fn).relative_to(art).as_posix()
                if rel != META_FILE and rel not in listed:
                    return f"holds {rel}, which fpgs-flow did not write"
    return None


def _remove_if_empty(folder: Path) -> None:
    with contextlib.suppress(OSError):
        if folder.is_dir() and not folder.is_symlink() and not any(folder.iterdir()):
            folder.rmdir()


def require_marked_workspace(workspace: Path) -> None:
    """Refuse to delete in a folder fpgs-flow did not make: one without the
    workspace marker (a workspace from before the marker gets it on its next run)."""
    if not has_workspace_marker(workspace):
        raise PipelineError(
            f"workspace {workspace} has no {WORKSPACE_MARKER} marker, so clean deletes nothing there;"
            " if it is this pipeline's workspace, run `fpgs-flow run` once (it adds the marker)"
        )
