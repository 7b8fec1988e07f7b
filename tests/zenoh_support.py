"""Helpers of the Zenoh tests: free TCP ports, a swarm-router process, a TLS certificate made with openssl.

Every session a test opens is closed in `finally`; every process it starts is stopped (and reaped) in `finally`.
"""
from __future__ import annotations

import contextlib
import selectors
import shutil
import subprocess
import sys
import time
from pathlib import Path

from link.transport import free_tcp_port  # noqa: F401 (the Zenoh tests import it from here)
from tests.processes import stop

ROOT = Path(__file__).resolve().parents[1]


@contextlib.contextmanager
def router(endpoint: str | None = None):
    """A `swarm-router` process listening on `endpoint` (default a free tcp/127.0.0.1 port); yields the
    endpoint once the router says it listens."""
    endpoint = endpoint or f"tcp/127.0.0.1:{free_tcp_port()}"
    cmd = [sys.executable, "-m", "link.zenoh_router", "--listen", endpoint]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        line = proc.stdout.readline()  # bounded by the test's timeout
        assert line.startswith("swarm-router: listening on"), line + proc.stdout.read()
        yield endpoint
    finally:
        stop(proc)
        proc.stdout.close()


def make_tls(tmp_path: Path) -> tuple[Path, Path, Path]:
    """A CA and a server certificate for localhost / 127.0.0.1 signed by it: (ca.pem, server.pem, server.key)."""
    openssl = shutil.which("openssl")
    if openssl is None:
        import pytest

        pytest.skip("openssl is not installed (apt-get install openssl)")
    d = tmp_path / "tls"
    d.mkdir(exist_ok=True)

    def run(*args: str) -> None:
        subprocess.run([openssl, *args], cwd=d, check=True, capture_output=True, timeout=60)

    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
        "-subj", "/CN=quadswarm test CA")
    run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "server.key", "-out", "server.csr",
        "-subj", "/CN=localhost")
    (d / "ext.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    run("x509", "-req", "-in", "server.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
        "-out", "server.pem", "-days", "2", "-extfile", "ext.cnf")
    return d / "ca.pem", d / "server.pem", d / "server.key"


def tls_configs(tmp_path: Path) -> tuple[Path, Path]:
    """(listener config, connector config) JSON5 files: the listening session's certificate and key, and the
    connecting sessions' trust in the CA that signed it."""
    ca, cert, key = make_tls(tmp_path)
    server = tmp_path / "router.json5"
    server.write_text('{ transport: { link: { tls: { listen_certificate: "%s", listen_private_key: "%s" } } } }\n'
                      % (cert, key))
    client = tmp_path / "client.json5"
    client.write_text('{ transport: { link: { tls: { root_ca_certificate: "%s" } } } }\n' % ca)
    return server, client


def wait_until(cond, what: str, transport=None, timeout_s: float = 5.0):
    """Until cond() is true, sleeping on the transport's descriptor (or in 5 ms steps) up to timeout_s."""
    sel = selectors.DefaultSelector()
    fd = transport.fileno() if transport is not None else None
    if fd is not None:
        sel.register(fd, selectors.EVENT_READ)
    deadline = time.monotonic() + timeout_s
    try:
        while not (r := cond()):
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"timed out waiting for {what}")
            if fd is not None:
                sel.select(min(left, 0.05))
            else:
                time.sleep(min(left, 0.005))
        return r
    finally:
        sel.close()
