"""Checks that CLI commands run before they write: a command replaces only
what fpgs-flow wrote (or an empty folder) unless ``--overwrite`` is given,
so a mistyped ``--out`` never deletes or clobbers a user's files."""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable, Iterable
from pathlib import Path

import typer

from .errors import fail  # one line on stderr, exit code 2: nothing was written

OVERWRITE = typer.Option(False, "--overwrite", help="replace existing output files/folders even if fpgs-flow did not write them")


def _empty_dir(path: Path) -> bool:
    return path.is_dir() and not path.is_symlink() and not any(path.iterdir())


def check_folder(out: Path, overwrite: bool, ours: Callable[[Path], bool], what: str) -> None:
    """``out`` is a folder the command writes into: it may be new, empty, or
    ``ours`` (what this command wrote before, e.g. a Gaussian store);
    anything else is refused unless ``overwrite``."""
    if overwrite or not (out.exists() or out.is_symlink()) or _empty_dir(out) or (out.is_dir() and ours(out)):
        return
    fail(f"{out} exists and is not {what}; refusing to write over it (--overwrite forces it)")


def check_files(paths: Iterable[Path | None], overwrite: bool) -> None:
    """Files the command writes: an existing one is replaced only with
    ``overwrite``; a folder in its place is never replaced."""
    for p in paths:
        if p is None:
            continue
        if p.is_dir() and not p.is_symlink():
            fail(f"{p} is a folder; give a file name")
        if (p.exists() or p.is_symlink()) and not overwrite:
            fail(f"{p} already exists; refusing to replace it (--overwrite replaces it)")


def check_entries(out: Path, names: Iterable[str], overwrite: bool,
                  ours: Callable[[Path], bool] = lambda p: False) -> None:
    """Entries of folder ``out`` that the command writes (files or
    sub-folders): existing ones that are not ``ours`` need ``overwrite``.
    Other files in ``out`` are never touched."""
    if overwrite:
        return
    for name in names:
        p = out / name
        if (p.exists() or p.is_symlink()) and not _empty_dir(p) and not ours(p):
            fail(f"{p} already exists; refusing to replace it (--overwrite replaces it)")


def replace_with(out: Path, write: Callable[[Path], object]) -> object:
    """Write ``out`` with ``write(path)``. When ``out`` already holds
    something, write a fresh sibling and swap it into place, so that a
    failed write leaves the old ``out`` untouched."""
    if not (out.exists() or out.is_symlink()) or _empty_dir(out):
        return write(out)  # nothing to keep: errors then name the real path
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    _remove(tmp)
    try:
        result = write(tmp)
    except BaseException:
        _remove(tmp)
        raise
    _remove(out)
    os.replace(tmp, out)
    return result


def _remove(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p)
    elif p.exists() or p.is_symlink():
        p.unlink()


def has_json(name: str, key: str) -> Callable[[Path], bool]:
    """``ours`` for a folder that fpgs-flow marks with ``name`` holding ``key``
    (a manifest's dataset.json, a synthetic dataset's scene.json...)."""

    def check(folder: Path) -> bool:
        try:
            info = json.loads((folder / name).read_text())
        except (OSError, ValueError):
            return False
        return isinstance(info, dict) and key in info

    return check
