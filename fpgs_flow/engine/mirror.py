"""A folder of this machine kept equal to a folder of an object store: a
dataset root on ``s3://`` is read from such a mirror, by the client (to plan)
and by each worker that reads it (engine/shipping.py), fetching only what
changed since the last time."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from . import objectstore as obj
from .objectstore import Location

#: inside a folder mirrored from a store: its URL and what each file was (size, ETag) when fetched
MIRROR_MARKER = ".fpgs-flow-mirror.json"


def listing(loc: Location) -> dict[str, str]:
    """Every object under ``loc``: {relative path: size and ETag}, one listing."""
    fs = loc.fs()
    base = loc.path.rstrip("/")
    try:
        found = fs.find(base, detail=True)
    except Exception as exc:
        raise obj.store_failure(loc, exc) from None
    return {name[len(base) + 1:]: f"{info.get('size')}:{info.get('ETag') or info.get('etag') or info.get('mtime', '')}"
            for name, info in sorted(found.items()) if info.get("type", "file") != "directory" and name != base}


def mirror(loc: Location, dest: Path, expected: dict[str, str] | None = None) -> dict[str, str]:
    """Make ``dest`` hold what ``loc`` holds (fetching only what changed
    since the last mirror, deleting what the store no longer has); the
    listing it mirrored. With ``expected``, a store whose listing differs
    (the data changed after the client planned) is a StoreError."""
    now = listing(loc)
    if not now:
        raise obj.StoreError(f"{loc.url}: no objects there (an empty or misspelt prefix)")
    if expected is not None and now != expected:
        changed = sorted(k for k in set(now) | set(expected) if now.get(k) != expected.get(k))
        raise obj.StoreError(f"{loc.url}: changed since the run was planned ({', '.join(changed[:3])}); run again")
    marker = dest / MIRROR_MARKER
    try:
        held = json.loads(marker.read_text()) if marker.is_file() else {}
    except (OSError, ValueError):
        held = {}
    had = held.get("files", {}) if held.get("url") == loc.url else {}
    if had == now:
        return now
    marker.unlink(missing_ok=True)  # a partial mirror is never taken as current
    for rel, ident in now.items():
        if had.get(rel) != ident or not (dest / rel).is_file():
            obj.download_file(loc.child(rel), dest / rel)
    for rel in set(had) - set(now):
        (dest / rel).unlink(missing_ok=True)
    dest.mkdir(parents=True, exist_ok=True)
    tmp = marker.with_name(marker.name + ".part")
    tmp.write_text(json.dumps({"url": loc.url, "files": now}))
    os.replace(tmp, marker)
    return now


def mirror_folder(url: str, root: Path) -> Path:
    """Where this process keeps its mirror of ``url``: ``root/<digest>``."""
    return root / hashlib.sha256(url.encode()).hexdigest()[:16]
