"""A real S3 protocol server for the object-store tests: moto's server mode
on the loopback, with a bucket and the dummy credentials every client of
the test (the test process, the CLI it starts, dask workers) reads from
the usual ``AWS_*`` variables."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from dataclasses import dataclass

#: the test credentials: a test asserts they are written nowhere
ACCESS_KEY = "AKIAFPGSFLOWTESTKEY1"
SECRET_KEY = "fpgs-flow-test-secret-do-not-write"


@dataclass
class S3Server:
    endpoint: str
    bucket: str

    @property
    def env(self) -> dict[str, str]:
        """What a process needs to reach the server as the tests' user."""
        return {"AWS_ACCESS_KEY_ID": ACCESS_KEY, "AWS_SECRET_ACCESS_KEY": SECRET_KEY, "AWS_DEFAULT_REGION": "us-east-1",
                "AWS_ENDPOINT_URL_S3": self.endpoint, "AWS_ENDPOINT_URL": self.endpoint}

    def fs(self):
        import s3fs

        return s3fs.S3FileSystem(key=ACCESS_KEY, secret=SECRET_KEY, endpoint_url=self.endpoint, skip_instance_cache=True)


@contextlib.contextmanager
def s3_server(bucket: str = "fpgs-test") -> Iterator[S3Server]:
    """Start the server, make ``bucket``, and set the ``AWS_*`` variables in
    this process for the duration (child processes inherit them)."""
    from moto.server import ThreadedMotoServer

    from fpgs_flow.engine.objectstore import forget_filesystems

    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    s3 = S3Server(f"http://{host}:{port}", bucket)
    saved = {k: os.environ.get(k) for k in s3.env}
    os.environ.update(s3.env)
    try:
        # moto's state lives in this process, shared by every server it starts:
        # each server begins empty (an earlier test's buckets and auth setting gone)
        _reset(s3.endpoint)
        forget_filesystems()
        s3.fs().mkdir(bucket)
        yield s3
    finally:
        with contextlib.suppress(Exception):  # the server may be gone with the failure being reported
            _reset(s3.endpoint)
        forget_filesystems()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        server.stop()


def _reset(endpoint: str) -> None:
    import requests

    requests.post(f"{endpoint}/moto-api/reset", timeout=30).raise_for_status()
    requests.post(f"{endpoint}/moto-api/reset-auth", data=b"inf", timeout=30).raise_for_status()


class PausableProxy:
    """A TCP relay in front of the server that can stop answering (it keeps
    accepting, and forwards nothing) and answer again: a store that hangs
    mid-run, whose data outlives the outage."""

    def __init__(self, target_port: int):
        import socket
        import threading

        self.target_port = target_port
        self.paused = threading.Event()
        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(64)
        self.port = self.sock.getsockname()[1]
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        import socket
        import threading

        while True:
            try:
                client, _ = self.sock.accept()
            except OSError:
                return
            try:
                upstream = socket.create_connection(("127.0.0.1", self.target_port))
            except OSError:
                client.close()
                continue
            for a, b in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pipe, args=(a, b), daemon=True).start()

    def _pipe(self, src, dst) -> None:
        import time

        try:
            while True:
                data = src.recv(65536)
                if not data:
                    break
                while self.paused.is_set():  # hold the bytes: the caller sees a store that does not answer
                    time.sleep(0.05)
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                try:
                    s.close()
                except OSError:
                    pass
