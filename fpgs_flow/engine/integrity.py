"""Whether an artifact's files are still those recorded when it was built
(``outputs_files`` / ``outputs_digest`` in ``_meta.json``): the one check
that planning, ``verify`` and ``resume`` share. Nothing here knows what the
files mean."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from .artifacts import META_FILE
from .hashing import file_sha256, tree_digest
from .objectstore import Location


def artifact_files(root: Path) -> list[str]:
    """Relative paths of the files under root (the metadata file excluded)."""
    out: list[str] = []
    for dirpath, _dirnames, filenames in os.walk(root):
        for fn in filenames:
            rel = (Path(dirpath) / fn).relative_to(root).as_posix()
            if rel != META_FILE:
                out.append(rel)
    return sorted(out)


def artifact_problem(folder: Path | Location, meta: dict[str, Any]) -> str | None:
    """The first difference between an artifact folder and its recorded
    digests, as a short phrase naming the file ("values.json differs",
    "missing result.json", "extra notes.txt"), or None when it matches.
    Artifacts built before per-file digests were recorded are checked
    against their tree digest as a whole; one with no digest passes."""
    if isinstance(folder, Location):  # an object-store workspace's artifact
        from .remote_artifacts import remote_artifact_problem

        return remote_artifact_problem(folder, meta)
    files = meta.get("outputs_files")
    if not isinstance(files, dict):
        recorded = meta.get("outputs_digest")
        if recorded is None:
            return None
        if tree_digest(folder, exclude=[META_FILE]) != recorded:
            return "contents differ from the recorded digest (built before per-file digests were kept)"
        return None
    present = set(artifact_files(folder))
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
