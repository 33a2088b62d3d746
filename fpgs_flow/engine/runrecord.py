"""Run records: what each run did with every task (executed / cached /
failed / skipped, with the error), written as the run goes so that a killed
run still leaves its record."""

from __future__ import annotations

import json
import os
import socket
import sys
import time
import uuid
from pathlib import Path
from typing import Any

from .states import SUMMARY, TaskStatus


class RunRecord:
    def __init__(self, workspace: Path, pipeline_path: Path, mode: str):
        self.dir = Path(workspace) / "runs"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.run_id = new_run_id()
        self.data: dict[str, Any] = {
            "run_id": self.run_id,
            "pipeline": str(pipeline_path),
            "mode": mode,
            "command": " ".join([Path(sys.argv[0]).name] + sys.argv[1:]),
            "host": socket.gethostname(),
            "started": time.time(),
            "finished": None,
            "tasks": {},
        }
        self.save()
        (self.dir / "latest").write_text(self.run_id)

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
        counts = {s.value: 0 for s in SUMMARY}
        for t in self.data["tasks"].values():
            if t["status"] in counts:
                counts[t["status"]] += 1
        return counts

    def save(self) -> None:
        path = self.dir / f"{self.run_id}.json"
        tmp = path.with_suffix(".part")
        tmp.write_text(json.dumps(self.data, indent=1, default=str))
        os.replace(tmp, path)


def new_run_id(now: float | None = None) -> str:
    """Run ids sort in start order (microseconds: two runs of one second, as
    tests and batch scripts make, used to sort by their random suffix); the
    suffix keeps runs started on two hosts at once apart."""
    now = time.time() if now is None else now
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(now)) + f".{int(now % 1 * 1e6):06d}"
    return stamp + "-" + uuid.uuid4().hex[:6]


def latest_record(workspace: Path) -> dict[str, Any] | None:
    d = Path(workspace) / "runs"
    try:
        run_id = (d / "latest").read_text().strip()
        return json.loads((d / f"{run_id}.json").read_text())
    except (OSError, ValueError):
        return None


def last_failures(workspace: Path) -> dict[str, dict[str, Any]]:
    """task id -> entry for tasks that failed in the latest run."""
    rec = latest_record(workspace) or {}
    return {k: v for k, v in rec.get("tasks", {}).items() if v.get("status") == TaskStatus.FAILED}
