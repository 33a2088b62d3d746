"""A worker's cache folder's size budget (the folder itself:
:func:`.remote_task.worker_cache`; this module imports no dask, so that the
client's planning mirror can be pinned from the data layer).

What a worker keeps there (engine/remote_task.py): the artifacts its tasks
read (``workspaces/<hash>/artifacts/<stage>/<partition>/<key>``), the
client's shipped files (``inputs/<sha256>``) and the folders laid out from
them as hard links (``trees/<name>``), and dataset mirrors
(``datasets/<name>``). Each of these is an *entry*: evicted whole, or not.

With ``FPGS_FLOW_CACHE_MAX_BYTES`` set, :func:`trim` evicts the least
recently used entries after each task until the cache fits. A task holds a
shared ``flock`` on every entry it uses (:class:`Leases`) for its whole
duration; the evictor takes an exclusive lock without waiting and skips
what it cannot lock, so an entry in use by any thread or process sharing
the folder stays. Scratch folders and partial downloads (dot-names) are
counted but never evicted.
"""

from __future__ import annotations

import fcntl
import logging
import os
import re
import shutil
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from fpgs_flow.errors import UserInputError

#: the most bytes a worker's cache may hold after a task (unset: no eviction)
BUDGET_ENV = "FPGS_FLOW_CACHE_MAX_BYTES"
#: beside the entries: held (exclusively, never waited for) by the one evictor at work
EVICT_LOCK = ".evict.lock"
EVICTING = ".evict-"

log = logging.getLogger(__name__)

_UNITS = {"": 1, "b": 1, "k": 10**3, "kb": 10**3, "m": 10**6, "mb": 10**6, "g": 10**9, "gb": 10**9,
          "t": 10**12, "tb": 10**12, "kib": 2**10, "mib": 2**20, "gib": 2**30, "tib": 2**40}


def parse_size(text: str, name: str = BUDGET_ENV) -> int:
    """Bytes of ``50GB``, ``500MiB``, ``1.5g`` or a plain integer; a
    UserInputError naming ``name`` otherwise."""
    m = re.fullmatch(r"\s*(\d+(?:\.\d+)?)\s*([a-zA-Z]*)\s*", text)
    unit = m.group(2).lower() if m else None
    if m is None or unit not in _UNITS:
        raise UserInputError(f"{name}={text!r}: not a size (bytes, or a number with a unit: 500MiB, 50GB, 2TiB)")
    return int(float(m.group(1)) * _UNITS[unit])


def cache_budget() -> int | None:
    """The budget set in this process's environment, or None (no eviction)."""
    text = os.environ.get(BUDGET_ENV, "")
    return parse_size(text) if text.strip() else None


def _same(fd: int, path: Path) -> bool:
    """Whether ``path`` is still the file or folder ``fd`` was opened on
    (an evictor renames an entry away before deleting it)."""
    try:
        st, now = os.fstat(fd), os.stat(path)
    except FileNotFoundError:
        return False
    return (st.st_dev, st.st_ino) == (now.st_dev, now.st_ino)


class Leases:
    """The cache entries one task uses, each under a shared ``flock`` of its
    own open file until :meth:`release` (flock conflicts between open files,
    so the other threads of this process are kept off as well)."""

    def __init__(self) -> None:
        self._fds: dict[str, int] = {}
        self._lock = threading.Lock()

    def hold(self, path: Path) -> bool:
        """Lock the entry at ``path`` and mark it used now; False when there
        is none (never made, or evicted while we waited): fetch it then."""
        key = str(path)
        with self._lock:
            fd = self._fds.get(key)
            if fd is not None and _same(fd, path):
                os.utime(fd)
                return True
            if fd is not None:  # replaced meanwhile (a newer attempt's copy): hold the new one
                os.close(self._fds.pop(key))
            for _ in range(3):
                try:
                    fd = os.open(path, os.O_RDONLY)
                except FileNotFoundError:
                    return False
                fcntl.flock(fd, fcntl.LOCK_SH)  # waits only while an evictor moves this entry away
                if _same(fd, path):
                    os.utime(fd)
                    self._fds[key] = fd
                    return True
                os.close(fd)  # evicted meanwhile: what is at the path now, if anything
            return False

    def moved(self, src: Path, dest: Path) -> bool:
        """Rename ``src`` (a folder or file this task made under a dot-name,
        held since before anyone could see it) to ``dest``, held under its
        new name, so no evictor takes it between the two; False when
        ``dest`` existed (made by another task meanwhile: ``src`` is left)."""
        with self._lock:
            fd = self._fds.pop(str(src), None)
            folder = src.is_dir()
            try:  # a file is linked (never over an existing one), then its temporary name dropped
                os.rename(src, dest) if folder else os.link(src, dest)
            except OSError:
                if fd is not None:
                    os.close(fd)
                return False
            if not folder:
                src.unlink(missing_ok=True)
            if fd is not None:
                old = self._fds.pop(str(dest), None)
                if old is not None:
                    os.close(old)
                self._fds[str(dest)] = fd
            return True

    def release(self) -> None:
        with self._lock:
            for fd in self._fds.values():
                os.close(fd)  # closing the file drops its lock
            self._fds.clear()


def put_in_place(tmp: Path, dest: Path, leases: Leases | None, ready: Callable[[Path], bool]) -> bool:
    """Give ``tmp`` (made by this task under a dot-name) its name ``dest``
    in the cache; when another task put it there first, theirs stands if
    ``ready`` says it is whole. With ``leases``, the entry is held from
    before it has its name (no evictor sees it unheld) and under it after:
    False when neither copy can be had. Without, a failed rename to an entry
    that is not ready raises its OSError."""
    if leases is None:
        try:
            os.replace(tmp, dest)
        except OSError:
            if not ready(dest):
                raise
        return True
    leases.hold(tmp)
    return leases.moved(tmp, dest) or (leases.hold(dest) and ready(dest))


#: entries this process uses for its whole life (the client's planning mirror of a dataset)
_PINNED = Leases()


def pin(path: Path) -> None:
    """Keep the entry at ``path`` from eviction while this process lives."""
    _PINNED.hold(path)


def _groups(cache: Path) -> list[Path]:
    """The folders whose children are entries."""
    parts = [p for w in _dirs(cache / "workspaces") for s in _dirs(w / "artifacts") for p in _dirs(s)]
    return [cache / "inputs", cache / "trees", cache / "datasets", *parts]


def entries(cache: Path) -> list[Path]:
    """Every evictable entry in ``cache`` (dot-names are scratch: never)."""
    return [p for g in _groups(cache) for p in _children(g) if not p.name.startswith(".")]


def _dirs(folder: Path) -> list[Path]:
    return [p for p in _children(folder) if not p.name.startswith(".") and p.is_dir()]


def _children(folder: Path) -> list[Path]:
    try:
        return sorted(folder.iterdir())
    except (FileNotFoundError, NotADirectoryError):
        return []


@dataclass
class Usage:
    """What the cache's files take: each inode once, however many names it has."""

    total: int
    #: per inode: [size, names outside any entry (scratch, or outside the cache)]
    inodes: dict[tuple[int, int], list[int]]
    #: per entry: {inode: how many of its names lie inside that entry}
    members: dict[Path, dict[tuple[int, int], int]]


def usage(cache: Path) -> Usage:
    """Scan the entries and the scratch beside them (not the client's memos
    or anything else under ``cache``)."""
    inodes: dict[tuple[int, int], list[int]] = {}
    members: dict[Path, dict[tuple[int, int], int]] = {}
    for group in _groups(cache):
        for child in _children(group):
            entry = None if child.name.startswith(".") else child
            for path in _files(child):
                try:
                    st = path.lstat()
                except FileNotFoundError:
                    continue  # deleted meanwhile by its own task
                ino = (st.st_dev, st.st_ino)
                rec = inodes.setdefault(ino, [st.st_size, st.st_nlink])
                if entry is not None:
                    rec[1] -= 1  # a name inside an entry: gone with it
                    inos = members.setdefault(entry, {})
                    inos[ino] = inos.get(ino, 0) + 1
    return Usage(sum(r[0] for r in inodes.values()), inodes, members)


def _files(root: Path) -> list[Path]:
    if not root.is_dir() or root.is_symlink():
        return [root]
    out = []
    for dirpath, _sub, names in os.walk(root):
        out.extend(Path(dirpath, n) for n in names)
    return out


def _recency(u: Usage) -> dict[Path, float]:
    """When each entry was last used. An entry is as recent as the most
    recent one it shares a file with: a blob laid out in a tree is not
    evicted while the tree is used (removing it would free nothing)."""
    mtime = {}
    for e in u.members:
        try:
            mtime[e] = e.stat().st_mtime
        except FileNotFoundError:
            mtime[e] = 0.0
    by_inode: dict[tuple[int, int], float] = {}
    for e, inos in u.members.items():
        for ino in inos:
            by_inode[ino] = max(by_inode.get(ino, 0.0), mtime[e])
    return {e: max([mtime[e], *(by_inode[i] for i in inos)]) for e, inos in u.members.items()}


def trim(cache: Path, budget: int) -> dict[str, int | bool]:
    """Evict least recently used entries of ``cache`` until it holds at most
    ``budget`` bytes, skipping entries in use. Returns {"evicted_bytes",
    "evicted_entries", "cache_bytes"} and, when what is in use alone exceeds
    the budget, "cache_over_budget": True. One evictor at a time per folder:
    a second finds the first at work and returns at once."""
    cache.mkdir(parents=True, exist_ok=True)
    guard = os.open(cache / EVICT_LOCK, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(guard, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return {"evicted_bytes": 0, "evicted_entries": 0}
        _sweep_leftovers(cache)
        u = usage(cache)
        names_left = {ino: 0 for ino in u.inodes}
        for inos in u.members.values():
            for ino, n in inos.items():
                names_left[ino] += n
        size, freed, count = u.total, 0, 0
        recent = _recency(u)
        for entry in sorted(u.members, key=lambda e: (recent[e], str(e))):
            if size - freed <= budget:
                break
            if not _evict(entry):
                continue
            count += 1
            for ino, n in u.members[entry].items():
                names_left[ino] -= n
                if names_left[ino] == 0 and u.inodes[ino][1] <= 0:  # its last name gone: its blocks are free
                    freed += u.inodes[ino][0]
        out: dict[str, int | bool] = {"evicted_bytes": freed, "evicted_entries": count, "cache_bytes": size - freed}
        if size - freed > budget:
            out["cache_over_budget"] = True
            log.warning("%s: %d bytes after eviction, over %s=%d: what is in use does not fit", cache,
                        size - freed, BUDGET_ENV, budget)
        return out
    finally:
        os.close(guard)


def _evict(entry: Path) -> bool:
    """Remove one entry unless someone holds it: locked, renamed away (so
    a user arriving now finds nothing and fetches anew), then deleted."""
    try:
        fd = os.open(entry, os.O_RDONLY)
    except FileNotFoundError:
        return False
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return False  # in use by a task of this or another process
        if not _same(fd, entry):
            return False
        away = entry.with_name(f"{EVICTING}{entry.name}-{uuid.uuid4().hex[:8]}")
        os.rename(entry, away)
    finally:
        os.close(fd)
    _remove(away)
    return True


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def _sweep_leftovers(cache: Path) -> None:
    """Entries an evictor renamed away but died before deleting (only an
    evictor, whose lock we hold, makes such names)."""
    for group in _groups(cache):
        for p in _children(group):
            if p.name.startswith(EVICTING):
                _remove(p)


def trim_after_task(cache: Path) -> dict[str, int | bool]:
    """:func:`trim` to the environment's budget; {} when none is set."""
    budget = cache_budget()
    if budget is None:
        return {}
    t0 = time.monotonic()
    try:
        out = trim(cache, budget)
    except OSError as exc:  # a cache that cannot be trimmed now is no reason to fail a task that ran
        log.warning("%s: could not evict (%s)", cache, exc)
        return {}
    if out.get("evicted_entries"):
        log.info("%s: evicted %d entries (%d bytes) in %.2f s", cache, out["evicted_entries"],
                 out["evicted_bytes"], time.monotonic() - t0)
    return out
