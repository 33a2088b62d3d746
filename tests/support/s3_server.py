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

    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    s3 = S3Server(f"http://{host}:{port}", bucket)
    saved = {k: os.environ.get(k) for k in s3.env}
    os.environ.update(s3.env)
    try:
        s3.fs().mkdir(bucket)
        yield s3
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        server.stop()
