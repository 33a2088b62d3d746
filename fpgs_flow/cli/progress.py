"""Progress display for runs: one bar per stage (its partitions), the
running task's own progress in the bar's text, and one line per finished
task. Events arrive from dask workers through the client, so this works the
same in-process, on a LocalCluster and on a remote cluster."""

from __future__ import annotations

import threading
import time
from typing import Any, Callable

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

#: seconds between two progress lines of one task when the output is not a
#: terminal (a log file, a batch job): a live bar draws nothing there
LINE_INTERVAL_S = 30.0


class ProgressLines:
    """Progress as plain lines, at most one per key every ``interval``
    seconds (and always the first and the finished one), for output that is
    not a terminal, where rich's live bars print nothing until they stop."""

    def __init__(self, emit: Callable[[str], None], interval: float = LINE_INTERVAL_S,
                 clock: Callable[[], float] = time.monotonic):
        self.emit, self.interval, self.clock = emit, interval, clock
        self._last: dict[str, float] = {}

    def update(self, key: str, fraction: float, message: str) -> None:
        now = self.clock()
        last = self._last.get(key)
        if last is not None and fraction < 1.0 and now - last < self.interval:
            return
        self._last[key] = now
        self.emit(f"{key + ' ' if key else ''}{fraction * 100:3.0f}% {message}".rstrip())


STATUS_STYLE = {"executed": "green", "cached": "cyan", "failed": "bold red", "skipped": "yellow"}


class RichReporter:
    def __init__(self, enabled: bool = True, dry_run: bool = False):
        self.console = Console(stderr=True)
        self.enabled = enabled
        self.dry_run = dry_run
        self._progress: Progress | None = None
        self._bars: dict[str, Any] = {}
        self._stage_of: dict[str, str] = {}
        self._lock = threading.Lock()
        self._lines = None
        if not self.console.is_terminal:  # a log: whole lines, not wrapped at rich's default 80 columns
            self.console.soft_wrap = True
            if enabled and not dry_run:
                self._lines = ProgressLines(lambda t: self.console.print(escape(t), highlight=False))

    def __enter__(self) -> "RichReporter":
        if self.enabled and not self.dry_run:
            self._progress = Progress(
                TextColumn("{task.fields[stage]:>14s}"),
                BarColumn(),
                MofNCompleteColumn(),
                TimeElapsedColumn(),
                TextColumn("{task.description}"),
                console=self.console,
                transient=False,
            )
            self._progress.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._progress is not None:
            self._progress.stop()

    def _print(self, text: str) -> None:
        (self._progress.console if self._progress else self.console).print(text, highlight=False)

    def stage_expanded(self, stage: str, tasks: list) -> None:
        with self._lock:
            for t in tasks:
                self._stage_of[t.id] = stage
            if self.dry_run:
                for t in tasks:
                    verdict = "[cyan]cached[/]" if t.cached else f"[yellow]would run[/] ({escape(t.reason)})"
                    self._print(f"{escape(t.id)}: {verdict}")
                return
            if self._progress is not None:
                self._bars[stage] = self._progress.add_task("", total=len(tasks), stage=stage)

    def task_finished(self, task: Any, status: str, info: dict[str, Any]) -> None:
        with self._lock:
            style = STATUS_STYLE.get(status, "white")
            secs = info.get("seconds")
            extra = f" {secs:.1f} s" if isinstance(secs, (int, float)) and status == "executed" else ""
            why = f" ({task.reason})" if status == "executed" else ""
            err = f": {info['error']}" if info.get("error") else ""
            if status != "cached":
                self._print(f"[{style}]{status:8s}[/] {escape(task.id + extra + why + err)}")
            bar = self._bars.get(task.stage)
            if self._progress is not None and bar is not None:
                self._progress.update(bar, advance=1, description="")

    def task_progress(self, task_id: str, fraction: float, message: str) -> None:
        with self._lock:
            bar = self._bars.get(self._stage_of.get(task_id, ""))
            if self._progress is not None and bar is not None:
                label = task_id.split("[", 1)[-1].rstrip("]")
                self._progress.update(bar, description=escape(f"{label} {fraction * 100:3.0f}% {message}"))
            if self._lines is not None:
                self._lines.update(task_id, fraction, message)

    def stage_skipped(self, stage: str, reason: str) -> None:
        with self._lock:
            self._print(f"[yellow]skipped [/] {escape(stage + '[*]: ' + reason)}")
