"""One writer per workspace: an advisory lock that the OS releases when the
holder dies (so a run killed with SIGKILL never leaves a stale lock)."""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import sys
import time
import uuid
from pathlib import Path

from fpgs_flow.errors import FpgsFlowError

from fpgs_flow.os_failures import WorkspaceNotWritable


class WorkspaceLocked(FpgsFlowError, RuntimeError):
    pass


class WorkspaceLock:
    """``token`` is a fencing token, fresh for each holding: a task of this
    run commits only while the lock file still names it (see ``holds``)."""

    def __init__(self, workspace: Path):
        self.path = Path(workspace) / ".lock"
        self._fd: int | None = None
        self.token = uuid.uuid4().hex

    def __enter__(self) -> "WorkspaceLock":
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:  # read-only, no permission, full: say so in one line
            raise WorkspaceNotWritable(self.path.parent, exc) from exc
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise WorkspaceLocked(f"workspace {self.path.parent} is in use by {self.holder()}") from None
        info = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "command": " ".join(Path(sys.argv[0]).name.split() + sys.argv[1:]),
            "since": time.strftime("%Y-%m-%d %H:%M:%S"),
            "token": self.token,
        }
        try:
            os.ftruncate(fd, 0)
            os.write(fd, json.dumps(info).encode())
            os.fsync(fd)
        except OSError as exc:  # a full disk
            os.close(fd)
            raise WorkspaceNotWritable(self.path.parent, exc) from exc
        self._fd = fd
        return self

    def holder(self) -> str:
        try:
            info = json.loads(self.path.read_text())
            return f"pid {info['pid']} on {info['host']} ({info['command']}, since {info['since']})"
        except (OSError, ValueError, KeyError):
            return "another process"

    def __exit__(self, *exc: object) -> None:
        if self._fd is not None:
            os.ftruncate(self._fd, 0)
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


def holds(workspace: Path, token: str) -> bool:
    """Whether the run with fencing ``token`` still holds ``workspace``: its
    token is in the lock file. A released lock leaves the file empty, and an
    unreadable file counts as not holding (a commit is refused, never forced)."""
    try:
        info = json.loads((Path(workspace) / ".lock").read_text() or "{}")
    except (OSError, ValueError):
        return False
    return isinstance(info, dict) and info.get("token") == token


#: The file that marks a folder as an fpgs-flow workspace (``clean`` deletes
#: only in marked folders).
WORKSPACE_MARKER = ".fpgs-flow-workspace"


def only_own_files(folder: Path) -> bool:
    """Whether ``folder`` holds nothing but what fpgs-flow writes first into a
    new workspace: the lock file and the marker (or its temporary). A run that
    failed there at once (a full disk) leaves them; the folder is still new."""
    marker_tmp = f"{WORKSPACE_MARKER}.tmp-"
    return all(p.is_file() and not p.is_symlink() and (p.name in (".lock", WORKSPACE_MARKER) or p.name.startswith(marker_tmp))
               for p in Path(folder).iterdir())


def has_workspace_marker(workspace: Path) -> bool:
    """Whether ``workspace`` carries the marker written by :func:`mark_workspace`."""
    try:
        info = json.loads((Path(workspace) / WORKSPACE_MARKER).read_text())
    except (OSError, ValueError):
        return False
    return isinstance(info, dict) and info.get("tool") == "fpgs-flow"


def mark_workspace(workspace: Path) -> None:
    """Write the workspace marker (once; call under the lock). It says that
    fpgs-flow made or adopted this folder, so its tools may delete in it."""
    if has_workspace_marker(workspace):
        return
    from fpgs_flow import __version__

    path = Path(workspace) / WORKSPACE_MARKER
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    try:
        tmp.write_text(json.dumps({"tool": "fpgs-flow", "version": __version__, "created": time.strftime("%Y-%m-%d %H:%M:%S")}))
        os.replace(tmp, path)
    except OSError as exc:  # a full disk: leave no half-written marker behind
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise WorkspaceNotWritable(workspace, exc) from exc
