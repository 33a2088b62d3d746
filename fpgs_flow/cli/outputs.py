"""Checks that CLI commands run before they write: a command replaces only
what fpgs-flow wrote (or an empty folder) unless ``--overwrite`` is given,
so a mistyped ``--out`` never deletes or clobbers a user's files."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from collections.abc import Callable, Iterable
from pathlib import Path

import typer

from .error_boundary import fail  # one line on stderr, exit code 2: nothing was written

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
    """Write ``out`` with ``write(path)`` into a fresh hidden sibling and
    rename that into place once it is complete, so that a failed write (a
    full disk, an error, Ctrl-C) leaves neither a truncated ``out`` nor a
    partial folder, and an ``out`` that was there stays untouched. The
    sibling is removed on failure; its name in an error is shown as ``out``
    (see ``errors.report_error``)."""
    tmp = temp_sibling(out)
    _remove(tmp)
    try:
        result = write(tmp)
        if out.is_dir() and not out.is_symlink():  # os.replace cannot put a folder over a non-empty folder
            old = out.with_name(f".{out.name}.old-{os.getpid()}")
            os.replace(out, old)
            try:
                os.replace(tmp, out)
            except BaseException:
                os.replace(old, out)  # the old folder back in its place
                raise
            _remove(old)
        else:
            os.replace(tmp, out)
    except BaseException:
        with contextlib.suppress(OSError):
            _remove(tmp)
        raise
    return result


def temp_sibling(out: Path) -> Path:
    """The hidden name ``replace_with`` writes ``out`` under first."""
    return out.with_name(f".{out.name}.tmp-{os.getpid()}")


def _remove(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p)
    elif p.exists() or p.is_symlink():
        p.unlink()


def foreign_zarr_file(store: Path) -> Path | None:
    """The first file in the zarr v3 folder ``store`` that zarr did not
    write, or None. A store holds its nodes' ``zarr.json`` and, under each
    array's ``c/``, chunk files named by whole numbers; anything else (a
    user's notes, a copied image) would be lost if the store were replaced."""
    nodes: set[Path] = set()
    files: list[Path] = []
    for dirpath, dirs, names in os.walk(store):
        dirs.sort()
        here = Path(dirpath)
        if "zarr.json" in names:
            nodes.add(here)
        files.extend(here / n for n in sorted(names))
    for f in files:
        rel = f.relative_to(store)
        if f.is_symlink():
            return rel
        if f.name == "zarr.json" and all(parent in nodes for parent in _between(store, f.parent)):
            continue
        parts = rel.parts
        # a chunk: NODE/c/<int>/.../<int>, NODE an array (it has zarr.json)
        if any(parts[i] == "c" and store.joinpath(*parts[:i]) in nodes and all(x.isdigit() for x in parts[i + 1:])
               and len(parts) > i + 1 for i in range(len(parts))):
            continue
        return rel
    return None


def _between(top: Path, folder: Path) -> list[Path]:
    """``folder`` and its parents up to and including ``top``."""
    out = [folder]
    while folder != top and folder != folder.parent:
        folder = folder.parent
        out.append(folder)
    return out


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
