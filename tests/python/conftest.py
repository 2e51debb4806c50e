"""Fixtures shared by the Python tests."""

import logging
import socket

import pytest


@pytest.fixture(scope="module")
def s3_server():
    """A moto S3 server on 127.0.0.1 on a free port; its endpoint URL."""
    try:
        from moto.server import ThreadedMotoServer
    except ImportError as e:
        pytest.fail(f"no S3 server to test against: {e} (tests/python/requirements.txt "
                    "lists moto[s3], flask and flask-cors)")
    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    yield f"http://127.0.0.1:{port}"
    server.stop()
