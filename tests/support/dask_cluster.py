"""A real ``dask scheduler`` with ``dask worker`` processes on the loopback,
for the tests that run pipelines on an external cluster (started with the
flags docs/engine.md recommends, so nothing listens beyond 127.0.0.1)."""

from __future__ import annotations

import contextlib
import socket
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

BIN = Path(sys.executable).parent
LOOPBACK_ONLY = ["--host", "127.0.0.1", "--no-dashboard", "--dashboard-address", "127.0.0.1:0"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class LocalDask:
    address: str
    scheduler: subprocess.Popen
    workers: list[subprocess.Popen] = field(default_factory=list)

    @property
    def processes(self) -> list[subprocess.Popen]:
        return [self.scheduler, *self.workers]

    def stop(self) -> None:
        for pr in self.processes:
            if pr.poll() is None:
                pr.kill()
        for pr in self.processes:
            with contextlib.suppress(subprocess.TimeoutExpired):
                pr.wait(timeout=10)


def can_hide_folders() -> bool:
    """Whether this machine lets a process see an empty folder where the
    others see files (a private mount namespace: root, or user namespaces)."""
    probe = subprocess.run(["unshare", "--mount", "--propagation", "private", "true"], capture_output=True)
    return probe.returncode == 0


def _hiding(folders: list[Path], command: list[str]) -> list[str]:
    """``command`` run where each of ``folders`` is an empty tmpfs: a worker
    that cannot see the client's files, as on another machine."""
    mounts = " && ".join(f"mount -t tmpfs none '{f}'" for f in folders)
    return ["unshare", "--mount", "--propagation", "private", "sh", "-c", f'{mounts} && exec "$@"', "sh", *command]


def start_local_dask(cwd: Path, env: dict[str, str], n_workers: int = 1, worker_dirs: list[Path] | None = None,
                     hide: list[Path] | None = None) -> LocalDask:
    """Start a scheduler and ``n_workers`` single-threaded workers without
    nannies (so killing one kills it); returns once they are all connected.
    ``worker_dirs``: a folder of its own for each worker (its cwd and its
    dask local directory), for workers that share no folder with the client;
    ``hide``: folders the workers see empty (:func:`can_hide_folders`)."""
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    quiet = {"env": env, "cwd": cwd, "stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
    cluster = LocalDask(address, subprocess.Popen([str(BIN / "dask"), "scheduler", "--port", str(port), *LOOPBACK_ONLY], **quiet))
    try:
        for i in range(n_workers):
            own = {} if worker_dirs is None else {"cwd": worker_dirs[i]}
            local = [] if worker_dirs is None else ["--local-directory", str(worker_dirs[i])]
            command = [str(BIN / "dask"), "worker", address, "--nthreads", "1", "--no-nanny", *local, *LOOPBACK_ONLY]
            cluster.workers.append(subprocess.Popen(_hiding(hide, command) if hide else command, **{**quiet, **own}))
        from distributed import Client

        with Client(address, timeout="30s") as c:
            c.wait_for_workers(n_workers, timeout=60)
    except BaseException:
        cluster.stop()
        raise
    return cluster


@contextlib.contextmanager
def local_dask(cwd: Path, env: dict[str, str], n_workers: int = 1, worker_dirs: list[Path] | None = None,
               hide: list[Path] | None = None) -> Iterator[LocalDask]:
    cluster = start_local_dask(cwd, env, n_workers, worker_dirs, hide)
    try:
        yield cluster
    finally:
        cluster.stop()
