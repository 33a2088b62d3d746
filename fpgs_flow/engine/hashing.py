"""Canonical hashing for cache keys and content digests."""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any


def canonical_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def hash_obj(obj: Any) -> str:
    return hashlib.sha256(canonical_json(obj).encode()).hexdigest()


def file_sha256(path: Path, bufsize: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(bufsize):
            h.update(chunk)
    return h.hexdigest()


def file_digests(root: Path, exclude: Iterable[str] = ()) -> dict[str, str]:
    """sha256 of every file under root, by its relative POSIX path."""
    skip = set(exclude)
    out: dict[str, str] = {}
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames.sort()
        for fn in filenames:
            p = Path(dirpath) / fn
            rel = p.relative_to(root).as_posix()
            if rel not in skip:
                out[rel] = file_sha256(p)
    return dict(sorted(out.items()))


def digest_of_files(files: dict[str, str]) -> str:
    """The tree digest of a {relpath: sha256} map (see :func:`tree_digest`)."""
    h = hashlib.sha256()
    for rel in sorted(files):
        h.update(rel.encode() + b"\0")
        h.update(files[rel].encode() + b"\n")
    return h.hexdigest()


def tree_digest(root: Path, exclude: Iterable[str] = ()) -> str:
    """sha256 over the relative paths and contents of every file under root
    (sorted), so two artifact folders compare equal iff their files do."""
    return digest_of_files(file_digests(root, exclude))


def file_identity(st: os.stat_result) -> list[int]:
    """What a memo of a file's content is keyed on: size, mtime, inode and
    ctime. ``touch -r`` (or os.utime) can restore an edited file's mtime but
    not its ctime, and a file replaced by a rename has another inode."""
    return [st.st_size, st.st_mtime_ns, st.st_ino, st.st_ctime_ns]


# A file changed less than this long before it was hashed is not remembered:
# file systems stamp times from a coarse clock, so a second edit within the
# same tick would leave size, mtime and ctime all as they were ("racy" entries).
RACY_NS = 2_000_000_000


class FingerprintCache:
    """Content hashes of external files, remembered by (size, mtime, inode,
    ctime) so that an unchanged dataset is not re-read on every run. With
    ``persist=False`` (plan, status, verify) nothing is ever written."""

    def __init__(self, path: Path, persist: bool = True):
        self.path = path
        self.persist = persist
        self._data: dict[str, list] = {}
        self._dirty = False
        if path.exists():
            try:
                data = json.loads(path.read_text())
                self._data = data if isinstance(data, dict) else {}
            except (OSError, ValueError):
                self._data = {}

    def digest(self, file: Path) -> str:
        file = Path(file).resolve()
        try:
            st = file.stat()
        except FileNotFoundError:
            return "missing"
        if file.is_dir():
            return "dir:" + tree_digest(file)
        key = str(file)
        ident = file_identity(st)
        cached = self._data.get(key)
        # entries of another shape (older versions kept [size, mtime, digest]) are re-hashed
        if isinstance(cached, list) and len(cached) == len(ident) + 1 and cached[:-1] == ident:
            return str(cached[-1])
        d = file_sha256(file)
        if time.time_ns() - max(st.st_mtime_ns, st.st_ctime_ns) >= RACY_NS:
            self._data[key] = ident + [d]
            self._dirty = True
        elif self._data.pop(key, None) is not None:
            self._dirty = True
        return d

    def save(self) -> None:
        if not self._dirty or not self.persist:
            return
        tmp = self.path.with_suffix(".tmp")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_text(json.dumps(self._data))
            os.replace(tmp, self.path)
        except OSError:  # a full disk: the memo only saves re-hashing, so the run goes on (a later save retries)
            try:
                tmp.unlink()
            except OSError:
                pass
            return
        self._dirty = False
