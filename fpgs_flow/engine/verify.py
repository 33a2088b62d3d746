"""Checking cached artifacts against the digests recorded when they were
built (``outputs_files`` / ``outputs_digest`` in ``_meta.json``).

A key says what an artifact was computed from, not that its files are still
intact: a disk error, a stray editor or a half-finished copy can change them
afterwards. ``fpgs-flow verify`` re-hashes the pipeline's current artifacts;
``resume`` does the same and rebuilds the ones that fail. Nothing here knows
what the files mean.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from .config import Pipeline
from .integrity import artifact_problem
from .plan import Planner

__all__ = ["Corrupt", "VerifyReport", "artifact_problem", "verify_pipeline"]


@dataclass
class Corrupt:
    task_id: str
    folder: Path
    problem: str


@dataclass
class VerifyReport:
    checked: int = 0
    not_built: int = 0
    corrupt: list[Corrupt] = field(default_factory=list)
    waiting: list[str] = field(default_factory=list)  # stages whose partitions are unknown

    @property
    def ok(self) -> bool:
        return not self.corrupt


def verify_pipeline(p: Pipeline) -> VerifyReport:
    """Re-hash every current artifact of the pipeline (the ones its present
    keys name) and compare with the digests recorded at build time. Writes
    nothing: works on a read-only workspace and beside a running run."""
    planner = Planner(p, read_only=True)
    report = VerifyReport()
    for s in p.stages:
        if not planner.can_expand(s):
            report.waiting.append(s.name)
            continue
        for t in planner.expand(s):
            if t.cached_meta is None:
                report.not_built += 1
                continue
            report.checked += 1
            problem = artifact_problem(t.artifact_dir, t.cached_meta)
            if problem is not None:
                report.corrupt.append(Corrupt(t.id, t.artifact_dir, problem))
    return report
