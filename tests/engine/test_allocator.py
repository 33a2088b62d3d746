"""The malloc settings of fpgs_flow/allocator.py (issue 35): under dask's
own (``MALLOC_TRIM_THRESHOLD_=65536``) every freed buffer of 128 KiB or more
went back to the kernel and was faulted in again when next allocated; with
ours a buffer freed and allocated again reuses its pages, in this process
and in every worker of a LocalCluster."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest

from fpgs_flow import allocator

pytestmark = pytest.mark.skipif(allocator._glibc() is None, reason="the settings are glibc's")

#: faults per round of allocating ``count`` buffers (4 MiB: 1,024 pages),
#: touching and freeing them, in the calling thread or in a new one (a task
#: runs in a worker's thread)
ROUNDS = textwrap.dedent("""
    import ctypes, resource, threading
    def faults_per_round(size=4 << 20, count=1, thread=False, rounds=10):
        if thread:
            out = []
            t = threading.Thread(target=lambda: out.append(faults_per_round(size, count, rounds=rounds)))
            t.start()
            t.join()
            return out[0]
        libc = ctypes.CDLL("libc.so.6")
        libc.malloc.restype = ctypes.c_void_p
        libc.free.argtypes = [ctypes.c_void_p]
        def one():
            buffers = [libc.malloc(size) for _ in range(count)]
            for p in buffers:
                ctypes.memset(p, 1, size)
            for p in buffers:
                libc.free(p)
        one()
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        for _ in range(rounds):
            one()
        return (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / rounds
""")


def test_apply_stops_the_refaulting_of_dasks_setting():
    script = ROUNDS + textwrap.dedent("""
        from fpgs_flow import allocator
        print(faults_per_round())
        assert allocator.apply()
        print(faults_per_round(), faults_per_round(40 << 20, count=2, thread=True))
    """)
    env = {**os.environ, "MALLOC_TRIM_THRESHOLD_": "65536"}  # as dask's nanny starts a worker
    out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, check=True).stdout
    under_dask, ours, two_in_a_thread = map(float, out.split())
    assert under_dask >= 1000, under_dask  # every page of the buffer, every round
    assert ours < 10, ours
    # 80 MiB at once overflow a per-thread heap (64 MiB), whose extra heap
    # glibc unmaps when it empties: one heap for every thread (ARENA_MAX)
    assert two_in_a_thread < 10, two_in_a_thread


def test_local_cluster_workers_start_with_the_settings():
    from fpgs_flow.engine.cluster import dask_client

    namespace: dict = {}
    exec(ROUNDS, namespace)
    with dask_client(1, None, 1) as client:
        environ = client.run(lambda: {k: os.environ.get(k) for k in allocator.ENVIRON})
        faults = [client.submit(namespace["faults_per_round"], size, count, pure=False).result()
                  for size, count in ((4 << 20, 1), (40 << 20, 2))]
    assert list(environ.values()) == [allocator.ENVIRON]
    assert max(faults) < 10, faults
