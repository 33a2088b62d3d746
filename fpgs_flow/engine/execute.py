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
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from .config import MAX_RETRIES, MAX_WORKERS, Pipeline, ResolvedStage, publish_path, publisher_of
from .errors import describe_error
from .lock import WorkspaceLock, mark_workspace
from .plan import Planner, Task
from .runrecord import RunRecord
from .task import PROGRESS_TOPIC, TaskSpec, execute_task

log = logging.getLogger("fpgs_flow.engine")

FAIL_ENV = "FPGS_FLOW_FAIL"

LOOPBACK = "127.0.0.1"
#: seconds between checks that the scheduler is reachable and has workers
HEALTH_EVERY = 1.0
#: seconds one such check may take before the scheduler counts as lost
HEALTH_TIMEOUT = 10.0


class ClusterLost(RuntimeError):
    """The dask scheduler, or every one of its workers, went away: the run
    stops, recording its unfinished tasks as failed with this message."""


class Reporter(Protocol):
    def stage_expanded(self, stage: str, tasks: list[Task]) -> None: ...
    def task_finished(self, task: Task, status: str, info: dict[str, Any]) -> None: ...
    def task_progress(self, task_id: str, fraction: float, message: str) -> None: ...
    def stage_skipped(self, stage: str, reason: str) -> None: ...


class NullReporter:
    def stage_expanded(self, stage: str, tasks: list[Task]) -> None:
        pass

    def task_finished(self, task: Task, status: str, info: dict[str, Any]) -> None:
        pass

    def task_progress(self, task_id: str, fraction: float, message: str) -> None:
        pass

    def stage_skipped(self, stage: str, reason: str) -> None:
        pass


@dataclass
class RunResult:
    run_id: str | None
    statuses: dict[str, str] = field(default_factory=dict)
    errors: dict[str, str] = field(default_factory=dict)
    reasons: dict[str, str] = field(default_factory=dict)
    waiting: dict[str, str] = field(default_factory=dict)  # stage -> why not expanded
    artifacts: dict[str, Path] = field(default_factory=dict)  # task id -> artifact folder
    published: dict[str, Path] = field(default_factory=dict)  # destination -> artifact output
    aborted: str | None = None  # why the run stopped early (the cluster was lost)

    def ids(self, status: str) -> list[str]:
        return [k for k, v in self.statuses.items() if v == status]

    @property
    def ok(self) -> bool:
        bad = any(v in ("failed", "skipped") for v in self.statuses.values())
        return not bad and not self.waiting and not self.aborted

    @property
    def counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for v in self.statuses.values():
            out[v] = out.get(v, 0) + 1
        return out


def _injected(spec: str | None) -> set[str]:
    return {s.strip() for s in (spec or "").split(",") if s.strip()}


def _threads(p: Pipeline, workers: int) -> int:
    if p.scheduler.threads_per_task:
        return p.scheduler.threads_per_task
    return max(1, (os.cpu_count() or 1) // max(1, workers))


class TorchThreads:
    """dask worker plugin: give each worker its share of the cores so that
    torch (and numba kernels) do not oversubscribe them."""

    name = "fpgs-flow-torch-threads"

    def __init__(self, n: int):
        self.n = n

    def setup(self, worker: Any) -> None:
        import sys

        os.environ["OMP_NUM_THREADS"] = str(self.n)
        if "numba" in sys.modules:
            import numba

            numba.set_num_threads(min(self.n, numba.config.NUMBA_NUM_THREADS))
        else:  # read when numba is first imported
            os.environ["NUMBA_NUM_THREADS"] = str(self.n)
        try:
            import torch

            torch.set_num_threads(self.n)
        except ImportError:
            pass


@contextlib.contextmanager
def dask_client(workers: int, address: str | None, threads: int):
    """A distributed Client: remote (``address``), a LocalCluster of
    ``workers`` processes, or in this process (``workers == 0``)."""
    import distributed
    from distributed.diagnostics.plugin import WorkerPlugin

    plugin_cls = type("TorchThreadsPlugin", (TorchThreads, WorkerPlugin), {})
    # task errors are reported by the engine, once, as one line each
    logging.getLogger("distributed").setLevel(logging.CRITICAL)
    # (dask's logging config gives the client its own level; a lost scheduler
    # would otherwise print a traceback of the reconnection that close() ends)
    logging.getLogger("distributed.client").setLevel(logging.CRITICAL)
    cluster = None
    # The scheduler and every worker start an HTTP server (health and
    # metrics) even without a dashboard, on 0.0.0.0 by default in this
    # process: bind it, and everything else we start, to the loopback only.
    loopback = dict(
        dashboard_address=None, worker_dashboard_address=f"{LOOPBACK}:0",
        scheduler_kwargs={"dashboard_address": f"{LOOPBACK}:0"}, silence_logs=logging.CRITICAL,
    )
    if address:
        client = distributed.Client(address, timeout="30s")
    elif workers > 0:
        cluster = distributed.LocalCluster(
            n_workers=workers, threads_per_worker=1, processes=True, host=LOOPBACK, **loopback,
        )
        client = distributed.Client(cluster)
    else:
        client = distributed.Client(processes=False, n_workers=1, threads_per_worker=1, **loopback)
    try:
        client.register_plugin(plugin_cls(threads))
        yield client
    finally:
        with contextlib.suppress(Exception):
            client.close()
        if cluster is not None:
            with contextlib.suppress(Exception):
                cluster.close()


def check_run_options(workers: int | None, retries: int | None) -> None:
    """Refuse a worker or retry count out of range (None: the pipeline's);
    the ValueError names the option, as the command line spells it."""
    for option, value, most in (("--workers", workers, MAX_WORKERS), ("--retries", retries, MAX_RETRIES)):
        if value is None:
            continue
        if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= most:
            raise ValueError(f"{option} must be a whole number from 0 to {most}, got {value!r}")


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
    check_run_options(workers, retries)
    rep = reporter or NullReporter()
    force = set(force)
    unknown = force - {s.name for s in pipeline.stages}
    if unknown:
        raise ValueError(f"--force names unknown stage(s): {', '.join(sorted(unknown))}")
    n_workers = pipeline.scheduler.workers if workers is None else workers
    address = address or pipeline.scheduler.address
    n_retries = pipeline.scheduler.retries if retries is None else retries
    threads = _threads(pipeline, n_workers)
    inject = _injected(os.environ.get(FAIL_ENV))

    if dry_run:
        return _plan_only(pipeline, force, rep)

    with WorkspaceLock(pipeline.workspace) as lock:
        mark_workspace(pipeline.workspace)  # made or adopted by fpgs-flow: `clean` may delete here
        # resume also re-hashes cached artifacts and rebuilds corrupt ones; run does not (it would read every artifact)
        planner = Planner(pipeline, force, verify=(mode == "resume"))
        planner.store.remove_incomplete()
        record = RunRecord(pipeline.workspace, pipeline.path, mode)
        result = RunResult(run_id=record.run_id)
        runner = _Runner(pipeline, planner, record, result, rep, n_workers, address, n_retries, threads, inject, force)
        runner.fence = lock.token
        try:
            runner.run()
            result.published = publish_results(pipeline, planner, result)
            if not result.aborted:
                # every task of this run has ended: what is left in .tmp-* is a
                # killed worker's partial output (its task ran again elsewhere)
                planner.store.remove_incomplete()
        finally:
            record.finish()
    return result


def publish_results(p: Pipeline, planner: Planner, result: RunResult) -> dict[str, Path]:
    """Point each ``publish:`` destination at its artifact (a relative
    symbolic link, replaced atomically) for every task that has one."""
    out: dict[str, Path] = {}
    base = p.path.parent
    for rule in p.publish:
        for t in planner.tasks.get(rule.source.stage, []):
            if result.statuses.get(t.id) not in ("executed", "cached"):
                continue
            target = t.artifact_dir / rule.source.output if rule.source.output else t.artifact_dir
            try:  # checked at load too; here with the real partition values
                dest = publish_path(base, rule.destination.format(**t.partition), p.publish_outside_project)
            except ValueError as exc:
                log.warning("publish: %s; not published", exc)
                continue
            dest.parent.mkdir(parents=True, exist_ok=True)
            if dest.exists() and not dest.is_symlink():
                log.warning("publish: %s exists and is not a link; left as it is", dest)
                continue
            if dest.is_symlink() and not _made_by_publish(dest, p.workspace):
                log.warning("publish: %s is a link that does not point into the workspace; left as it is", dest)
                continue
            _link(os.path.relpath(target, dest.parent), dest)
            out[str(dest)] = target
    return out


def _link(target: str, dest: Path) -> None:
    """Make ``dest`` a symbolic link to ``target``, atomically through a hidden
    sibling. A failure leaves no sibling behind and names ``dest`` (the path
    the user wrote), not the sibling."""
    tmp = dest.with_name(f".{dest.name}.link-{os.getpid()}")
    try:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        os.symlink(target, tmp)
        os.replace(tmp, dest)
    except OSError as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise OSError(exc.errno, exc.strerror, str(dest)) from exc


def _made_by_publish(link: Path, workspace: Path) -> bool:
    """A link that publish made points into the workspace's artifacts (even
    when that artifact has since been cleaned); any other link is the user's."""
    pointed = Path(os.path.normpath(link.parent / os.readlink(link)))
    return pointed.is_relative_to(Path(workspace) / "artifacts")


class _Runner:
    def __init__(self, p, planner, record, result, rep, workers, address, retries, threads, inject, force):
        self.p: Pipeline = p
        self.planner: Planner = planner
        self.record: RunRecord = record
        self.result: RunResult = result
        self.rep: Reporter = rep
        self.workers, self.address, self.retries, self.threads = workers, address, retries, threads
        self.inject: set[str] = inject
        self.force: set[str] = force
        self.by_id: dict[str, Task] = {}
        self.futures: dict[str, Any] = {}  # task id -> future, while running
        self.key_to_id: dict[str, str] = {}
        self._client_cm = None
        self.client = None
        self.ac = None
        self.fence: str | None = None  # the workspace lock's token, checked before each commit
        self.no_workers_timeout: float = p.scheduler.no_workers_timeout
        self.scheduler_address = ""
        self._checked_at = 0.0  # monotonic time of the last health check
        self._workers_seen = 0.0  # ... and of the last one that found a worker

    # -- client, lazily: an all-cached run never starts dask ------------------

    def _ensure_client(self) -> None:
        if self.client is not None:
            return
        import distributed

        self._client_cm = dask_client(self.workers, self.address, self.threads)
        self.client = self._client_cm.__enter__()
        self.ac = distributed.as_completed()
        self.scheduler_address = self.client.scheduler.address
        self._workers_seen = time.monotonic()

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

    def _set(self, task: Task, status: str, shown: dict[str, Any] | None = None, **info: Any) -> None:
        """Record ``status`` and ``info``; the reporter gets ``shown`` instead
        of ``info`` when given."""
        self.result.statuses[task.id] = status
        self.result.reasons[task.id] = task.reason
        self.result.artifacts[task.id] = task.artifact_dir
        if "error" in info:
            self.result.errors[task.id] = info["error"]
        self.record.set(task.id, status, stage=task.stage, partition=task.partition, key=task.key, reason=task.reason, **info)
        if status not in ("running", "pending"):
            self.rep.task_finished(task, status, info if shown is None else shown)

    def _bad(self, task_id: str) -> bool:
        return self.result.statuses.get(task_id) in ("failed", "skipped")

    def _stage_blocked(self, s: ResolvedStage) -> str | None:
        for r in s.inputs.values():
            if r.stage in self.result.waiting:
                return f"upstream {r.stage} did not run"
        for d in s.dims:
            if d in ("sequence", "style"):
                continue
            pub = publisher_of(self.p, s.name, d)
            if pub in self.planner.tasks and any(self._bad(t.id) for t in self.planner.tasks[pub]):
                return f"{pub} failed, so its {d} partitions are unknown"
        return None

    def _spec(self, t: Task, s: ResolvedStage) -> TaskSpec:
        return TaskSpec(
            task_id=t.id, stage=t.stage, stage_type=s.type.name, plugins=list(self.p.plugins),
            base=str(self.p.path.parent), params=s.params.model_dump(mode="python"), partition=t.partition,
            inputs={k: ({lk: str(lv) for lk, lv in v.items()} if isinstance(v, dict) else str(v)) for k, v in t.inputs.items()},
            key=t.key, identity=t.identity, artifact_dir=str(t.artifact_dir), outputs=list(s.type.outputs),
            dataset=self.p.dataset, partition_files={k: [str(x) for x in v] for k, v in t.partition_files.items()},
            num_threads=self.threads, force=t.stage in self.force,
            inject_failure=(t.id in self.inject or t.stage in self.inject), fence=self.fence,
        )

    def _submit(self, t: Task, s: ResolvedStage) -> None:
        self._ensure_client()
        deps = [self.futures[d] for d in t.deps if d in self.futures]
        dask_key = f"{t.stage}-{t.label}-{t.key[:12]}-{self.record.run_id}"
        fut = self.client.submit(execute_task, self._spec(t, s), *deps, key=dask_key, retries=self.retries, pure=False)
        self.futures[t.id] = fut
        self.key_to_id[dask_key] = t.id
        self.ac.add(fut)
        self._set(t, "running")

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

    def _schedule(self, pending: list[ResolvedStage]) -> None:
        while True:
            progressed = True
            while progressed:
                progressed = False
                for s in list(pending):
                    why = self._stage_blocked(s)
                    if why:
                        self.result.waiting[s.name] = why
                        self.record.set(f"{s.name}[*]", "skipped", stage=s.name, error=why)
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
        """The cluster is gone: every task still out is failed with ``reason``
        (``_classify`` then skips those whose upstream is among them); what
        was committed stays committed."""
        self.result.aborted = reason
        self.record.data["aborted"] = reason
        for task_id in list(self.futures):  # the reason is told once, by the caller
            self._set(self.by_id[task_id], "failed", shown={"error": "not finished"}, error=reason)
        self.futures.clear()
        for s in pending:
            self.result.waiting[s.name] = "the run stopped first"
            self.record.set(f"{s.name}[*]", "skipped", stage=s.name, error="the run stopped first")

    def _outstanding(self) -> bool:
        return self.ac is not None and not self.ac.is_empty()

    def _expand(self, s: ResolvedStage) -> None:
        tasks = self.planner.expand(s)
        self.rep.stage_expanded(s.name, tasks)
        for t in tasks:
            self.by_id[t.id] = t
            if t.cached:
                self._set(t, "cached", seconds=t.cached_meta.get("seconds"))
            elif any(self._bad(d) for d in t.deps):
                self._set(t, "skipped", error="an upstream task failed")
            else:
                self._submit(t, s)

    # -- waiting, with an eye on the cluster ------------------------------------

    def _next_done(self) -> Any:
        """The next finished future; raises ClusterLost rather than wait
        forever on a cluster that cannot finish anything."""
        while not self.ac.has_ready():
            self._check_cluster()
            with self.ac.thread_condition:
                self.ac.thread_condition.wait(timeout=0.2)
        return next(self.ac)

    def _lost_scheduler(self) -> ClusterLost:
        return ClusterLost(f"the dask scheduler at {self.scheduler_address} was lost")

    def _check_cluster(self) -> None:
        """Every HEALTH_EVERY s: the scheduler answers and, within
        ``no_workers_timeout``, has had a live worker."""
        now = time.monotonic()
        if now - self._checked_at < HEALTH_EVERY:
            return
        self._checked_at = now
        if self.client.status != "running":
            raise self._lost_scheduler()
        try:
            info = self.client.sync(self.client.scheduler.identity, n_workers=0, callback_timeout=HEALTH_TIMEOUT)
        except Exception:
            raise self._lost_scheduler() from None
        if info.get("n_workers", 0) > 0:
            self._workers_seen = now
        elif now - self._workers_seen > self.no_workers_timeout:
            raise ClusterLost(f"no live dask workers at {self.scheduler_address} for {self.no_workers_timeout:g} s")

    def _cancel_reason(self, fut: Any) -> str:
        """Why dask cancelled ``fut``: the engine never cancels, so a lost
        connection to the scheduler is the usual cause."""
        try:
            fut.result(timeout=HEALTH_TIMEOUT)
        except BaseException as exc:  # the cancellation is the answer
            if getattr(exc, "reason", None) == "scheduler-connection-lost":
                raise self._lost_scheduler() from None
            return f"{type(exc).__name__}: {exc}"
        return "cancelled"

    def _collect_one(self) -> None:
        fut = self._next_done()
        t = self.by_id[self.key_to_id[fut.key]]
        if fut.status == "finished":
            try:
                res = fut.result(timeout=HEALTH_TIMEOUT)
            except Exception:  # the result lives on the cluster: is it still there?
                if self.client.status != "running":
                    raise self._lost_scheduler() from None
                raise
            self.planner.published[t.id] = res.get("published", {})
            self._set(t, "executed" if res["status"] == "executed" else "cached", seconds=res.get("seconds"))
        else:
            if fut.status == "cancelled":
                error = self._cancel_reason(fut)
            else:
                exc = fut.exception()
                error = describe_error(exc)
            dep_failed = any(self._bad(d) or (d in self.futures and self.futures[d].status == "error") for d in t.deps)
            if dep_failed:
                self._set(t, "skipped", error="an upstream task failed")
            else:
                self._set(t, "failed", error=error)
        # finished dependencies are on disk: later submissions need not wait on them
        del self.futures[t.id]

    def _classify(self) -> None:
        """Errors reach the client in any order: a task whose upstream failed
        is skipped, not failed."""
        for s in self.p.stages:
            for t in self.planner.tasks.get(s.name, []):
                if self.result.statuses.get(t.id) == "failed" and any(self._bad(d) for d in t.deps):
                    self._set(t, "skipped", error="an upstream task failed")


def _plan_only(pipeline: Pipeline, force: set[str], rep: Reporter) -> RunResult:
    planner = Planner(pipeline, force, read_only=True)
    result = RunResult(run_id=None)
    for s in pipeline.stages:
        if planner.can_expand(s):
            for t in planner.expand(s):
                result.statuses[t.id] = "cached" if t.cached else "would run"
                result.reasons[t.id] = t.reason
            rep.stage_expanded(s.name, planner.tasks[s.name])
        else:
            waits = planner.waiting_on(s)
            result.waiting[s.name] = "partitions known once " + ", ".join(waits) + " has run"
    return result

