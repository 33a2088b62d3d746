"""Task hooks: functions a plugin module registers to run on the worker
before each task that is not already cached.

A hook sees the task's spec and may raise (a ``StageError`` fails that task
the way a failing stage would, so its dependents are skipped and ``resume``
re-runs it). The engine defines no hook itself; a pipeline gets one by
naming the module that registers it in ``plugins:`` (the test suite's
fault injection, ``tests/support/fault_injection.py``, is one).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .task import TaskSpec

TaskHook = Callable[["TaskSpec"], None]

_before: list[TaskHook] = []


def before_task(hook: TaskHook) -> TaskHook:
    """Register ``hook`` (usable as a decorator); a module imported twice
    registers it once."""
    if hook not in _before:
        _before.append(hook)
    return hook


def run_before_task(spec: TaskSpec) -> None:
    """Call the registered hooks in registration order; the first to raise
    stops the task."""
    for hook in list(_before):
        hook(spec)
