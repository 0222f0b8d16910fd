"""An unreachable ``--ray-address`` is one line within a timeout, before any work (no Ray needed)."""

from __future__ import annotations

import socket
import time

import pytest

from relabel.engines import check_reachable
from relabel.errors import OutputError


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("scheme", ["", "ray://"])
def test_an_address_nothing_answers_at_is_refused_at_once(scheme):
    address = f"{scheme}127.0.0.1:{_closed_port()}"
    start = time.monotonic()
    with pytest.raises(OutputError, match=rf"--ray-address {address}: cannot connect within 2 s \(.*\); is the "):
        check_reachable(address, timeout=2.0)
    assert time.monotonic() - start < 5


@pytest.mark.parametrize("address", ["nonsense", "host:", ":6379", "host:port"])
def test_a_malformed_address_is_refused(address):
    with pytest.raises(OutputError, match="expected HOST:PORT, ray://HOST:PORT or auto"):
        check_reachable(address)


def test_a_listening_address_and_ray_names_pass():
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        check_reachable(f"127.0.0.1:{server.getsockname()[1]}", timeout=2.0)
    check_reachable("auto")
    check_reachable("local")
