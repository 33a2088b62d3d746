"""What the workspace holds for a pipeline: one row per stage partition."""

from __future__ import annotations

import shutil
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from .config import Pipeline, PipelineError
from .lock import WORKSPACE_MARKER, has_workspace_marker
from .plan import Planner
from .runrecord import latest_record
from .states import RowState, TaskStatus


@dataclass
class StatusRow:
    stage: str
    partition: str
    state: RowState
    seconds: float | None = None
    key: str | None = None
    detail: str = ""

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def pipeline_status(p: Pipeline) -> list[StatusRow]:
    """done: built by the latest run; cached: built earlier and still valid;
    failed: the latest run failed it (the error is the detail); missing:
    never built, stale or skipped; waiting: partitions unknown yet.
    Writes nothing into the workspace."""
    planner = Planner(p, read_only=True)
    last = latest_record(p.workspace) or {"tasks": {}}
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
                rows.append(StatusRow(s.name, t.label, state, t.cached_meta.get("seconds"), t.key))
            elif entry.get("status") == TaskStatus.FAILED and entry.get("key") == t.key:
                rows.append(StatusRow(s.name, t.label, RowState.FAILED, None, t.key, entry.get("error", "")))
            else:
                why = entry.get("error") if entry.get("status") == TaskStatus.SKIPPED else t.reason
                rows.append(StatusRow(s.name, t.label, RowState.MISSING, None, t.key, why or ""))
    return rows


def clean_workspace(p: Pipeline, everything: bool = False) -> int:
    """Delete artifacts the current pipeline does not use (older keys,
    removed stages, temporary folders); with ``everything``, all of them.
    Returns the number of folders removed. Call under the workspace lock.
    Deletes only in a folder that carries the workspace marker (one that
    fpgs-flow made or adopted); anything else is a PipelineError."""
    if not p.workspace.is_dir():
        return 0
    require_marked_workspace(p.workspace)
    planner = Planner(p)
    root = planner.store.root
    if not root.is_dir():
        return 0
    if everything:
        n = sum(1 for _ in root.glob("*/*/*"))
        shutil.rmtree(root)
        return n
    removed = planner.store.remove_incomplete()
    keep: dict[str, set[str]] = {}
    unknown_stages: set[str] = set()
    for s in p.stages:
        if planner.can_expand(s):
            keep[s.name] = {str(t.artifact_dir) for t in planner.expand(s)}
        else:
            unknown_stages.add(s.name)  # partitions unknown: keep what is there
    for stage_dir in root.iterdir():
        if stage_dir.name in unknown_stages:
            continue
        for art in stage_dir.glob("*/*"):
            if str(art) not in keep.get(stage_dir.name, set()):
                shutil.rmtree(art, ignore_errors=True)
                removed += 1
        for part in stage_dir.iterdir():
            if part.is_dir() and not any(part.iterdir()):
                part.rmdir()
        if not any(stage_dir.iterdir()):
            stage_dir.rmdir()
    return removed


def require_marked_workspace(workspace: Path) -> None:
    """Refuse to delete in a folder fpgs-flow did not make: one without the
    workspace marker (a workspace from before the marker gets it on its next run)."""
    if not has_workspace_marker(workspace):
        raise PipelineError(
            f"workspace {workspace} has no {WORKSPACE_MARKER} marker, so clean deletes nothing there;"
            " if it is this pipeline's workspace, run `fpgs-flow run` once (it adds the marker)"
        )
