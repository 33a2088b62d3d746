"""Paths that artifacts record, written so that a workspace stays valid when
its project is copied or moved, or mounted elsewhere by cluster workers.

An artifact never records an absolute path of the machine that wrote it: a
path is written relative to a folder the reader knows (the artifact folder
holding the file, a dataset root) and resolved against it when read. Files
written before this rule hold absolute paths; they are still read as they are.
"""

from __future__ import annotations

import os
from pathlib import Path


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


def resolve_recorded(recorded: str | Path, base: str | Path) -> Path:
    """A recorded path made absolute: a relative one against ``base`` (where
    it was recorded from), an absolute one (an older artifact) as it is."""
    p = Path(recorded)
    return p if p.is_absolute() else (Path(base).resolve() / p).resolve()


def is_inside(recorded: str | Path) -> bool:
    """Whether a relative recorded path stays inside the folder it is relative
    to (``undistorted``, not ``../dataset`` nor an absolute path)."""
    p = Path(recorded)
    return not p.is_absolute() and ".." not in p.parts


def rebased(recorded: str | Path, old_base: str | Path, new_base: str | Path) -> str:
    """A path recorded relative to ``old_base``, re-expressed relative to
    ``new_base`` (for a fact copied into a file that lives elsewhere)."""
    return relative_path(resolve_recorded(recorded, old_base), new_base)
