"""Run records: what each run did with every task (executed / cached /
failed / skipped, with the error), written as the run goes so that a killed
run still leaves its record.

A record is small (one compact JSON document) and replaced atomically. A
record that cannot be written (a full disk) never stops the run: the run
ends, says so, and the record on disk stays unfinished. Readers treat the
unfinished record of a run that is gone (killed, or it could not save its
end) as over: its tasks that were out are failed, never ``running``."""

from __future__ import annotations

import contextlib
import json
import os
import socket
import sys
import time
import uuid
from pathlib import Path
from typing import Any

from fpgs_flow.os_failures import with_path

from fpgs_flow.os_failures import describe_error
from . import objectstore as obj
from .objectstore import Location
from .remote_lock import lock_alive
from .task_states import SUMMARY, TaskStatus

#: the error of a task that was out when its run ended without recording its end
UNFINISHED = "the run ended before this task finished (it was killed, or its record could not be saved)"


class RunRecord:
    """``workspace``: a folder, or an object-store workspace's Location (its
    records are objects under ``runs/``, each PUT whole)."""

    def __init__(self, workspace: Path | Location, pipeline_path: Path, mode: str, token: str | None = None):
        self.workspace = workspace if isinstance(workspace, Location) else Path(workspace)
        self.dir = self.workspace / "runs"
        self.run_id = new_run_id()
        #: why the last save failed (None: the record on disk is current)
        self.save_error: str | None = None
        self.data: dict[str, Any] = {
            "run_id": self.run_id,
            "pipeline": str(pipeline_path),
            "mode": mode,
            "command": " ".join([Path(sys.argv[0]).name] + sys.argv[1:]),
            "host": socket.gethostname(),
            "pid": os.getpid(),
            "lock": token,  # the workspace lock's token: the run is alive while the lock names it
            "started": time.time(),
            "finished": None,
            "tasks": {},
        }
        if token is not None:  # under the lock: no other run is alive, so an unfinished latest record is over
            close_dead_record(self.workspace)
        try:
            if isinstance(self.dir, Path):
                self.dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            self.save_error = describe_error(exc)
            return
        if self.save():
            with contextlib.suppress(OSError):  # a stale pointer names an older, finished record
                _write_atomic(self.dir / "latest", self.run_id)

    @property
    def path(self) -> Path | Location:
        return self.dir / f"{self.run_id}.json"

    def set(self, task_id: str, status: TaskStatus | str, **info: Any) -> None:
        status = TaskStatus(status)  # refuses a status the engine does not know
        assert status is not TaskStatus.WOULD_RUN, "a plan writes no run record"
        entry = self.data["tasks"].setdefault(task_id, {})
        entry.update(info, status=status.value)
        self.save()

    def finish(self) -> None:
        self.data["finished"] = time.time()
        self.data["summary"] = self.summary()
        self.save()

    def summary(self) -> dict[str, int]:
        return summary_of(self.data)

    def save(self) -> bool:
        """Write the record; False (and ``save_error``) when it cannot be
        written. Never raises an OSError: the run goes on, and the next save
        tries again (a disk may get space back)."""
        try:
            _write_atomic(self.path, json.dumps(self.data, separators=(",", ":"), default=str))
        except OSError as exc:
            self.save_error = describe_error(with_path(exc, self.path))
            return False
        self.save_error = None
        return True


def _write_atomic(path: Path | Location, text: str) -> None:
    """Replace ``path`` with ``text`` through a temporary beside it; a failed
    write removes the temporary and leaves ``path`` as it was (an object is
    put whole)."""
    if isinstance(path, Location):
        obj.put(path, text.encode())
        return
    tmp = path.with_name(f".{path.name}.part-{os.getpid()}")
    try:
        with open(tmp, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except OSError as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if exc.filename is None or Path(os.fsdecode(exc.filename)) == tmp:
            exc.filename, exc.filename2 = str(path), None  # the user's name, not the temporary's
        raise


def summary_of(record: dict[str, Any]) -> dict[str, int]:
    counts = {s.value: 0 for s in SUMMARY}
    for t in record.get("tasks", {}).values():
        if t.get("status") in counts:
            counts[t["status"]] += 1
    return counts


def new_run_id(now: float | None = None) -> str:
    """Run ids sort in start order (microseconds: two runs of one second, as
    tests and batch scripts make, used to sort by their random suffix); the
    suffix keeps runs started on two hosts at once apart."""
    now = time.time() if now is None else now
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(now)) + f".{int(now % 1 * 1e6):06d}"
    return stamp + "-" + uuid.uuid4().hex[:6]


def run_alive(workspace: Path | Location, record: dict[str, Any]) -> bool:
    """Whether the run of an unfinished ``record`` may still be going: the
    workspace's lock file names its token, and the holder's process exists
    (on this host) or holds the lock (on another). A released lock leaves the
    file empty; a killed run leaves its token but no process. On an object
    store: the lock object names its token and its heartbeat is fresh."""
    if isinstance(workspace, Location):
        try:
            return lock_alive(workspace, record.get("lock"))
        except obj.StoreError:
            return False
    lock = Path(workspace) / ".lock"
    try:
        info = json.loads(lock.read_text() or "{}")
    except (OSError, ValueError):
        return False
    if not isinstance(info, dict) or not info.get("token"):
        return False
    token = record.get("lock")
    if token is not None and info["token"] != token:
        return False  # a later run holds (or held) the workspace
    if info.get("host") == socket.gethostname() and isinstance(info.get("pid"), int):
        try:
            os.kill(info["pid"], 0)
        except ProcessLookupError:
            return False
        except OSError:  # exists, owned by someone else
            return True
        return True
    return _lock_held(lock)


def _lock_held(lock: Path) -> bool:
    """Probe the advisory lock of another host's run (a shared workspace)."""
    import fcntl

    try:
        fd = os.open(lock, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    except OSError:
        return False
    else:
        fcntl.flock(fd, fcntl.LOCK_UN)
        return False
    finally:
        os.close(fd)


def settle(record: dict[str, Any], alive: bool) -> dict[str, Any]:
    """``record`` as its readers should see it: an unfinished record of a run
    that is gone has its running and pending tasks failed (``UNFINISHED``),
    ``ended`` set and its summary counted."""
    if record.get("finished") is not None or alive:
        return record
    for entry in record.get("tasks", {}).values():
        if entry.get("status") in (TaskStatus.RUNNING, TaskStatus.PENDING):
            entry["status"] = TaskStatus.FAILED.value
            entry["error"] = UNFINISHED
    record["ended"] = "unfinished"
    record["summary"] = summary_of(record)
    return record


def _read_text(path: Path | Location) -> str:
    """The file's or object's text; OSError when there is none."""
    if isinstance(path, Location):
        data = obj.read_bytes(path)
        if data is None:
            raise FileNotFoundError(path.url)
        return data.decode()
    return path.read_text()


def _latest_path(workspace: Path | Location) -> Path | Location | None:
    d = workspace / "runs" if isinstance(workspace, Location) else Path(workspace) / "runs"
    try:
        return d / f"{_read_text(d / 'latest').strip()}.json"
    except (OSError, UnicodeDecodeError):
        return None


def latest_record(workspace: Path | Location) -> dict[str, Any] | None:
    """The latest run's record, settled (see :func:`settle`), or None."""
    path = _latest_path(workspace)
    try:
        rec = json.loads(_read_text(path)) if path is not None else None
    except (OSError, ValueError):
        return None
    if not isinstance(rec, dict):
        return None
    return settle(rec, rec.get("finished") is None and run_alive(workspace, rec))


def close_dead_record(workspace: Path | Location) -> None:
    """Write the latest record's end when its run died before writing it
    (call under the workspace lock: then no other run is alive). Best effort:
    readers settle such a record themselves."""
    path = _latest_path(workspace)
    try:
        rec = json.loads(_read_text(path)) if path is not None else None
    except (OSError, ValueError):
        return
    if isinstance(rec, dict) and rec.get("finished") is None and path is not None:
        with contextlib.suppress(OSError):
            _write_atomic(path, json.dumps(settle(rec, alive=False), separators=(",", ":"), default=str))
