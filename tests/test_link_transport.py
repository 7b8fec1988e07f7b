"""link.transport: the in-memory network, UDP on loopback, the free-port helpers and the real-time GC guard."""
from __future__ import annotations

import gc
import socket

import pytest

from link.transport import (MemoryNetwork, RealtimeGc, TransportError, UdpTransport, free_udp_port,
                            free_udp_port_block, parse_host_port)


@pytest.mark.timeout(10)
def test_memory_network_delivers_in_order_and_counts_drops():
    net = MemoryNetwork()
    a, b = net.endpoint(("a", 1)), net.endpoint(("b", 2))
    assert a.send(b"1", ("b", 2)) and a.send(b"2", ("b", 2))
    assert not a.send(b"x", ("nobody", 3)) and net.dropped == 1 and a.send_errors == 1
    assert b.receive() == [(b"1", ("a", 1)), (b"2", ("a", 1))] and b.receive() == []
    with pytest.raises(TransportError):
        net.endpoint(("a", 1))


@pytest.mark.timeout(10)
def test_udp_loopback_round_trip_and_unreachable_peer_is_counted_not_raised():
    with UdpTransport(("127.0.0.1", 0)) as a, UdpTransport(("127.0.0.1", 0)) as b:
        assert a.send(b"hello", b.local_address)
        got = []
        for _ in range(1000):  # bounded: the datagram is on loopback already
            got += b.receive()
            if got:
                break
        assert got == [(b"hello", a.local_address)]
        dead = free_udp_port()
        for _ in range(3):  # ICMP port unreachable comes back as an error on a later call: never raised
            a.send(b"x", ("127.0.0.1", dead))
            a.receive()
        assert a.sent >= 2


@pytest.mark.timeout(10)
def test_free_port_block_is_bindable_and_bad_addresses_are_clear_errors():
    base = free_udp_port_block(5)
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(5)]
    try:
        for i, s in enumerate(socks):
            s.bind(("127.0.0.1", base + i))
    finally:
        for s in socks:
            s.close()
    assert parse_host_port("127.0.0.1:14550") == ("127.0.0.1", 14550)
    for bad in ("14550", "host:", "host:abc", "host:70000"):
        with pytest.raises(TransportError):
            parse_host_port(bad)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        with pytest.raises(TransportError, match="cannot bind"):
            UdpTransport(taken.getsockname())


@pytest.mark.timeout(10)
def test_realtime_gc_freezes_the_heap_for_the_loop_and_releases_it():
    assert gc.get_freeze_count() == 0
    with RealtimeGc():
        assert gc.get_freeze_count() > 1000  # everything alive before the loop is out of the collector's way
    assert gc.get_freeze_count() == 0


@pytest.mark.timeout(20)
def test_a_port_block_never_overlaps_a_kernel_chosen_port():
    """A block is drawn below the kernel's ephemeral range, so a socket bound to port 0 afterwards (the
    ground station's own port, chosen while the SITL has not bound its block yet) can never land in it."""
    from link.transport import _ephemeral_floor, free_tcp_port_block

    floor = _ephemeral_floor()
    for _ in range(100):
        base = free_udp_port_block(10)
        assert 1024 <= base and base + 9 < floor
        assert free_tcp_port_block(5, step=10) + 40 < floor
