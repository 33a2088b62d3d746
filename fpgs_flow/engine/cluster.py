"""The dask side of a run: the client (local, a LocalCluster of worker
processes, or a remote scheduler) and the watch that tells a lost cluster
from a slow one."""

from __future__ import annotations

import contextlib
import logging
import os
import time
from typing import Any

from fpgs_flow import allocator
from fpgs_flow.errors import UserInputError

LOOPBACK = "127.0.0.1"
#: seconds between checks that the scheduler is reachable and has workers
HEALTH_EVERY = 1.0
#: seconds one such check may take before the scheduler counts as lost
HEALTH_TIMEOUT = 10.0


class ClusterLost(RuntimeError):
    """The dask scheduler, or every one of its workers, went away: the run
    stops, recording its unfinished tasks as failed with this message."""


class TorchThreads:
    """dask worker plugin: give each worker its share of the cores so that
    torch (and numba kernels) do not oversubscribe them."""

    name = "fpgs-flow-torch-threads"

    def __init__(self, n: int, share: bool = False):
        self.n = n
        self.share = share  # tasks set their own count at start (set_threads): numba may use every core

    @staticmethod
    def set_threads(n: int, numba_too: bool) -> None:
        """torch's threads (process-wide) and, with ``numba_too``, numba's
        for the calling thread (numba's count is per thread: a task sets it
        in its executor thread)."""
        try:
            import torch

            torch.set_num_threads(n)
        except ImportError:
            pass
        if numba_too:
            try:
                import numba
            except ImportError:
                return
            numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))

    def setup(self, worker: Any) -> None:
        import sys

        os.environ["OMP_NUM_THREADS"] = str(self.n)
        if "numba" not in sys.modules:  # read when numba is first imported
            os.environ["NUMBA_NUM_THREADS"] = str(os.cpu_count() or 1) if self.share else str(self.n)
        self.set_threads(self.n, numba_too="numba" in sys.modules)


class Allocator:
    """dask worker plugin: the malloc settings of fpgs_flow/allocator.py on
    every worker (one started elsewhere too, whatever its environment), and
    a worker's free memory given back after each task."""

    name = "fpgs-flow-allocator"

    def setup(self, worker: Any) -> None:
        allocator.apply()

    def transition(self, key: Any, start: str, finish: str, **kwargs: Any) -> None:
        if start == "executing":
            allocator.release()


def check_address(address: str) -> None:
    """Refuse a scheduler address dask cannot parse, in one line naming it
    (dask's own ValueError surfaces from deep inside the connection)."""
    from distributed.comm import parse_address, parse_host_port

    try:
        scheme, location = parse_address(address)
        if scheme in ("tcp", "tls"):
            parse_host_port(location)
    except ValueError as exc:
        raise UserInputError(f"--scheduler / scheduler.address {address!r} is not a dask scheduler address"
                             f" (tcp://HOST:PORT): {exc}") from None


@contextlib.contextmanager
def dask_client(workers: int, address: str | None, threads: int, share_threads: bool = False):
    """A distributed Client: remote (``address``), a LocalCluster of
    ``workers`` processes, or in this process (``workers == 0``)."""
    import distributed
    from distributed.diagnostics.plugin import WorkerPlugin

    plugin_cls = type("TorchThreadsPlugin", (TorchThreads, WorkerPlugin), {})
    allocator_cls = type("AllocatorPlugin", (Allocator, WorkerPlugin), {})
    # task errors are reported by the engine, once, as one line each
    logging.getLogger("distributed").setLevel(logging.CRITICAL)
    # (dask's logging config gives the client its own level; a lost scheduler
    # would otherwise print a traceback of the reconnection that close() ends)
    logging.getLogger("distributed.client").setLevel(logging.CRITICAL)
    cluster = None
    allocator.apply()  # this process: the client, and the tasks of an in-process cluster
    # The scheduler and every worker start an HTTP server (health and
    # metrics) even without a dashboard, on 0.0.0.0 by default in this
    # process: bind it, and everything else we start, to the loopback only.
    loopback = dict(
        dashboard_address=None, worker_dashboard_address=f"{LOOPBACK}:0",
        scheduler_kwargs={"dashboard_address": f"{LOOPBACK}:0"}, silence_logs=logging.CRITICAL,
    )
    if address:
        check_address(address)
        client = distributed.Client(address, timeout="30s")
    elif workers > 0:
        import dask

        # Tasks here run for minutes: dask's default saturation (1.1) hands a
        # single-threaded worker a second task while its first still runs,
        # and that one then waits although another worker is free (on the
        # city run a 4 s task waited 5 min behind the autoencoder). At 1.0 a
        # task goes to the first worker that is free.
        # dask's nanny starts workers with its own malloc settings
        # (MALLOC_TRIM_THRESHOLD_=65536): ours replace them (fpgs_flow/allocator.py)
        environ = allocator.spawn_environ(dask.config.get("distributed.nanny.pre-spawn-environ", {}))
        with dask.config.set({"distributed.scheduler.worker-saturation": 1.0,
                              "distributed.nanny.pre-spawn-environ": environ}):
            cluster = distributed.LocalCluster(
                n_workers=workers, threads_per_worker=1, processes=True, host=LOOPBACK, **loopback,
            )
        client = distributed.Client(cluster)
    else:
        client = distributed.Client(processes=False, n_workers=1, threads_per_worker=1, **loopback)
    try:
        client.register_plugin(plugin_cls(threads, share_threads))
        client.register_plugin(allocator_cls())
        yield client
    finally:
        with contextlib.suppress(Exception):
            client.close()
        if cluster is not None:
            with contextlib.suppress(Exception):
                cluster.close()


def busy_local_workers() -> int:
    """From inside a task: how many workers on this task's host have a task
    (this one included), asked of the scheduler; 1 when it cannot be asked."""
    try:
        from distributed import get_client, get_worker

        host = get_worker().address.rsplit(":", 1)[0]
        processing = get_client().processing()
    except Exception:  # not on a dask worker, or no scheduler to ask
        return 1
    return max(1, sum(1 for addr, keys in processing.items() if keys and addr.rsplit(":", 1)[0] == host))


def share_of_cores(busy: int) -> int:
    """Threads for a task that shares this host's cores with ``busy`` - 1 others."""
    return max(1, (os.cpu_count() or 1) // max(1, busy))


class ClusterWatch:
    """Waits for finished futures with an eye on the cluster: every
    HEALTH_EVERY s the scheduler must answer and, within
    ``no_workers_timeout``, have had a live worker; else ClusterLost."""

    def __init__(self, client: Any, no_workers_timeout: float):
        self.client = client
        self.address: str = client.scheduler.address
        self.no_workers_timeout = no_workers_timeout
        self._checked_at = 0.0  # monotonic time of the last health check
        self._workers_seen = time.monotonic()  # ... and of the last one that found a worker

    def lost_scheduler(self) -> ClusterLost:
        return ClusterLost(f"the dask scheduler at {self.address} was lost")

    def next_done(self, ac: Any) -> Any:
        """The next finished future of ``ac`` (a distributed.as_completed);
        raises ClusterLost rather than wait forever on a cluster that cannot
        finish anything."""
        while not ac.has_ready():
            self.check()
            with ac.thread_condition:
                ac.thread_condition.wait(timeout=0.2)
        return next(ac)

    def check(self) -> None:
        now = time.monotonic()
        if now - self._checked_at < HEALTH_EVERY:
            return
        self._checked_at = now
        if self.client.status != "running":
            raise self.lost_scheduler()
        try:
            info = self.client.sync(self.client.scheduler.identity, n_workers=0, callback_timeout=HEALTH_TIMEOUT)
        except Exception:
            raise self.lost_scheduler() from None
        if info.get("n_workers", 0) > 0:
            self._workers_seen = now
        elif now - self._workers_seen > self.no_workers_timeout:
            raise ClusterLost(f"no live dask workers at {self.address} for {self.no_workers_timeout:g} s")

    def result(self, fut: Any) -> Any:
        """A finished future's result; the result lives on the cluster, so a
        failure to fetch it with the client gone is a lost scheduler."""
        try:
            return fut.result(timeout=HEALTH_TIMEOUT)
        except Exception:
            if self.client.status != "running":
                raise self.lost_scheduler() from None
            raise

    def cancel_reason(self, fut: Any) -> str:
        """Why dask cancelled ``fut``: the engine never cancels, so a lost
        connection to the scheduler is the usual cause."""
        try:
            fut.result(timeout=HEALTH_TIMEOUT)
        except BaseException as exc:  # the cancellation is the answer
            if getattr(exc, "reason", None) == "scheduler-connection-lost":
                raise self.lost_scheduler() from None
            return f"{type(exc).__name__}: {exc}"
        return "cancelled"
