"""The client's files that a task reads outside the workspace (the dataset's
folder, its partition's files such as style images), shipped through an
object-store workspace to workers that cannot see the client's disk.

The client uploads each file once, by content (``inputs/<sha256>``; a file
already there is not sent again, and a memo in the client's own folder spares
the question on the next run). ``clean --all`` empties ``inputs/``; it first
writes a new generation (``inputs.generation``), and a memo of another
generation is dropped, so no client trusts an object that is gone. A task's spec then names, for each client
path, the digests of the files under it. The worker fetches each digest
once into its cache, checks it, and lays the files out again under a folder
of its own, to which the task's paths are mapped (:mod:`.worker_paths`).
Which values are paths is not the engine's business: every absolute path in
the dataset facts and the partition files that exists on the client is
shipped, with the files the stage says it reads beside them or outside the
project: a folder whole, files together under their common folder.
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
from .hashing import FingerprintCache, file_sha256
from .mirror import MIRROR_MARKER, mirror, mirror_folder
from .objectstore import Location
from .worker_cache import Leases, put_in_place

INPUTS = "inputs"
#: a name written anew whenever ``inputs/`` is emptied: memos of an older one are void
GENERATION = "inputs.generation"


class Shipper:
    """The client's side: what has been sent to one workspace, remembered in
    ``memo`` (a JSON list of digests in the client's folder)."""

    def __init__(self, workspace: Location, fingerprints: FingerprintCache, memo: Path):
        self.inputs = workspace.child(INPUTS)
        self.fingerprints = fingerprints
        self.memo = memo
        self.generation = input_generation(workspace)  # one request a run
        self._sent: set[str] = set()
        try:
            held = json.loads(memo.read_text())
        except (OSError, ValueError, TypeError):
            held = None
        if isinstance(held, dict) and held.get("generation") == self.generation:
            self._sent = set(held.get("sent") or [])
        elif isinstance(held, list) and self.generation is None:  # a memo from before generations: inputs/ never emptied
            self._sent = set(held)
        self.uploaded_bytes = 0

    def _send(self, path: Path) -> str:
        sha = self.fingerprints.digest(path)
        if sha not in self._sent:
            target = self.inputs / sha
            if obj.etag(target) is None:
                self.uploaded_bytes += _upload(path, target)
            self._sent.add(sha)
        return sha

    def ship(self, *values: Any, companions: tuple[str, ...] = ()) -> dict[str, dict[str, Any]]:
        """{"trees": {client folder: {relative path: digest}}} for every
        existing absolute path in ``values`` (nested dicts and lists),
        uploading what the store lacks. A folder is shipped whole; the files
        (and their ``companions``, the files a stage reads beside them) go
        together in one tree under their common folder, so that a stage that
        looks beside a file finds its neighbours where it looks."""
        trees: dict[str, dict[str, str]] = {}
        loose: set[str] = set()
        for text in sorted(set(_absolute_paths(values)) | {str(c) for c in companions if os.path.exists(c)}):
            path = Path(text)
            top = _mirror_root(path)  # a file of a dataset mirrored from a store: the worker mirrors it too
            found = None if top is None else _mirrored_from(top)
            if found is not None:
                trees[str(top)] = {"@url": found[0], "@listing": found[1]}
                continue
            if path.is_dir():
                if text not in trees:
                    trees[text] = self._listing_object({rel: self._send(path / rel) for rel in _files_under(path)})
            elif path.is_file():
                loose.add(text)
        if loose:
            top = os.path.commonpath([os.path.dirname(f) for f in loose])
            listing = {os.path.relpath(f, top): self._send(Path(f)) for f in sorted(loose)}
            trees[top] = {**trees.get(top, {}), **listing}
        return {"trees": trees}

    def _listing_object(self, listing: dict[str, str]) -> dict[str, str]:
        """A folder's listing, sent once as an object of its own: the spec of
        every task that reads the folder names its digest only."""
        data = json.dumps(listing, sort_keys=True).encode()
        sha = hashlib.sha256(data).hexdigest()
        if sha not in self._sent:
            if obj.etag(self.inputs / sha) is None:
                obj.put(self.inputs / sha, data)
                self.uploaded_bytes += len(data)
            self._sent.add(sha)
        return {"@listing_object": sha}

    def save(self) -> None:
        try:
            self.memo.parent.mkdir(parents=True, exist_ok=True)
            tmp = self.memo.with_name(f".{self.memo.name}.{os.getpid()}")
            tmp.write_text(json.dumps({"generation": self.generation, "sent": sorted(self._sent)}))
            os.replace(tmp, self.memo)
        except OSError:
            pass  # a memo only: the next run asks the store again


def input_generation(workspace: Location) -> str | None:
    """The workspace's current generation of ``inputs/`` (None: never emptied)."""
    data = obj.read_bytes(workspace.child(GENERATION))
    return None if data is None else data.decode("utf-8", "replace").strip()


def empty_inputs(workspace: Location) -> int:
    """Delete every shipped file of ``workspace`` (call under its lock); the
    new generation is written first, so a client's memo never outlives the
    objects it names, even when the deletion stops halfway. Returns the
    number of objects deleted."""
    inputs = workspace.child(INPUTS)
    obj.put(workspace.child(GENERATION), uuid.uuid4().hex.encode())
    names = obj.list_names(inputs)
    if names:
        obj.delete(inputs, recursive=True)
    return len(names)


def _mirror_root(path: Path) -> Path | None:
    """The folder mirrored from a store that holds ``path`` (or is it), or None."""
    for folder in (path, *path.parents):
        if (folder / MIRROR_MARKER).is_file():
            return folder
    return None


def _mirrored_from(folder: Path) -> tuple[str, dict[str, str]] | None:
    """(URL, listing) of a folder that is a mirror of a store's, or None."""
    try:
        info = json.loads((folder / MIRROR_MARKER).read_text())
        return str(info["url"]), dict(info["files"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _upload(path: Path, target: Location) -> int:
    try:
        target.fs().put_file(str(path), target.path)
    except Exception as exc:
        raise obj.store_failure(target, exc) from None
    return path.stat().st_size


def _absolute_paths(value: Any) -> list[str]:
    if isinstance(value, (str, Path)):
        text = str(value)
        return [text] if os.path.isabs(text) and not obj.is_url(text) and os.path.exists(text) else []
    if isinstance(value, dict):
        return [p for v in value.values() for p in _absolute_paths(v)]
    if isinstance(value, (list, tuple)):
        return [p for v in value for p in _absolute_paths(v)]
    return []


def _files_under(root: Path) -> list[str]:
    out = []
    for dirpath, _dirs, names in os.walk(root, followlinks=True):
        for name in names:
            out.append((Path(dirpath) / name).relative_to(root).as_posix())
    return sorted(out)


# -- the worker's side ------------------------------------------------------------


def _blob(inputs: Location, sha: str, cache: Path, leases: Leases | None = None) -> Path:
    """The shipped file ``sha`` in this worker's cache, fetched and checked
    once (held by ``leases`` until they are released)."""
    path = cache / INPUTS / sha
    if path.is_file() if leases is None else leases.hold(path):
        return path
    tmp = path.with_name(f".{sha}.get-{uuid.uuid4().hex[:8]}")
    try:
        obj.download_file(inputs / sha, tmp)
        if file_sha256(tmp) != sha:
            raise obj.StoreError(f"{(inputs / sha).url}: its content does not match its name (a damaged upload)")
        if not put_in_place(tmp, path, leases, Path.is_file):  # or fetched by another task meanwhile
            raise obj.StoreError(f"{(inputs / sha).url}: its copy {path} could not be put in place")
    finally:
        tmp.unlink(missing_ok=True)
    return path


def _lay_out(dest: Path, listing: dict[str, str], inputs: Location, cache: Path, leases: Leases | None = None) -> Path:
    """The files of ``listing`` under ``dest`` (hard links to the cache), made once."""
    if (leases is None or leases.hold(dest)) and (dest / ".complete").is_file():
        return dest
    tmp = dest.with_name(f".{dest.name}.part-{uuid.uuid4().hex[:6]}")
    try:
        for rel, sha in sorted(listing.items()):
            blob = _blob(inputs, sha, cache, leases)
            (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
            try:
                os.link(blob, tmp / rel)
            except OSError:  # another filesystem: a copy
                shutil.copyfile(blob, tmp / rel)
        tmp.mkdir(parents=True, exist_ok=True)
        (tmp / ".complete").write_text("")
        # or laid out by another task of this worker meanwhile
        if not put_in_place(tmp, dest, leases, lambda d: (d / ".complete").is_file()):
            raise OSError(f"{dest}: a folder of shipped files could not be put in place")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return dest


def receive(shipped: dict[str, dict[str, Any]], workspace: Location, cache: Path,
            leases: Leases | None = None) -> list[tuple[str, str]]:
    """Fetch what a task was shipped (what it uses held by ``leases``); the
    (client path, worker path) pairs its paths are to be mapped by."""
    inputs = workspace.child(INPUTS)
    pairs = []
    for client, listing in sorted(shipped.get("trees", {}).items()):
        if "@url" in listing:  # mirrored by this worker from the store the client planned it from
            source = Location(listing["@url"], workspace.options if listing["@url"].startswith(workspace.scheme) else {})
            dest = mirror_folder(source.url, cache / "datasets")
            if leases is not None:  # held before it is filled: an evictor never takes a mirror half made
                for _ in range(3):
                    dest.mkdir(parents=True, exist_ok=True)
                    if leases.hold(dest):
                        break
            mirror(source, dest, expected=listing["@listing"])
            pairs.append((client, str(dest)))
            continue
        if "@listing_object" in listing:  # a folder's listing, sent once
            listing = json.loads(_blob(inputs, listing["@listing_object"], cache, leases).read_text())
        name = hashlib.sha256(json.dumps(sorted(listing.items())).encode()).hexdigest()[:16]
        pairs.append((client, str(_lay_out(cache / "trees" / name, listing, inputs, cache, leases))))
    return pairs
