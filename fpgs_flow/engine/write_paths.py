"""Where a pipeline may write: its workspace (which ``clean`` deletes under)
and its ``publish:`` destinations."""

from __future__ import annotations

import errno
import os
import re
from pathlib import Path
from typing import Any

from .objectstore import Location
from .yamlsource import shown

#: bounds on a path a pipeline writes (workspace, dataset, publish:): the
#: OS's own (PATH_MAX, NAME_MAX) and a depth no project has, checked before
#: the path is resolved, whose cost grows with the square of its depth
MAX_PATH_CHARS = 4096
MAX_NAME_BYTES = 255
MAX_PATH_DEPTH = 128


#: "s3://", "gs://", "file://", ...: a URL, not a folder name with a colon
_URL = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*://")


def url_problem(text: str) -> str | None:
    """Why ``text`` cannot be taken as a path when it is a URL (a publish
    destination on a store, a dataset root of a scheme that is no store): a
    URL taken as a relative path would silently be a local folder named ``s3:``."""
    if _URL.match(text):
        return (f"{shown(text)} is a URL of no object store; publish destinations must be local (or mounted) "
                f"folders, and only the workspace and a dataset root may be on an object store (s3://, gs://, az://)")
    return None


#: the object stores a workspace may be on (fsspec protocols); ``file://`` is a local folder
OBJECT_STORE_SCHEMES = ("s3", "s3a", "gs", "gcs", "az", "abfs", "abfss", "memory")


def remote_workspace(written: str, options: dict[str, Any] | None = None) -> Location | None:
    """The object-store location of a workspace written as a URL, or None
    for a local folder (``file://`` included); ValueError saying why a URL
    cannot be a workspace."""
    if not _URL.match(written):
        return None
    scheme, rest = written.split("://", 1)
    if scheme.lower() == "file":
        return None
    if scheme.lower() not in OBJECT_STORE_SCHEMES:
        raise ValueError(f"{shown(written)}: {scheme}:// is not an object store fpgs-flow keeps workspaces on "
                         f"(one of {', '.join(s + '://' for s in OBJECT_STORE_SCHEMES)})")
    if not rest.strip("/") and scheme.lower() != "memory":
        raise ValueError(f"{shown(written)} names no bucket")
    if any(part in (".", "..") for part in rest.split("/")):
        raise ValueError(f"{shown(written)} holds a '.' or '..' folder")
    return Location(written, dict(options or {}))


def client_folder(remote: Location) -> Path:
    """The client's own folder for an object-store workspace: memo caches
    only (file digests), never an artifact."""
    import hashlib
    import tempfile

    root = Path(os.environ.get("FPGS_FLOW_CACHE") or Path(tempfile.gettempdir()) / f"fpgs-flow-cache-{os.getuid()}")
    return root / "workspaces" / hashlib.sha256(remote.url.encode()).hexdigest()[:16]


def path_problem(text: str) -> str | None:
    """Why ``text`` (a path as written in a pipeline) cannot be a path, or None."""
    problem = url_problem(text)
    if problem:
        return problem
    if "\0" in text:
        return f"{shown(text)} holds a NUL character"
    bad = next((c for c in text if not c.isprintable()), None)
    if bad is not None:  # a newline or tab in a folder name is a typo, and breaks every line that names it
        return f"{shown(text)} holds the control character {bad!r}"
    if len(text) > MAX_PATH_CHARS:
        return f"a path of {len(text):,} characters ({shown(text)}); at most {MAX_PATH_CHARS:,}"
    parts = [p for p in text.replace("\\", "/").split("/") if p]
    if len(parts) > MAX_PATH_DEPTH:
        return f"a path {len(parts):,} folders deep ({shown(text)}); at most {MAX_PATH_DEPTH}"
    long = next((p for p in parts if len(os.fsencode(p)) > MAX_NAME_BYTES), None)
    if long is not None:  # also where a folder above it is missing, so that plan says so too
        return f"{shown(text)} cannot be used: {os.strerror(errno.ENAMETOOLONG)} ({shown(long, 24)} is longer than {MAX_NAME_BYTES} bytes)"
    return None


def resolve_workspace(written: str, base: Path) -> Path:
    """The workspace folder ``written`` in a pipeline in ``base``, ``~``
    expanded, as an absolute path; raises ValueError saying why it cannot be."""
    if written.lower().startswith("file://"):
        written = written[len("file://"):]
    problem = path_problem(written)
    if problem:
        raise ValueError(problem)
    try:
        return (base / Path(written).expanduser()).resolve()
    except RuntimeError:  # ~user of no known user, or a symbolic link loop
        first = written.split("/", 1)[0]
        raise ValueError(f"{shown(first)} is no user's home folder" if first.startswith("~")
                         else f"{shown(written)} cannot be resolved (a symbolic link loop?)") from None
    except OSError as exc:
        raise ValueError(f"{shown(written)} cannot be resolved: {exc.strerror or exc}") from None


#: what fpgs-flow writes at the top of a workspace, and in its runs/ and cache/ folders
_TOP = ("artifacts", "runs", "cache")
_CACHE = ("fingerprints.json", "fingerprints.tmp")


def _foreign_entry(folder: Path) -> Path | None:
    """The first entry of ``folder`` that fpgs-flow did not write, or None:
    a workspace from before the marker is adopted only when every entry is
    one of its own (artifacts/, runs/, cache/, the lock and the marker),
    every artifact folder carries the ``_meta.json`` naming its key (or is a
    run's ``.tmp-`` / ``.old-`` folder), runs/ holds run records and cache/
    the digest memo. A user folder that happens to hold ``artifacts/`` and
    ``cache/`` is not adopted (``clean`` would delete in it)."""
    from .artifacts import ArtifactStore
    from .lock import WORKSPACE_MARKER

    for entry in sorted(folder.iterdir()):
        name = entry.name
        if name in (".lock", WORKSPACE_MARKER) or name.startswith(f"{WORKSPACE_MARKER}.tmp-"):
            if entry.is_file() and not entry.is_symlink():
                continue
            return entry
        if name not in _TOP or entry.is_symlink() or not entry.is_dir():
            return entry
        if name == "runs":
            bad = next((f for f in entry.iterdir() if not (f.is_file() and not f.is_symlink() and (
                f.name == "latest" or f.suffix in (".json", ".part") or ".part-" in f.name))), None)
        elif name == "cache":
            bad = next((f for f in entry.iterdir() if not (f.is_file() and f.name in _CACHE)), None)
        else:
            bad = _foreign_artifact(entry, ArtifactStore.read_meta)
        if bad is not None:
            return bad
    return None


def _foreign_artifact(root: Path, read_meta) -> Path | None:
    """The first entry under ``artifacts/`` that is not STAGE/PART/KEY with
    its ``_meta.json`` (or a run's temporary folder)."""
    for stage_dir in sorted(root.iterdir()):
        if stage_dir.is_symlink() or not stage_dir.is_dir():
            return stage_dir
        for part in sorted(stage_dir.iterdir()):
            if part.is_symlink() or not part.is_dir():
                return part
            for art in sorted(part.iterdir()):
                if art.name.startswith((".tmp-", ".old-")) and art.is_dir() and not art.is_symlink():
                    continue
                meta = read_meta(art) if art.is_dir() and not art.is_symlink() else None
                if not isinstance(meta, dict) or meta.get("key") != art.name:
                    return art
    return None


def workspace_problem(workspace: Path, base: Path) -> str | None:
    """Why ``workspace`` (resolved) may not be the workspace of a pipeline in
    ``base``, or None. ``clean --all`` deletes under it and runs write into
    it, so it must not hold the project or a user's files."""
    from .lock import WORKSPACE_MARKER, has_workspace_marker, only_own_files

    try:
        home: Path | None = Path.home().resolve()
    except (RuntimeError, KeyError):  # no home folder known
        home = None
    where = f"{workspace}"
    if workspace.parent == workspace:
        return f"{where} is the file system root; use a folder of its own such as .fpgs"
    if workspace == home:
        return f"{where} is the home folder; use a folder of its own such as .fpgs"
    if workspace == base:
        return f"{where} is the pipeline's own folder; use a sub-folder such as .fpgs"
    if base.is_relative_to(workspace):
        return f"{where} holds the pipeline's folder {base}; use a folder of its own such as .fpgs"
    try:
        if workspace.exists():
            if not workspace.is_dir():
                return f"{where} exists and is not a folder"
            if has_workspace_marker(workspace) or only_own_files(workspace):
                return None
            foreign = _foreign_entry(workspace)
            if foreign is not None:
                return (f"{where} is a non-empty folder that is not an fpgs-flow workspace (no {WORKSPACE_MARKER} marker,"
                        f" and fpgs-flow did not write {foreign.relative_to(workspace)}); choose a new or empty folder")
    except OSError as exc:  # a name too long, a folder that cannot be listed...
        return f"{where} cannot be used: {exc.strerror or exc}"
    return None


def publish_path(base: Path, dest: str, outside_ok: bool = False) -> Path:
    """Where a (formatted) ``publish:`` destination lands: its parent folder
    resolved (symlinks followed) and the link's name. Unless ``outside_ok``,
    it must stay inside the pipeline's folder ``base``; raises ValueError."""
    target = base / dest
    if not dest.strip() or target.name in ("", ".", ".."):
        raise ValueError(f"destination {dest!r} must name a file inside the pipeline's folder")
    path = target.parent.resolve() / target.name
    if not outside_ok:
        root = base.resolve()
        lexical = Path(os.path.normpath(target))
        for p in (lexical, path):
            if p == root or not p.is_relative_to(root):
                raise ValueError(f"{dest!r} resolves to {p}, outside the pipeline's folder {root};"
                                 " set publish_outside_project: true to allow it")
    return path
