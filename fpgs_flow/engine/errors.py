"""How the engine words a failed task, and the error of a workspace it
cannot write (read-only, no permission, full)."""

from __future__ import annotations

from pathlib import Path

from fpgs_flow.oserrors import os_error_message, plain_cause


class WorkspaceNotWritable(OSError):
    """The workspace (its folder or lock file) cannot be created or written.
    An OSError, so that callers catching those still do; keeps the errno."""

    def __init__(self, workspace: str | Path, cause: OSError):
        super().__init__(cause.errno, cause.strerror, cause.filename)
        self.workspace = Path(workspace)
        self.message = f"cannot write the workspace {self.workspace}: {plain_cause(cause.errno)}"

    def __str__(self) -> str:
        return self.message


def plain_os_message(exc: BaseException) -> str | None:
    """An OS error in plain words naming the path, or None where the
    exception's own text says it better (not an OSError, a missing file)."""
    if isinstance(exc, WorkspaceNotWritable):
        return exc.message
    return os_error_message(exc) if isinstance(exc, OSError) else None


def describe_error(exc: BaseException) -> str:
    """One line for a task's exception: OS errors in plain words naming the
    path ("no space left on device while writing PATH"), anything else as
    ``Type: message``."""
    return plain_os_message(exc) or f"{type(exc).__name__}: {exc}"
