"""Paths that artifacts record, written so that a workspace stays valid when
its project is copied or moved, or mounted elsewhere by cluster workers.

An artifact never records an absolute path of the machine that wrote it: a
path is written relative to a folder the reader knows and resolved against it
when read. Which folder follows the cache key, so that one key names one set
of bytes wherever the workspace sits: a path inside the workspace (another
artifact, the artifact's own files) is relative to the artifact folder, which
moves with it; a path outside it (a dataset, a style image) is relative to the
project folder, the pipeline file's, against which the key names those files.
That form is written ``project:REL`` (:class:`RecordedPaths`). Files written
before this rule hold absolute paths, or paths relative to the artifact
folder; they are still read as they are.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

#: the prefix of a path recorded relative to the project folder
PROJECT = "project:"


def logical_path(path: str | Path) -> Path:
    """``path`` made absolute and normalised without following symbolic links:
    a dataset root published as a link into a workspace keeps the name it is
    known by (its files, keys and recorded paths do not depend on where the
    link points)."""
    return Path(os.path.normpath(os.path.abspath(path)))


def relative_path(path: str | Path, base: str | Path) -> str:
    """``path`` relative to the folder ``base``, in POSIX form
    (``../datasets/city``, ``undistorted``). ``base`` is resolved (a ``..``
    from a resolved folder is its real parent, so the result always leads to
    ``path``); ``path`` keeps its symbolic links (:func:`logical_path`). A path
    on another drive, which has no relative form, stays absolute."""
    target, start = logical_path(path), Path(base).resolve()
    try:
        return Path(os.path.relpath(target, start)).as_posix()
    except ValueError:  # Windows: another drive
        return target.as_posix()


#: (the client's prefix, this process's) of the folders a task reads at
#: another place than the client (files shipped to a worker of an
#: object-store workspace): paths are recorded as the client names them and
#: resolved to where they are here, so artifacts do not depend on the worker
_ALIASES: list[tuple[str, str]] = []


@contextlib.contextmanager
def aliased(pairs: list[tuple[str, str]]) -> Iterator[None]:
    """Within this block, :class:`RecordedPaths` and :func:`resolve_recorded`
    translate by ``pairs`` (client prefix, local prefix)."""
    saved = list(_ALIASES)
    _ALIASES[:] = sorted(pairs, key=lambda p: -len(p[1]))
    try:
        yield
    finally:
        _ALIASES[:] = saved


def _translate(path: str, src: int) -> str:
    for pair in sorted(_ALIASES, key=lambda p: -len(p[src])):
        prefix = pair[src]
        if path == prefix or path.startswith(prefix.rstrip("/") + "/"):
            return pair[1 - src] + path[len(prefix):]
    return path


def resolve_recorded(recorded: str | Path, base: str | Path, project: str | Path | None = None) -> Path:
    """A recorded path made absolute: ``project:REL`` against the project
    folder (``project``; the current folder when the reader does not know it,
    as for a command given an artifact's path), another relative one against
    ``base`` (where it was recorded from), an absolute one (an older artifact)
    as it is. The inverse of :func:`relative_path`: the folder is resolved,
    the path below it is not (a link in it keeps its name, so recording the
    result again gives the same bytes as on a machine with a real folder there)."""
    text = str(recorded)
    if text.startswith(PROJECT):
        found = logical_path(Path(project if project is not None else ".").resolve() / text[len(PROJECT):])
        return Path(_translate(str(found), 0)) if _ALIASES else found
    p = Path(recorded)
    return p if p.is_absolute() else logical_path(Path(base).resolve() / p)


def _under(path: Path, folder: Path) -> bool:
    return path == folder or folder in path.parents


@dataclass(frozen=True)
class RecordedPaths:
    """How a task records a path: against its artifact folder when the path
    lies in the ``workspace``, else against the ``project`` folder (as
    ``project:REL``). Without a project (a stage called by hand, a CLI
    command) every path is relative to the folder holding the record."""

    project: Path | None = None
    workspace: Path | None = None

    def record(self, path: str | Path, folder: str | Path) -> str:
        if self.project is None or self.workspace is None or self.inside_workspace(path):
            return relative_path(path, folder)
        if _ALIASES:  # a shipped file: named as on the client
            path = _translate(str(logical_path(path)), 1)
        return PROJECT + relative_path(path, self.project)

    def inside_workspace(self, path: str | Path) -> bool:
        """Whether ``path`` (by its name, or where its links lead) is in the workspace."""
        ws = Path(self.workspace or "/nonexistent")
        return _under(logical_path(path), logical_path(ws)) or _under(Path(path).resolve(), ws.resolve())


def is_inside(recorded: str | Path) -> bool:
    """Whether a relative recorded path stays inside the folder it is relative
    to (``undistorted``, not ``../dataset``, ``project:ds`` nor an absolute path)."""
    p = Path(recorded)
    return not str(recorded).startswith(PROJECT) and not p.is_absolute() and ".." not in p.parts


def rebased(recorded: str | Path, old_base: str | Path, new_base: str | Path) -> str:
    """A path recorded relative to ``old_base``, re-expressed relative to
    ``new_base`` (for a fact copied into a file that lives elsewhere); one
    recorded against the project folder stays as it is."""
    if str(recorded).startswith(PROJECT):
        return str(recorded)
    return relative_path(resolve_recorded(recorded, old_base), new_base)
