"""A workspace on an object store (``s3://``, ``gs://``, ``az://``,
``memory://``, any fsspec URL), reached through fsspec.

Object stores have no rename and no advisory lock, so what a local workspace
gets from ``os.replace`` and ``flock`` comes here from conditional writes:
create-only puts (``If-None-Match: *``) and compare-and-swap on an ETag
(``If-Match``). :func:`put_new` and :func:`put_if_match` are the only two
primitives the commit protocol and the lock rely on; docs/storage.md says
which store gives which guarantee.

Credentials never pass through here as text: they come from the store's
usual environment (``AWS_*``, profiles) or ``storage_options`` in the
pipeline, and an error names the URL only.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fpgs_flow.errors import FpgsFlowError

#: "s3://", "gs://", ...: a URL, not a folder name with a colon
URL_PATTERN = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*://")


class StoreError(FpgsFlowError, OSError):
    """The object store refused or did not answer; one line naming the URL."""


#: libraries whose exceptions are the store (or the way to it) failing, not a bug of ours
_STORE_LIBRARIES = ("botocore", "aiobotocore", "aiohttp", "s3fs", "gcsfs", "adlfs", "google", "azure", "fsspec", "obstore")


def is_store_failure(exc: BaseException) -> bool:
    """Whether ``exc`` is the store refusing or not answering (an OSError,
    or an exception of a store library), not a bug to show in full."""
    return isinstance(exc, (OSError, TimeoutError)) or (
        isinstance(exc, Exception) and type(exc).__module__.split(".", 1)[0] in _STORE_LIBRARIES)


def store_failure(loc: "Location", exc: BaseException) -> BaseException:
    """What to raise for ``exc``: a one-line StoreError for a store failure,
    the exception itself otherwise."""
    return loc.error(exc) if is_store_failure(exc) else exc


def is_url(text: str) -> bool:
    return bool(URL_PATTERN.match(str(text)))


def _secretless(text: str, options: dict[str, Any]) -> str:
    """``text`` with every string value of ``options`` (keys, secrets,
    tokens) blanked: a store's own message may echo what it was given."""
    out = str(text)
    for v in _strings(options):
        if len(v) >= 4:
            out = out.replace(v, "***")
    return re.sub(r"(?i)(signature|credential|x-amz-security-token)=[^&\s]+", r"\1=***", out)


def _strings(value: Any) -> list[str]:
    if isinstance(value, str):
        return [value]
    if isinstance(value, dict):
        return [s for v in value.values() for s in _strings(v)]
    if isinstance(value, (list, tuple)):
        return [s for v in value for s in _strings(v)]
    return []


def describe_store_error(exc: BaseException, url: str, options: dict[str, Any] | None = None) -> str:
    """One line for ``exc`` raised while using ``url``: what the store said,
    in its own words where they are short, never a credential."""
    name = type(exc).__name__
    if isinstance(exc, FileNotFoundError):
        what = "not found (no such bucket or object)"
    elif isinstance(exc, PermissionError) or "accessdenied" in name.lower() or "invalidaccesskey" in str(exc).lower():
        what = "access denied (check the credentials: AWS_* variables, profile or storage_options)"
    elif "credential" in name.lower():
        what = "no credentials found (set the AWS_* variables, a profile, or storage_options)"
    elif isinstance(exc, (TimeoutError,)) or "timeout" in name.lower() or "timed out" in str(exc).lower():
        what = "the store did not answer in time"
    elif "connect" in name.lower() or "connect" in str(exc).lower():
        what = "cannot connect to the store"
    else:
        msg = " ".join(str(exc).split())
        what = f"{name}: {msg[:200]}" if msg else name
    return f"{url}: {_secretless(what, options or {})}"


@dataclass(frozen=True)
class Location:
    """A folder on an object store: its URL and the fsspec options that
    open it. ``options`` stays in memory (it may hold credentials): it is
    not part of ``repr``, of a key, or of anything written down."""

    url: str
    options: dict[str, Any] = field(default_factory=dict, repr=False, compare=False, hash=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "url", self.url.rstrip("/"))

    @property
    def scheme(self) -> str:
        return self.url.split("://", 1)[0].lower()

    def child(self, *parts: str) -> "Location":
        return Location("/".join([self.url, *(p.strip("/") for p in parts if p)]), self.options)

    # a Location stands where the engine holds a local artifact folder (a
    # Task's artifact_dir), so it answers the few Path operations used there
    def __truediv__(self, part: str) -> "Location":
        return self.child(part)

    def __str__(self) -> str:
        return self.url

    def __fspath__(self) -> str:  # a stage that tried to open it locally fails at once, naming it
        raise StoreError(f"{self.url}: an object-store location is not a local path")

    @property
    def name(self) -> str:
        return self.url.rsplit("/", 1)[-1]

    def fs(self) -> Any:
        return _Guarded(self.url, _filesystem(self.scheme, self.options))

    @property
    def path(self) -> str:
        """The location in the filesystem's own terms (``bucket/prefix``)."""
        return _filesystem(self.scheme, self.options)._strip_protocol(self.url)

    def error(self, exc: BaseException) -> StoreError:
        return StoreError(describe_store_error(exc, self.url, self.options))


#: seconds a call that moves no bulk data (a listing, a record, a HEAD) may take
#: before the store counts as not answering; transfers get this plus 1 s per MB
STORE_TIMEOUT_S = float(os.environ.get("FPGS_FLOW_STORE_TIMEOUT_S", "60"))
_SMALL_CALLS = {"cat_file", "info", "pipe_file", "rm", "ls", "find", "exists", "glob", "mkdir"}
_TRANSFERS = {"put_file", "get_file"}
#: store (scheme://bucket) -> when it last failed to answer: calls fail at once for a while after
_DOWN: dict[str, float] = {}


class _Guarded:
    """An fsspec filesystem whose calls end: each runs under a deadline,
    and once a store has not answered, further calls in this process fail
    at once for ``STORE_TIMEOUT_S`` (a run that lost its store ends instead
    of waiting out every call's retries in turn)."""

    def __init__(self, url: str, fs: Any):
        self._url, self._fs = url, fs
        self._store = "/".join(url.split("/", 3)[:3])

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self._fs, name)
        if name not in _SMALL_CALLS and name not in _TRANSFERS:
            return attr

        def call(*args: Any, **kwargs: Any) -> Any:
            since = _DOWN.get(self._store)
            if since is not None and time.time() - since < STORE_TIMEOUT_S:
                raise StoreError(f"{self._url}: the store did not answer (since {time.strftime('%H:%M:%S', time.localtime(since))})")
            limit = STORE_TIMEOUT_S
            if name == "put_file":
                limit += os.path.getsize(args[0]) / 1e6
            elif name == "get_file":
                limit = None  # its size is unknown here; the library's read timeout bounds each read
            done: dict[str, Any] = {}

            def run() -> None:
                try:
                    done["value"] = attr(*args, **kwargs)
                except BaseException as exc:  # handed to the caller's thread
                    done["error"] = exc
            worker = threading.Thread(target=run, daemon=True)
            worker.start()
            worker.join(limit)
            if worker.is_alive():
                _DOWN[self._store] = time.time()
                raise StoreError(f"{self._url}: the store did not answer within {limit:.0f} s")
            if "error" in done:
                exc = done["error"]
                if is_store_failure(exc) and not isinstance(exc, (FileNotFoundError, FileExistsError, PermissionError)) \
                        and _unanswered(exc):
                    _DOWN[self._store] = time.time()
                raise exc
            _DOWN.pop(self._store, None)
            return done.get("value")
        return call


def _unanswered(exc: BaseException) -> bool:
    text = f"{type(exc).__name__} {exc}".lower()
    return any(w in text for w in ("timeout", "timed out", "connect", "unreachable", "reset by peer"))


_FILESYSTEMS: dict[str, Any] = {}
_FS_LOCK = threading.Lock()


def _filesystem(scheme: str, options: dict[str, Any]) -> Any:
    """One fsspec filesystem per scheme and options in each process (a
    worker reuses its connections from task to task)."""
    import fsspec

    cache_key = scheme + ":" + hashlib.sha256(json.dumps(options, sort_keys=True, default=str).encode()).hexdigest()
    with _FS_LOCK:
        fs = _FILESYSTEMS.get(cache_key)
        if fs is None:
            try:
                fs = fsspec.filesystem(scheme, **options)
            except (ImportError, ValueError) as exc:  # no s3fs / gcsfs installed, an unknown scheme
                raise StoreError(f"{scheme}://: {_secretless(' '.join(str(exc).split()), options)}") from None
            _FILESYSTEMS[cache_key] = fs
    return fs


def forget_filesystems() -> None:
    """Drop this process's open filesystems and what it noted of stores that
    did not answer, fsspec's own instance cache too: the next call opens them
    again from the environment as it is now (its ``AWS_*`` variables changed,
    as when tests start one local server after another)."""
    with _FS_LOCK:
        for fs in _FILESYSTEMS.values():
            type(fs).clear_instance_cache()
        _FILESYSTEMS.clear()
        _DOWN.clear()


# -- reading and writing whole objects ----------------------------------------


def read_bytes(loc: Location) -> bytes | None:
    """The object's bytes, or None when there is none."""
    try:
        return loc.fs().cat_file(loc.path)
    except FileNotFoundError:
        return None
    except Exception as exc:
        raise store_failure(loc, exc) from None


def read_json(loc: Location) -> Any:
    data = read_bytes(loc)
    if data is None:
        return None
    try:
        return json.loads(data)
    except ValueError:
        return None


def etag(loc: Location) -> str | None:
    """The object's ETag (what :func:`put_if_match` compares), or None."""
    fs = loc.fs()
    try:
        fs.invalidate_cache(loc.path)  # an ETag compared for a swap must be the store's current one
        info = fs.info(loc.path)
    except FileNotFoundError:
        return None
    except Exception as exc:
        raise store_failure(loc, exc) from None
    tag = info.get("ETag") or info.get("etag")
    if tag is None:  # stores without ETags (memory, file): the content's digest stands in
        data = read_bytes(loc)
        return None if data is None else hashlib.md5(data).hexdigest()
    return str(tag)


def put(loc: Location, data: bytes) -> None:
    """Write an object whole (an object store's PUT is atomic)."""
    try:
        loc.fs().pipe_file(loc.path, data)
    except Exception as exc:
        raise store_failure(loc, exc) from None


def _precondition_failed(exc: BaseException) -> bool:
    """Whether a conditional write was refused (HTTP 412), as s3fs reports it."""
    return "pre-condition" in str(exc) or "PreconditionFailed" in str(exc)


def put_new(loc: Location, data: bytes) -> bool:
    """Create the object only if there is none (``If-None-Match: *``);
    False when one was there. The primitive of commits and of the lock."""
    try:
        loc.fs().pipe_file(loc.path, data, mode="create")
    except FileExistsError:
        return False
    except Exception as exc:
        if _precondition_failed(exc):
            return False
        raise store_failure(loc, exc) from None
    return True


def put_if_match(loc: Location, data: bytes, tag: str) -> bool:
    """Replace the object only while its ETag is ``tag`` (compare and swap);
    False when another writer changed it first. On S3 this is the store's
    own ``If-Match``; stores without it compare then write (not atomic:
    docs/storage.md)."""
    fs = loc.fs()
    if loc.scheme in ("s3", "s3a"):
        try:
            fs.pipe_file(loc.path, data, IfMatch=tag)
        except Exception as exc:
            if _precondition_failed(exc) or isinstance(exc, FileNotFoundError):
                return False
            raise store_failure(loc, exc) from None
        return True
    if etag(loc) != tag:
        return False
    put(loc, data)
    return True


def delete(loc: Location, recursive: bool = False) -> None:
    try:
        loc.fs().rm(loc.path, recursive=recursive)
    except FileNotFoundError:
        pass
    except Exception as exc:
        raise store_failure(loc, exc) from None


def list_names(loc: Location) -> list[str]:
    """The names directly under ``loc`` (objects and prefixes), sorted;
    empty when there are none."""
    fs = loc.fs()
    try:
        entries = fs.ls(loc.path, detail=False, refresh=True) if loc.scheme in ("s3", "s3a", "gs", "gcs") else fs.ls(loc.path, detail=False)
    except FileNotFoundError:
        return []
    except Exception as exc:
        raise store_failure(loc, exc) from None
    base = loc.path.rstrip("/")
    return sorted({e.rstrip("/")[len(base) + 1:].split("/", 1)[0] for e in entries if e.rstrip("/") != base})


# -- folders --------------------------------------------------------------------


def upload_folder(local: Path, loc: Location, files: list[str]) -> int:
    """Upload ``files`` (paths relative to ``local``) under ``loc``; the
    number of bytes sent."""
    fs = loc.fs()
    sent = 0
    for rel in files:
        src = Path(local) / rel
        try:
            fs.put_file(str(src), f"{loc.path}/{rel}")
        except Exception as exc:
            raise store_failure(loc.child(rel), exc) from None
        sent += src.stat().st_size
    return sent


def download_file(loc: Location, dest: Path) -> int:
    """Fetch one object into ``dest`` (through a temporary beside it); its
    size."""
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(f".{dest.name}.part-{os.getpid()}-{threading.get_ident()}")
    try:
        loc.fs().get_file(loc.path, str(tmp))
        os.replace(tmp, dest)
    except Exception as exc:
        tmp.unlink(missing_ok=True)
        raise store_failure(loc, exc) from None
    return dest.stat().st_size
