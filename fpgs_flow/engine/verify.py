"""Checking cached artifacts against the digests recorded when they were
built (``outputs_files`` / ``outputs_digest`` in ``_meta.json``).

A key says what an artifact was computed from, not that its files are still
intact: a disk error, a stray editor or a half-finished copy can change them
afterwards. ``fpgs-flow verify`` re-hashes the pipeline's current artifacts;
``resume`` does the same and rebuilds the ones that fail. Nothing here knows
what the files mean.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .artifacts import META_FILE
from .config import Pipeline
from .hashing import file_sha256, tree_digest


def _listing(root: Path) -> list[str]:
    """Relative paths of the files under root (the metadata file excluded)."""
    out: list[str] = []
    for dirpath, _dirnames, filenames in os.walk(root):
        for fn in filenames:
            rel = (Path(dirpath) / fn).relative_to(root).as_posix()
            if rel != META_FILE:
                out.append(rel)
    return sorted(out)


def artifact_problem(folder: Path, meta: dict[str, Any]) -> str | None:
    """The first difference between an artifact folder and its recorded
    digests, as a short phrase naming the file ("values.json differs",
    "missing result.json", "extra notes.txt"), or None when it matches.
    Artifacts built before per-file digests were recorded are checked
    against their tree digest as a whole; one with no digest passes."""
    files = meta.get("outputs_files")
    if not isinstance(files, dict):
        recorded = meta.get("outputs_digest")
        if recorded is None:
            return None
        if tree_digest(folder, exclude=[META_FILE]) != recorded:
            return "contents differ from the recorded digest (built before per-file digests were kept)"
        return None
    present = set(_listing(folder))
    for rel in sorted(present | set(files)):
        if rel not in present:
            return f"missing {rel}"
        if rel not in files:
            return f"extra {rel}"
        try:
            digest = file_sha256(folder / rel)
        except OSError as exc:
            return f"{rel} unreadable ({exc.strerror or exc})"
        if digest != files[rel]:
            return f"{rel} differs"
    return None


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
    from .plan import Planner  # plan imports this module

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
