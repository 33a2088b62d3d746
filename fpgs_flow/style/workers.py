"""Compute threads of the streamed transfer (:class:`ChunkWorkers`).

A transfer sub-chunk is a few small matmuls (8,192 rows x 3..256 columns).
Split over torch's threads, every one of them is a parallel region whose
threads meet at barriers several times per call; on a machine whose cores are
also busy with other work, one descheduled thread stalls the other at each
barrier (a 3 -> 64 layer taking 16 ms instead of 0.1 ms). So the sub-chunks
are spread over as many threads as torch had, each running torch on one
thread: no barrier inside a sub-chunk, and each thread's working set stays
in its core's cache.
Results come back in submission order, so statistics merged from them are
the same as a sequential run's.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, TypeVar

import torch

T = TypeVar("T")
R = TypeVar("R")


class ChunkWorkers:
    """``map(fn, items)``: ``fn(item)`` on ``threads`` threads (in the
    calling thread when 1), results in order; ``submit(fn, *args)``: one
    call, a :class:`~concurrent.futures.Future`. Use as a context manager: it
    restores torch's thread count on exit."""

    def __init__(self, threads: int | None = None) -> None:
        self.threads = max(1, int(threads or torch.get_num_threads()))
        self._saved = torch.get_num_threads()
        self._pool: ThreadPoolExecutor | None = None
        if self.threads > 1:
            self._pool = ThreadPoolExecutor(self.threads, thread_name_prefix="fpgs-style", initializer=self._init)

    @staticmethod
    def _init() -> None:
        # torch's thread count is per OS thread (OpenMP, MKL), set in each worker
        torch.set_num_threads(1)

    def map(self, fn: Callable[[T], R], items: Iterable[T]) -> Iterator[R]:
        if self._pool is None:
            return (fn(it) for it in items)
        return self._pool.map(functools.partial(self._call, fn), items)

    def submit(self, fn: Callable[..., R], *args: Any) -> Future[R]:
        if self._pool is not None:
            return self._pool.submit(self._call, fn, *args)
        done: Future[R] = Future()
        done.set_result(fn(*args))  # one thread: at once, in order (an exception propagates here)
        return done

    @staticmethod
    def _call(fn: Callable[..., R], *args: Any) -> R:
        with torch.no_grad():  # grad mode is per thread: the caller's no_grad does not reach the workers
            return fn(*args)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)  # after a failure: skip the queued rest
            self._pool = None
            torch.set_num_threads(self._saved)  # the workers' set_num_threads(1) also set torch's default

    def __enter__(self) -> ChunkWorkers:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
