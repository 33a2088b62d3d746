"""What the benchmarks that read a pipeline's workspace share: finding a
stage's artifact file after the pipeline has run."""

from __future__ import annotations

from pathlib import Path


def newest(folder: Path, pattern: str) -> Path:
    """The newest match of ``pattern`` under ``folder`` (earlier params leave
    older artifacts beside it); exits naming the pattern when none is built."""
    found = sorted(folder.glob(pattern), key=lambda p: p.stat().st_mtime)
    if not found:
        raise SystemExit(f"{folder}: no {pattern} (run the pipeline first)")
    return found[-1]
