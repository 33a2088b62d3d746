"""Canonical hashing for cache keys and content digests."""

from __future__ import annotations

import hashlib
import json
import os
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


def tree_digest(root: Path, exclude: Iterable[str] = ()) -> str:
    """sha256 over the relative paths and contents of every file under root
    (sorted), so two artifact folders compare equal iff their files do."""
    skip = set(exclude)
    h = hashlib.sha256()
    files: list[tuple[str, Path]] = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames.sort()
        for fn in filenames:
            p = Path(dirpath) / fn
            rel = p.relative_to(root).as_posix()
            if rel in skip:
                continue
            files.append((rel, p))
    for rel, p in sorted(files):
        h.update(rel.encode() + b"\0")
        h.update(file_sha256(p).encode() + b"\n")
    return h.hexdigest()


class FingerprintCache:
    """Content hashes of external files, remembered by (size, mtime) so that
    an unchanged dataset is not re-read on every run."""

    def __init__(self, path: Path):
        self.path = path
        self._data: dict[str, list] = {}
        self._dirty = False
        if path.exists():
            try:
                self._data = json.loads(path.read_text())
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
        cached = self._data.get(key)
        if cached and cached[0] == st.st_size and cached[1] == st.st_mtime_ns:
            return cached[2]
        d = file_sha256(file)
        self._data[key] = [st.st_size, st.st_mtime_ns, d]
        self._dirty = True
        return d

    def save(self) -> None:
        if not self._dirty:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self._data))
        os.replace(tmp, self.path)
        self._dirty = False
