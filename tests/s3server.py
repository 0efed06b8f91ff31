"""A real S3-compatible server on 127.0.0.1 for the storage tests: moto in server mode, on a free port.

:func:`s3_server` starts ``moto.server.ThreadedMotoServer`` (a werkzeug HTTP server in a thread of this
process; other processes, such as Ray workers, reach it through the port) and points the standard AWS
environment at it: ``AWS_ENDPOINT_URL``, test credentials whose secret is :data:`SECRET` (so tests can
check that it never reaches an output), ``AWS_DEFAULT_REGION``.
"""

from __future__ import annotations

import contextlib
import os
import socket
from typing import Iterator

#: The secret access key the tests use: searched for in every output.
SECRET = "priorkitTESTsecretDoNotLeak0123456789abcd"
ACCESS_KEY = "AKIAPRIORKITTEST0001"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def s3_server(monkeypatch=None) -> Iterator[str]:
    """Yields the endpoint URL of a fresh moto S3 server with the AWS environment set for it."""
    from moto.server import ThreadedMotoServer

    port = free_port()
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    endpoint = f"http://127.0.0.1:{port}"
    env = {
        "AWS_ENDPOINT_URL": endpoint,
        "AWS_ACCESS_KEY_ID": ACCESS_KEY,
        "AWS_SECRET_ACCESS_KEY": SECRET,
        "AWS_DEFAULT_REGION": "us-east-1",
        "AWS_EC2_METADATA_DISABLED": "true",
    }
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        yield endpoint
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        server.stop()


def make_bucket(name: str) -> None:
    import boto3

    boto3.client("s3", endpoint_url=os.environ["AWS_ENDPOINT_URL"]).create_bucket(Bucket=name)


def all_objects(bucket: str) -> dict[str, bytes]:
    """Every object of a bucket: key -> bytes."""
    import boto3

    client = boto3.client("s3", endpoint_url=os.environ["AWS_ENDPOINT_URL"])
    out = {}
    for page in client.get_paginator("list_objects_v2").paginate(Bucket=bucket):
        for obj in page.get("Contents", []):
            out[obj["Key"]] = client.get_object(Bucket=bucket, Key=obj["Key"])["Body"].read()
    return out
