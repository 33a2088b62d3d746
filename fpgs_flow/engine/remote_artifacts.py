"""Content-addressed artifacts on an object store: one attempt's objects
plus a commit record that names them.

Layout under ``<workspace>/artifacts/<stage>/<partition>/<key>/``:

- ``<attempt>/<file>``: the objects one attempt uploaded (``a-<nonce>``);
- ``_meta.json``: the commit record, the artifact's metadata plus
  ``"attempt"``. It is written last and only if there is none
  (``If-None-Match: *``), so an artifact becomes visible at once and whole,
  and two attempts at one key never mix: the loser deletes its own objects.

A reader trusts only the objects under the attempt its commit record names;
any other attempt is a killed or fenced-off writer's, and
:meth:`RemoteArtifactStore.remove_incomplete` deletes it under the lock.
Workers fetch the artifacts a task reads into their own cache folder
(:func:`fetch_artifact`), checking every file against its recorded digest.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import uuid
from pathlib import Path
from typing import Any

from . import objectstore as obj
from .artifacts import META_FILE
from .hashing import file_identity, file_sha256
from .objectstore import Location
from .worker_cache import Leases, put_in_place

ATTEMPT_PREFIX = "a-"


class RemoteArtifactStore:
    """The object-store counterpart of :class:`.artifacts.ArtifactStore`
    (the same questions, asked of a commit record instead of a folder)."""

    def __init__(self, workspace: Location):
        self.workspace = workspace
        self.root = workspace.child("artifacts")

    def partition_dir(self, stage: str, label: str) -> Location:
        return self.root.child(stage, label)

    def path(self, stage: str, label: str, key: str) -> Location:
        return self.partition_dir(stage, label).child(key)

    @staticmethod
    def read_meta(artifact: Location) -> dict[str, Any] | None:
        meta = obj.read_json(artifact / META_FILE)
        return meta if isinstance(meta, dict) else None

    def valid(self, stage: str, label: str, key: str) -> dict[str, Any] | None:
        meta = self.read_meta(self.path(stage, label, key))
        if meta is None or meta.get("key") != key or not str(meta.get("attempt", "")).startswith(ATTEMPT_PREFIX):
            return None
        return meta

    def previous(self, stage: str, label: str) -> dict[str, Any] | None:
        best = None
        for key in obj.list_names(self.partition_dir(stage, label)):
            meta = self.valid(stage, label, key)
            if meta and (best is None or meta.get("finished", 0) > best.get("finished", 0)):
                best = meta
        return best

    @staticmethod
    def set_aside(artifact: Location) -> None:
        """Remove an artifact so that its key can be built again: the commit
        record first (the artifact is gone at once), then its objects."""
        obj.delete(artifact / META_FILE)
        obj.delete(artifact, recursive=True)

    def remove_incomplete(self) -> int:
        """Delete every attempt no commit record names (call under the
        lock): killed writers' uploads, losers of a race. One listing of the
        whole store, not one per artifact."""
        fs = self.root.fs()
        base = self.root.path.rstrip("/")
        try:
            names = fs.find(base)
        except FileNotFoundError:
            return 0
        except Exception as exc:
            raise obj.store_failure(self.root, exc) from None
        attempts: dict[str, set[str]] = {}
        for name in names:
            parts = name[len(base) + 1:].split("/")
            if len(parts) >= 5 and parts[3].startswith(ATTEMPT_PREFIX):
                attempts.setdefault("/".join(parts[:3]), set()).add(parts[3])
        n = 0
        for rel, found in sorted(attempts.items()):
            art = self.root.child(rel)
            named = (self.read_meta(art) or {}).get("attempt")
            for attempt in sorted(found - {named}):
                obj.delete(art.child(attempt), recursive=True)
                n += 1
        return n

    @staticmethod
    def commit(artifact: Location, local: Path, meta: dict[str, Any], replace: bool = False) -> tuple[bool, int]:
        """Upload the files ``meta`` lists from ``local`` as a new attempt,
        then write the commit record naming it. Returns (committed, bytes
        uploaded); (False, n) when another attempt committed this key first
        (its artifact is kept and ours is deleted)."""
        attempt = ATTEMPT_PREFIX + uuid.uuid4().hex[:12]
        sent = obj.upload_folder(local, artifact / attempt, sorted(meta["outputs_files"]))
        record = dict(meta, attempt=attempt, transfer={**meta.get("transfer", {}), "uploaded_bytes": sent})
        data = json.dumps(record, indent=1, sort_keys=True, default=str).encode()
        if obj.put_new(artifact / META_FILE, data):
            return True, sent
        if not replace:
            obj.delete(artifact / attempt, recursive=True)
            return False, sent
        old = RemoteArtifactStore.read_meta(artifact) or {}
        tag = obj.etag(artifact / META_FILE)
        if tag is None or not obj.put_if_match(artifact / META_FILE, data, tag):
            obj.delete(artifact / attempt, recursive=True)
            return False, sent
        if str(old.get("attempt", "")).startswith(ATTEMPT_PREFIX):
            obj.delete(artifact / old["attempt"], recursive=True)
        return True, sent


def split_artifact_url(url: str, root: Location) -> tuple[Location, str] | None:
    """(the artifact, the path inside it) of a URL under ``root``
    (``.../artifacts``), or None for a URL outside the store."""
    prefix = root.url + "/"
    if not url.startswith(prefix):
        return None
    parts = url[len(prefix):].split("/")
    if len(parts) < 3:
        return None
    return root.child(*parts[:3]), "/".join(parts[3:])


def fetch_artifact(artifact: Location, cache: Path, leases: Leases | None = None) -> tuple[Path, int]:
    """The local copy of a committed artifact in ``cache`` (a worker's
    mirror of the workspace: ``artifacts/<stage>/<partition>/<key>``, as on
    disk, so that paths recorded between artifacts read the same), fetched
    once per attempt: (its folder, bytes downloaded now).
    Every file is checked against the digest its commit record holds, so a
    task never computes from an object that changed after it was built.
    With ``leases``, the copy is held (and marked used) until they are
    released: no eviction takes it meanwhile (engine/worker_cache.py).
    Raises :class:`~.objectstore.StoreError` naming the object otherwise."""
    meta = RemoteArtifactStore.read_meta(artifact)
    if meta is None or not str(meta.get("attempt", "")).startswith(ATTEMPT_PREFIX):
        raise obj.StoreError(f"{artifact.url}: no committed artifact there (its commit record {META_FILE} is missing)")
    stage, label, key = artifact.url.rsplit("/", 3)[1:]
    dest = cache / "artifacts" / stage / label / key
    if leases is not None:
        leases.hold(dest)  # before reading it: an evictor may not take it from under us
    held = (json.loads((dest / META_FILE).read_text()) if (dest / META_FILE).is_file() else {}).get("attempt")
    if held == meta["attempt"]:
        return dest, 0
    if dest.exists():  # a copy of an attempt since replaced (a forced rebuild): out of the way first
        stale = dest.with_name(f".old-{key}-{uuid.uuid4().hex[:6]}")
        os.replace(dest, stale)
        shutil.rmtree(stale, ignore_errors=True)
    tmp = dest.with_name(f".{dest.name}.part-{os.getpid()}-{uuid.uuid4().hex[:6]}")
    got = 0
    try:
        for rel, digest in sorted(meta.get("outputs_files", {}).items()):
            src = artifact.child(meta["attempt"], rel)
            got += obj.download_file(src, tmp / rel)
            if file_sha256(tmp / rel) != digest:
                raise obj.StoreError(f"{src.url}: its content no longer matches the digest recorded at commit; "
                                     "`fpgs-flow resume` rebuilds it")
        # the local copy's own stat memo: the engine's input check then trusts it without re-hashing
        local = dict(meta, outputs_stat={rel: file_identity((tmp / rel).stat()) for rel in meta.get("outputs_files", {})})
        (tmp / META_FILE).write_text(json.dumps(local, sort_keys=True, default=str))
        tmp.parent.mkdir(parents=True, exist_ok=True)
        # another task of this worker may have fetched it meanwhile: then its copy stands
        if not put_in_place(tmp, dest, leases, lambda d: (d / META_FILE).is_file()):
            raise obj.StoreError(f"{artifact.url}: its copy in {dest.parent} could not be put in place")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return dest, got


def fetch_inputs(inputs: dict[str, Any], root: Location, cache: Path,
                 leases: Leases | None = None) -> tuple[dict[str, Any], int]:
    """A task's inputs with every URL under ``root`` replaced by the path of
    its local copy (fetched into ``cache``, held by ``leases``), and the
    bytes downloaded."""
    total = 0
    fetched: dict[str, Path] = {}

    def local(value: str) -> str:
        nonlocal total
        found = split_artifact_url(value, root)
        if found is None:
            return value
        artifact, inside = found
        if artifact.url not in fetched:
            fetched[artifact.url], n = fetch_artifact(artifact, cache, leases)
            total += n
        return str(fetched[artifact.url] / inside) if inside else str(fetched[artifact.url])

    out = {k: ({lk: local(lv) for lk, lv in v.items()} if isinstance(v, dict) else local(v)) for k, v in inputs.items()}
    return out, total


def remote_artifact_problem(artifact: Location, meta: dict[str, Any]) -> str | None:
    """:func:`.integrity.artifact_problem` of a committed artifact: the first
    object of its attempt that is missing, extra or no longer matches its
    recorded digest, named by its URL; None when all match."""
    files = meta.get("outputs_files")
    attempt = artifact.child(str(meta.get("attempt", "")))
    if not isinstance(files, dict):
        return None
    fs = attempt.fs()
    base = attempt.path.rstrip("/")
    try:
        present = {name[len(base) + 1:] for name in fs.find(base)}
    except Exception as exc:
        raise obj.store_failure(attempt, exc) from None
    for rel in sorted(present | set(files)):
        if rel not in present:
            return f"missing {attempt.child(rel).url}"
        if rel not in files:
            return f"extra {attempt.child(rel).url}"
        h = hashlib.sha256()
        try:
            with fs.open(f"{base}/{rel}", "rb") as f:
                for block in iter(lambda: f.read(1 << 22), b""):
                    h.update(block)
        except Exception as exc:
            if not obj.is_store_failure(exc):
                raise
            return f"{attempt.child(rel).url} unreadable ({obj.describe_store_error(exc, attempt.url, attempt.options)})"
        if h.hexdigest() != files[rel]:
            return f"{attempt.child(rel).url} differs"
    return None


def local_copy(path: Any, cache: Path) -> Path:
    """``path`` itself when it is local; for a Location inside a committed
    artifact (``.../artifacts/<stage>/<partition>/<key>/<file>``), that
    file in a local copy of the artifact under ``cache`` (fetched once):
    what a command that reads an artifact (view, export) opens."""
    if not isinstance(path, Location):
        return Path(path)
    head, sep, _ = path.url.rpartition("/artifacts/")
    found = split_artifact_url(path.url, Location(head + "/artifacts", path.options)) if sep else None
    if found is None:
        raise obj.StoreError(f"{path.url}: not inside an artifact of an fpgs-flow workspace (.../artifacts/STAGE/PARTITION/KEY/...)")
    artifact, inside = found
    folder, _ = fetch_artifact(artifact, cache)
    return folder / inside if inside else folder
