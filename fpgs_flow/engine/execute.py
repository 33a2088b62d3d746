"""Executing a pipeline on dask.

One dask task per stage partition. Dependencies are passed to dask as
futures, so dask schedules and places the work; the client only expands
stages whose partitions become known (a partitioner's blocks) and records
what happened. A failed task makes dask fail its dependents, which are
recorded as skipped; every other task still runs.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from fpgs_flow.errors import UserInputError

from .cluster import ClusterLost, ClusterWatch, dask_client
from fpgs_flow.os_failures import describe_error
from .lock import WorkspaceLock, mark_workspace
from .remote_lock import RemoteWorkspaceLock, mark_remote_workspace
from .shipping import Shipper
from .task_spec import task_spec
from .pipeline_model import MAX_RETRIES, MAX_WORKERS, Pipeline, ResolvedStage, publisher_of
from .plan import Planner, Task
from .publish import publish_results
from .runrecord import RunRecord
from .task_states import TaskStatus
from .task import PROGRESS_TOPIC, execute_task

log = logging.getLogger("fpgs_flow.engine")

__all__ = ["Reporter", "RunOptions", "RunResult", "check_run_options", "publish_results", "run_pipeline"]


class Reporter(Protocol):
    def stage_expanded(self, stage: str, tasks: list[Task]) -> None: ...
    def task_finished(self, task: Task, status: TaskStatus, info: dict[str, Any]) -> None: ...
    def task_progress(self, task_id: str, fraction: float, message: str) -> None: ...
    def stage_skipped(self, stage: str, reason: str) -> None: ...


class NullReporter:
    def stage_expanded(self, stage: str, tasks: list[Task]) -> None:
        pass

    def task_finished(self, task: Task, status: TaskStatus, info: dict[str, Any]) -> None:
        pass

    def task_progress(self, task_id: str, fraction: float, message: str) -> None:
        pass

    def stage_skipped(self, stage: str, reason: str) -> None:
        pass


@dataclass
class RunResult:
    run_id: str | None
    statuses: dict[str, TaskStatus] = field(default_factory=dict)
    errors: dict[str, str] = field(default_factory=dict)
    reasons: dict[str, str] = field(default_factory=dict)
    waiting: dict[str, str] = field(default_factory=dict)  # stage -> why not expanded
    artifacts: dict[str, Path] = field(default_factory=dict)  # task id -> artifact folder
    published: dict[str, Path] = field(default_factory=dict)  # destination -> artifact output
    aborted: str | None = None  # why the run stopped early (the cluster was lost)
    record_error: str | None = None  # why the run record could not be saved (a full disk)

    def ids(self, status: TaskStatus | str) -> list[str]:
        return [k for k, v in self.statuses.items() if v == status]

    @property
    def ok(self) -> bool:
        bad = any(v.bad for v in self.statuses.values())
        return not bad and not self.waiting and not self.aborted

    @property
    def counts(self) -> dict[TaskStatus, int]:
        out: dict[TaskStatus, int] = {}
        for v in self.statuses.values():
            out[v] = out.get(v, 0) + 1
        return out


@dataclass(frozen=True)
class RunOptions:
    """How one run executes its tasks, resolved from the command line and
    the pipeline's ``scheduler:``."""

    workers: int = 0  # 0: in this process
    address: str | None = None  # an existing dask scheduler
    retries: int = 0
    threads: int = 1  # torch threads per task
    #: a task takes the cores / the busy local workers at its start (see ``threads_per_task``)
    share_threads: bool = False
    #: seconds the scheduler may have no live worker before the run stops
    no_workers_timeout: float = 60.0
    force: frozenset[str] = frozenset()  # stages recomputed although cached
    mode: str = "run"  # run | resume (recorded; resume verifies cached artifacts)

    @classmethod
    def resolve(cls, p: Pipeline, *, workers: int | None = None, address: str | None = None,
                retries: int | None = None, force: Iterable[str] = (), mode: str = "run") -> RunOptions:
        """Command-line values over the pipeline's; raises UserInputError
        for an option out of range or an unknown ``--force`` stage."""
        check_run_options(workers, retries)
        force = frozenset(force)
        unknown = force - {s.name for s in p.stages}
        if unknown:
            raise UserInputError(f"--force names unknown stage(s): {', '.join(sorted(unknown))}")
        n_workers = p.scheduler.workers if workers is None else workers
        return cls(
            workers=n_workers, address=address or p.scheduler.address,
            retries=p.scheduler.retries if retries is None else retries, threads=_threads(p, n_workers),
            share_threads=p.scheduler.threads_per_task == "share" and n_workers > 0 and not (address or p.scheduler.address),
            no_workers_timeout=p.scheduler.no_workers_timeout, force=force, mode=mode,
        )


def _threads(p: Pipeline, workers: int) -> int:
    if isinstance(p.scheduler.threads_per_task, int):
        return p.scheduler.threads_per_task
    return max(1, (os.cpu_count() or 1) // max(1, workers))


def check_run_options(workers: int | None, retries: int | None, address: str | None = None) -> None:
    """Refuse a worker or retry count out of range (None: the pipeline's), or
    a scheduler address dask cannot parse; the ValueError names the option,
    as the command line spells it."""
    if address:
        from .cluster import check_address

        check_address(address)
    for option, value, most in (("--workers", workers, MAX_WORKERS), ("--retries", retries, MAX_RETRIES)):
        if value is None:
            continue
        if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= most:
            raise UserInputError(f"{option} must be a whole number from 0 to {most}, got {value!r}")


def run_pipeline(
    pipeline: Pipeline,
    *,
    workers: int | None = None,
    address: str | None = None,
    retries: int | None = None,
    force: Iterable[str] = (),
    dry_run: bool = False,
    reporter: Reporter | None = None,
    mode: str = "run",
) -> RunResult:
    """Run (or, with ``dry_run``, plan) a pipeline; cached tasks are not
    executed. Returns what happened to every task."""
    opts = RunOptions.resolve(pipeline, workers=workers, address=address, retries=retries, force=force, mode=mode)
    rep = reporter or NullReporter()
    if dry_run:
        return _plan_only(pipeline, set(opts.force), rep)

    remote = pipeline.remote
    with (RemoteWorkspaceLock(remote) if remote is not None else WorkspaceLock(pipeline.workspace)) as lock:
        # made or adopted by fpgs-flow: `clean` may delete here
        mark_remote_workspace(remote) if remote is not None else mark_workspace(pipeline.workspace)
        # resume also re-hashes cached artifacts and rebuilds corrupt ones; run does not (it would read every artifact)
        planner = Planner(pipeline, set(opts.force), verify=(opts.mode == "resume"))
        planner.store.remove_incomplete()
        record = RunRecord(remote or pipeline.workspace, pipeline.path, opts.mode, token=lock.token)
        result = RunResult(run_id=record.run_id)
        runner = _Runner(pipeline, planner, record, result, rep, opts, fence=lock.token)
        try:
            runner.run()
            result.published = publish_results(pipeline, planner, result)
            if not result.aborted:
                # every task of this run has ended: what is left in .tmp-* is a
                # killed worker's partial output (its task ran again elsewhere)
                planner.store.remove_incomplete()
        finally:
            record.finish()  # never raises: a record it cannot save is settled by its readers
            result.record_error = record.save_error
    return result


class _Runner:
    """One run's loop: expands stages as their partitions become known,
    submits their tasks to dask and records what happens to each."""

    def __init__(self, p: Pipeline, planner: Planner, record: RunRecord, result: RunResult, rep: Reporter,
                 opts: RunOptions, *, fence: str | None = None):
        self.p, self.planner, self.record, self.result, self.rep, self.opts = p, planner, record, result, rep, opts
        self.fence = fence  # the workspace lock's token, checked before each commit
        self.by_id: dict[str, Task] = {}
        self.futures: dict[str, Any] = {}  # task id -> future, while running
        self.key_to_id: dict[str, str] = {}
        self._client_cm: Any = None
        self.client: Any = None
        self.ac: Any = None
        self.watch: ClusterWatch | None = None
        #: an object-store workspace's workers see none of this machine's files: they are shipped
        self.shipper = None if p.remote is None else Shipper(
            p.remote, planner.fingerprints, p.workspace / "cache" / "shipped.json")

    # -- client, lazily: an all-cached run never starts dask ------------------

    def _ensure_client(self) -> None:
        if self.client is not None:
            return
        import distributed

        self._client_cm = dask_client(self.opts.workers, self.opts.address, self.opts.threads, self.opts.share_threads)
        self.client = self._client_cm.__enter__()
        self.ac = distributed.as_completed()
        self.watch = ClusterWatch(self.client, self.opts.no_workers_timeout)

        def on_event(event: Any) -> None:
            msg = event[1] if isinstance(event, tuple) and len(event) == 2 else event
            with contextlib.suppress(Exception):
                self.rep.task_progress(msg["task"], float(msg["fraction"]), str(msg.get("message", "")))

        with contextlib.suppress(Exception):
            self.client.subscribe_topic(PROGRESS_TOPIC, on_event)

    def _close_client(self) -> None:
        if self._client_cm is not None:
            self._client_cm.__exit__(None, None, None)
            self._client_cm = None
            self.client = None

    # -- bookkeeping ----------------------------------------------------------

    def _set(self, task: Task, status: TaskStatus, shown: dict[str, Any] | None = None, **info: Any) -> None:
        """Record ``status`` and ``info``; the reporter gets ``shown`` instead
        of ``info`` when given."""
        self.result.statuses[task.id] = status
        self.result.reasons[task.id] = task.reason
        self.result.artifacts[task.id] = task.artifact_dir
        if "error" in info:
            self.result.errors[task.id] = info["error"]
        self.record.set(task.id, status, stage=task.stage, partition=task.partition, key=task.key, reason=task.reason, **info)
        if status.finished:
            self.rep.task_finished(task, status, info if shown is None else shown)

    def _bad(self, task_id: str) -> bool:
        status = self.result.statuses.get(task_id)
        return status is not None and status.bad

    def _stage_blocked(self, s: ResolvedStage) -> str | None:
        for r in s.inputs.values():
            if r.stage in self.result.waiting:
                return f"upstream {r.stage} did not run"
        for d in s.dims:
            if d in self.p.partition_values:  # known at plan time
                continue
            pub = publisher_of(self.p, s.name, d)
            if pub in self.planner.tasks and any(self._bad(t.id) for t in self.planner.tasks[pub]):
                return f"{pub} failed, so its {d} partitions are unknown"
        return None

    def _submit(self, t: Task, s: ResolvedStage) -> None:
        self._ensure_client()
        deps = [self.futures[d] for d in t.deps if d in self.futures]
        dask_key = f"{t.stage}-{t.label}-{t.key[:12]}-{self.record.run_id}"
        spec = task_spec(self.p, s, t, self.opts, fence=self.fence, shipper=self.shipper)
        fut = self.client.submit(execute_task, spec, *deps, key=dask_key, retries=self.opts.retries, pure=False)
        self.futures[t.id] = fut
        self.key_to_id[dask_key] = t.id
        self.ac.add(fut)
        self._set(t, TaskStatus.RUNNING)

    # -- main loop ------------------------------------------------------------

    def run(self) -> None:
        pending = list(self.p.stages)
        try:
            try:
                self._schedule(pending)
            except ClusterLost as exc:
                self._abort(str(exc), pending)
            self._classify()
        finally:
            self._close_client()
            if self.shipper is not None:
                self.shipper.save()

    def _schedule(self, pending: list[ResolvedStage]) -> None:
        while True:
            progressed = True
            while progressed:
                progressed = False
                for s in list(pending):
                    why = self._stage_blocked(s)
                    if why:
                        self.result.waiting[s.name] = why
                        self.record.set(f"{s.name}[*]", TaskStatus.SKIPPED, stage=s.name, error=why)
                        self.rep.stage_skipped(s.name, why)
                        pending.remove(s)
                        progressed = True
                    elif self.planner.can_expand(s):
                        self._expand(s)
                        pending.remove(s)
                        progressed = True
            if not pending and not self._outstanding():
                return
            if not self._outstanding():  # nothing running, yet stages wait: should not happen
                for s in pending:
                    self.result.waiting[s.name] = "waits for " + ", ".join(self.planner.waiting_on(s))
                return
            self._collect_one()

    def _abort(self, reason: str, pending: list[ResolvedStage]) -> None:
        """The cluster is gone: a task still out is failed with ``reason``,
        or skipped when its upstream is among those; what was committed stays
        committed. Each task is settled (and reported) once: the futures are
        in submission order, so a task's upstream is settled before it."""
        self.result.aborted = reason
        self.record.data["aborted"] = reason
        for task_id in list(self.futures):  # the reason is told once, by the caller
            t = self.by_id[task_id]
            if any(self._bad(d) for d in t.deps):
                self._set(t, TaskStatus.SKIPPED, error="an upstream task failed")
            else:
                self._set(t, TaskStatus.FAILED, shown={"error": "not finished"}, error=reason)
        self.futures.clear()
        for s in pending:
            self.result.waiting[s.name] = "the run stopped first"
            self.record.set(f"{s.name}[*]", TaskStatus.SKIPPED, stage=s.name, error="the run stopped first")

    def _outstanding(self) -> bool:
        return self.ac is not None and not self.ac.is_empty()

    def _expand(self, s: ResolvedStage) -> None:
        tasks = self.planner.expand(s)
        self.rep.stage_expanded(s.name, tasks)
        for t in tasks:
            self.by_id[t.id] = t
            if t.cached:
                self._set(t, TaskStatus.CACHED, seconds=t.cached_meta.get("seconds"))
            elif any(self._bad(d) for d in t.deps):
                self._set(t, TaskStatus.SKIPPED, error="an upstream task failed")
            else:
                self._submit(t, s)

    # -- waiting, with an eye on the cluster ------------------------------------

    def _collect_one(self) -> None:
        assert self.watch is not None  # something was submitted
        fut = self.watch.next_done(self.ac)
        t = self.by_id[self.key_to_id[fut.key]]
        if fut.status == "finished":
            res = self.watch.result(fut)
            self.planner.published[t.id] = res.get("published", {})
            extra = {"transfer": res["transfer"]} if res.get("transfer") else {}  # an object-store workspace's bytes
            self._set(t, TaskStatus(res["status"]), seconds=res.get("seconds"), usage=res.get("usage"),
                      memory=res.get("memory"), **extra)
        else:
            if fut.status == "cancelled":
                error = self.watch.cancel_reason(fut)
            else:
                exc = fut.exception()
                error = describe_error(exc)
            dep_failed = any(self._bad(d) or (d in self.futures and self.futures[d].status == "error") for d in t.deps)
            if dep_failed:
                self._set(t, TaskStatus.SKIPPED, error="an upstream task failed")
            else:
                self._set(t, TaskStatus.FAILED, error=error)
        # finished dependencies are on disk: later submissions need not wait on them
        del self.futures[t.id]

    def _classify(self) -> None:
        """Errors reach the client in any order: a task whose upstream failed
        is skipped, not failed."""
        for s in self.p.stages:
            for t in self.planner.tasks.get(s.name, []):
                if self.result.statuses.get(t.id) == TaskStatus.FAILED and any(self._bad(d) for d in t.deps):
                    self._set(t, TaskStatus.SKIPPED, error="an upstream task failed")


def _plan_only(pipeline: Pipeline, force: set[str], rep: Reporter) -> RunResult:
    planner = Planner(pipeline, force, read_only=True)
    result = RunResult(run_id=None)
    for s in pipeline.stages:
        if planner.can_expand(s):
            for t in planner.expand(s):
                result.statuses[t.id] = TaskStatus.CACHED if t.cached else TaskStatus.WOULD_RUN
                result.reasons[t.id] = t.reason
            rep.stage_expanded(s.name, planner.tasks[s.name])
        else:
            waits = planner.waiting_on(s)
            result.waiting[s.name] = "partitions known once " + ", ".join(waits) + " has run"
    return result

