"""One run per object-store workspace: a lock object kept by compare and swap.

No store releases a lock when its holder dies, so the holder renews a
heartbeat in the lock object (``If-Match`` on the ETag it wrote last), and a
lock whose heartbeat is older than ``stale_after`` seconds is taken over the
same way. A holder that finds its lock taken (its swap fails) has lost the
workspace: ``holds`` is then false for its token and no task of its run
commits (the fencing of :mod:`.lock`, on the store).
"""

from __future__ import annotations

import json
import os
import socket
import sys
import threading
import time
import uuid
from pathlib import Path

from . import objectstore as obj
from .lock import WORKSPACE_MARKER, WorkspaceLocked
from .objectstore import Location

LOCK_OBJECT = ".lock"
#: seconds between heartbeats, and the age at which a lock counts as its dead holder's
HEARTBEAT_S = float(os.environ.get("FPGS_FLOW_LOCK_HEARTBEAT_S", "10"))
STALE_AFTER_S = float(os.environ.get("FPGS_FLOW_LOCK_STALE_S", "60"))


class RemoteWorkspaceLock:
    """``with RemoteWorkspaceLock(loc) as lock:`` holds the workspace;
    ``lock.token`` is the fencing token of :func:`holds`."""

    def __init__(self, workspace: Location, heartbeat_s: float = HEARTBEAT_S, stale_after_s: float = STALE_AFTER_S):
        self.workspace = workspace
        self.loc = workspace / LOCK_OBJECT
        self.token = uuid.uuid4().hex
        self.heartbeat_s, self.stale_after_s = heartbeat_s, stale_after_s
        self._tag: str | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.lost = False

    def _info(self) -> bytes:
        return json.dumps({
            "pid": os.getpid(), "host": socket.gethostname(),
            "command": " ".join(Path(sys.argv[0]).name.split() + sys.argv[1:]),
            "since": time.strftime("%Y-%m-%d %H:%M:%S"), "beat": time.time(), "token": self.token,
        }).encode()

    def __enter__(self) -> "RemoteWorkspaceLock":
        if not obj.put_new(self.loc, self._info()):
            current = obj.read_json(self.loc)
            tag = obj.etag(self.loc)
            fresh = isinstance(current, dict) and time.time() - float(current.get("beat", 0)) < self.stale_after_s
            if fresh or tag is None or not obj.put_if_match(self.loc, self._info(), tag):
                raise WorkspaceLocked(f"workspace {self.workspace.url} is in use by {holder(current)}")
        self._tag = obj.etag(self.loc)
        self._thread = threading.Thread(target=self._beat, name="fpgs-flow-lock-heartbeat", daemon=True)
        self._thread.start()
        return self

    def _beat(self) -> None:
        while not self._stop.wait(self.heartbeat_s):
            try:
                if self._tag is None or not obj.put_if_match(self.loc, self._info(), self._tag):
                    self.lost = True  # taken over: this run's tasks no longer commit
                    return
                self._tag = obj.etag(self.loc)
            except obj.StoreError:
                continue  # a store that does not answer for a moment: try at the next beat

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=self.heartbeat_s + 5)
        if not self.lost and holds(self.workspace, self.token):
            obj.delete(self.loc)


def holder(info: object) -> str:
    if isinstance(info, dict) and "pid" in info:
        return f"pid {info['pid']} on {info.get('host')} ({info.get('command')}, since {info.get('since')})"
    return "another process"


def holds(workspace: Location, token: str) -> bool:
    """Whether the run with fencing ``token`` still holds ``workspace``."""
    try:
        info = obj.read_json(workspace / LOCK_OBJECT)
    except obj.StoreError:
        return False  # unreadable counts as not holding: a commit is refused, never forced
    return isinstance(info, dict) and info.get("token") == token


def lock_alive(workspace: Location, token: str | None) -> bool:
    """Whether a run with ``token`` holds the workspace and still beats."""
    info = obj.read_json(workspace / LOCK_OBJECT)
    return (isinstance(info, dict) and token is not None and info.get("token") == token
            and time.time() - float(info.get("beat", 0)) < STALE_AFTER_S)


def mark_remote_workspace(workspace: Location) -> None:
    """The workspace marker, as on disk (``clean`` deletes only where it is)."""
    from fpgs_flow import __version__

    obj.put_new(workspace / WORKSPACE_MARKER, json.dumps(
        {"tool": "fpgs-flow", "version": __version__, "created": time.strftime("%Y-%m-%d %H:%M:%S")}).encode())
