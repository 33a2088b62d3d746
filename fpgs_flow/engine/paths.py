"""Where a pipeline may write: its workspace (which ``clean`` deletes under)
and its ``publish:`` destinations."""

from __future__ import annotations

import os
from pathlib import Path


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
