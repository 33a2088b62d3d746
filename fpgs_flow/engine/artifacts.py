"""Content-addressed artifact folders.

Layout: ``<workspace>/artifacts/<stage>/<partition>/<key>/`` holding the
stage's outputs and ``_meta.json``, which is written last. A task writes into
``<workspace>/artifacts/<stage>/<partition>/.tmp-<key>-<nonce>/`` and renames
it into place, so a folder named by a key is complete by construction; an
artifact is valid only when its ``_meta.json`` exists and names its key.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

from fpgs_flow.errors import UserInputError

from .yamlsource import shown

#: a partition value names artifact folders (``block=b000,style=x``): one
#: folder name of a few values, and each a part of an error line
MAX_PARTITION_VALUE_BYTES = 100


def partition_value_problem(value: str) -> str | None:
    """Why ``value`` cannot be a partition value (a style or sequence name,
    a block id...), or None. It becomes part of a folder name and of the
    ``dimension=value,...`` label that names the artifact, so it is one
    printable path component without the label's separators."""
    if value in ("", ".", ".."):
        return "is not a folder name"
    bad = next((c for c in value if c in "/\\,=" or not c.isprintable()), None)
    if bad is not None:
        return f"holds {shown(bad)}, which a partition value cannot (it names a folder: no '/', '\\', ',', '=' or control characters)"
    if len(value.encode("utf-8", "surrogatepass")) > MAX_PARTITION_VALUE_BYTES:
        return f"is longer than {MAX_PARTITION_VALUE_BYTES} bytes"
    return None


META_FILE = "_meta.json"


def partition_label(partition: dict[str, str]) -> str:
    """Folder-safe label of a partition: ``_`` or ``block=b000,style=x``."""
    if not partition:
        return "_"
    for k, v in partition.items():  # the rule of plan-time values (checked at load), for published ones too
        problem = partition_value_problem(v)
        if problem:
            raise UserInputError(f"partition value {shown(v)} of {k!r} {problem}")
    return ",".join(f"{k}={partition[k]}" for k in sorted(partition))


class ArtifactStore:
    def __init__(self, workspace: Path):
        self.workspace = Path(workspace)
        self.root = self.workspace / "artifacts"

    def partition_dir(self, stage: str, label: str) -> Path:
        return self.root / stage / label

    def path(self, stage: str, label: str, key: str) -> Path:
        return self.partition_dir(stage, label) / key

    @staticmethod
    def read_meta(artifact: Path) -> dict[str, Any] | None:
        try:
            return json.loads((artifact / META_FILE).read_text())
        except (OSError, ValueError):
            return None

    def valid(self, stage: str, label: str, key: str) -> dict[str, Any] | None:
        """The metadata of a complete artifact, or None."""
        meta = self.read_meta(self.path(stage, label, key))
        if meta is None or meta.get("key") != key:
            return None
        return meta

    def previous(self, stage: str, label: str) -> dict[str, Any] | None:
        """The most recently finished artifact of a stage partition (any key)."""
        d = self.partition_dir(stage, label)
        best = None
        if d.is_dir():
            for entry in d.iterdir():
                if entry.name.startswith("."):
                    continue
                meta = self.read_meta(entry)
                if meta and (best is None or meta.get("finished", 0) > best.get("finished", 0)):
                    best = meta
        return best

    @staticmethod
    def set_aside(artifact: Path) -> None:
        """Remove an artifact folder so that its key can be built again: it
        is first renamed to an ``.old-*`` name (atomic; a killed run leaves
        that name, which :meth:`remove_incomplete` deletes), then deleted."""
        old = artifact.with_name(f".old-{artifact.name}-{os.getpid()}")
        os.replace(artifact, old)
        shutil.rmtree(old, ignore_errors=True)

    def remove_incomplete(self) -> int:
        """Delete temporary folders left by killed runs (call under the lock)."""
        n = 0
        if not self.root.is_dir():
            return 0
        for stage_dir in self.root.iterdir():
            if not stage_dir.is_dir():
                continue
            for part_dir in stage_dir.iterdir():
                if not part_dir.is_dir():
                    continue
                for entry in part_dir.iterdir():
                    if entry.name.startswith((".tmp-", ".old-")):
                        shutil.rmtree(entry, ignore_errors=True)
                        n += 1
        return n


def write_meta_last(folder: Path, meta: dict[str, Any]) -> None:
    """Write the metadata file and flush it to disk: its presence marks the
    folder complete."""
    tmp = folder / (META_FILE + ".part")
    with open(tmp, "w") as f:
        json.dump(meta, f, indent=1, sort_keys=True, default=str)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, folder / META_FILE)


def commit(tmp: Path, final: Path, replace: bool = False) -> bool:
    """Rename a finished temporary folder into place. Returns False when an
    equal artifact was already there (it is kept, ``tmp`` is removed)."""
    if final.exists():
        if not replace:
            shutil.rmtree(tmp, ignore_errors=True)
            return False
        old = final.with_name(f".old-{final.name}-{os.getpid()}")
        os.replace(final, old)
        os.replace(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
        return True
    os.replace(tmp, final)
    return True
