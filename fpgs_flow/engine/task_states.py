"""The engine's vocabulary of task states. They are ``str`` enums: a member
equals, hashes and prints as its value, so run records, ``--json`` output and
code comparing with plain strings are unchanged."""

from __future__ import annotations

from enum import Enum


class _StrEnum(str, Enum):
    __str__ = str.__str__
    __format__ = str.__format__


class TaskStatus(_StrEnum):
    """What a run did with a task (the run record's ``status``)."""

    EXECUTED = "executed"
    CACHED = "cached"
    FAILED = "failed"
    SKIPPED = "skipped"  # an upstream task failed, or its partitions are unknown
    RUNNING = "running"  # submitted, not finished yet
    PENDING = "pending"
    WOULD_RUN = "would run"  # a plan (dry run): not cached

    @property
    def finished(self) -> bool:
        """The task's outcome is known (it is not out on the cluster)."""
        return self not in (TaskStatus.RUNNING, TaskStatus.PENDING)

    @property
    def bad(self) -> bool:
        """The task has no artifact because of a failure (its or upstream)."""
        return self in (TaskStatus.FAILED, TaskStatus.SKIPPED)

    @property
    def has_artifact(self) -> bool:
        return self in (TaskStatus.EXECUTED, TaskStatus.CACHED)


#: the statuses a finished run record counts in its summary
SUMMARY = (TaskStatus.EXECUTED, TaskStatus.CACHED, TaskStatus.FAILED, TaskStatus.SKIPPED)


class RowState(_StrEnum):
    """A stage partition's state in the workspace (``fpgs-flow status``)."""

    DONE = "done"  # built by the latest run
    CACHED = "cached"  # built earlier and still valid
    FAILED = "failed"  # the latest run failed it
    MISSING = "missing"  # never built, stale or skipped
    WAITING = "waiting"  # partitions unknown yet
