"""The resident memory of this process while one task runs (issue 34): its
RSS at the start and end, and the peak in between. A worker lives for many
tasks, so its ``ru_maxrss`` is a lifetime maximum; the peak of one task is
sampled by a thread instead, and taken from ``ru_maxrss`` exactly when the
task raised that maximum (then the maximum is the task's). Never part of a key."""

from __future__ import annotations

import resource
import sys
import threading
from types import TracebackType
from typing import Any

import psutil

#: seconds between two samples: a spike shorter than this can be missed
INTERVAL_S = 0.05


def _max_rss_bytes() -> int:
    """This process's lifetime peak RSS (``ru_maxrss``: KiB on Linux, bytes on macOS)."""
    value = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(value) if sys.platform == "darwin" else int(value) * 1024


class PeakRSS:
    """``with PeakRSS() as m: ...`` then ``m.as_dict()``. The sampling thread
    is a daemon and stops when the block ends, by an exception too."""

    def __init__(self, interval: float = INTERVAL_S) -> None:
        self.interval = interval
        self._process = psutil.Process()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.start_rss = self.end_rss = self.peak_rss = 0
        self._max_before = 0
        self.from_kernel = False

    def _rss(self) -> int:
        return int(self._process.memory_info().rss)

    def _sample(self) -> None:
        while not self._stop.wait(self.interval):
            try:
                rss = self._rss()
            except psutil.Error:  # the process is going away: keep what was seen
                return
            self.peak_rss = max(self.peak_rss, rss)  # one writer (this thread) until it is joined

    def __enter__(self) -> PeakRSS:
        self._max_before = _max_rss_bytes()
        self.start_rss = self.peak_rss = self._rss()
        self._thread = threading.Thread(target=self._sample, name="fpgs-flow-peak-rss", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self.end_rss = self._rss()
        self.peak_rss = max(self.peak_rss, self.end_rss)
        max_after = _max_rss_bytes()
        if max_after > self._max_before:  # the task set the process's record: that record is its peak
            self.peak_rss, self.from_kernel = max(self.peak_rss, max_after), True

    def as_dict(self) -> dict[str, Any]:
        """The figures of ``_meta.json`` and the run record (bytes)."""
        return {
            "peak_rss_bytes": self.peak_rss,
            "start_rss_bytes": self.start_rss,
            "end_rss_bytes": self.end_rss,
            # "ru_maxrss": exact; "sampled": every interval_s, a shorter spike can be missed
            "peak_from": "ru_maxrss" if self.from_kernel else "sampled",
            "interval_s": self.interval,
        }
