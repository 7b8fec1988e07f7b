"""Byte-stream links (link.stream, gcs.link on streams): frames split at every byte offset and garbage between
them reach the ground station whole; TCP reconnects with back-off; a pty stands in for a serial port; the
per-link bandwidth budget warns once, counts and drops.  No hardware: ptys (os.openpty) and loopback TCP."""
from __future__ import annotations

import os
import random
import select
import tty

import pytest

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs.link import BandwidthMeter, Channel, GcsLink, LinkError, parse_connection
from link.stream import (Pacer, SerialTransport, TcpClientTransport, TcpServerTransport,
                         parse_serial_device)
from link.transport import TransportError
from tests.clock import SimClock


class ChunkStream:
    """A stream transport fed by the test: each `receive()` returns the next queued chunk."""

    stream = True
    local_address = ("/dev/fake", 57600)

    def __init__(self) -> None:
        self.chunks: list[bytes] = []
        self.sent: list[bytes] = []

    def send(self, data: bytes, addr) -> bool:
        self.sent.append(data)
        return True

    def receive(self, max_datagrams: int = 1024):
        out = [(c, self.local_address) for c in self.chunks[:max_datagrams]]
        del self.chunks[:max_datagrams]
        return out

    def fileno(self):
        return None

    def close(self) -> None:
        pass


def frames(n: int, sysid: int = 1) -> list[bytes]:
    enc = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
    out = []
    for i in range(n):
        out.append(mavlink.MAVLink_attitude_message(i, 0.1, -0.2, 0.3, 0.0, 0.0, 0.0).pack(enc))
        out.append(mavlink.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3).pack(enc))
    return out


def stream_link() -> tuple[GcsLink, ChunkStream]:
    t = ChunkStream()
    return GcsLink([Channel(0, parse_connection("serial:/dev/fake:57600"), t)]), t


def received(link: GcsLink) -> list[tuple[str, int]]:
    return [(m.get_type(), getattr(m, "time_boot_ms", -1)) for m, _ch, _a in link.receive()]


@pytest.mark.timeout(30)
def test_frames_split_at_every_byte_offset_with_garbage_between_reach_the_gcs_whole():
    fs = frames(3)
    # garbage between the frames, magic bytes of both versions included (false starts)
    junk = [b"", b"\x00\xfd\x07", b"\xfe\x09\x01\x02", b"\xfd\xff\x00\x00\x01\xfe\x55"]
    # the traffic that follows (a false start with a long length holds the frames behind it until as many
    # bytes have come as it claimed, at most one maximum frame: then they are rescanned and delivered)
    tail = b"".join(frames(20, sysid=2))
    stream = b"".join(j + f for j, f in zip(junk * 2, fs))
    want = [(("ATTITUDE", i) if k == 0 else ("HEARTBEAT", -1)) for i in range(3) for k in range(2)]
    for cut in range(1, len(stream)):
        link, t = stream_link()
        t.chunks = [stream[:cut], stream[cut:] + tail]
        got = received(link) + received(link)
        assert got[:6] == want and len(got) == 46, cut
        assert link.counters.frames_received == 46
        assert link.counters.dropped.total > 0  # the garbage was seen, counted and dropped
    # a frame split into single bytes
    link, t = stream_link()
    t.chunks = [bytes([b]) for b in stream + tail]
    got = []
    while t.chunks:
        got += received(link)
    assert got[:6] == want and len(got) == 46


@pytest.mark.timeout(30)
def test_random_garbage_and_random_chunking_lose_no_frame():
    rng = random.Random(7)
    fs = frames(150)
    stream = b"".join(bytes(rng.randrange(256) for _ in range(rng.randrange(12))) + f for f in fs)
    link, t = stream_link()
    k = 0
    while k < len(stream):
        n = rng.randrange(1, 40)
        t.chunks.append(stream[k:k + n])
        k += n
    got = []
    while t.chunks:
        got += received(link)
    assert [g[0] for g in got] == [("ATTITUDE" if i % 2 == 0 else "HEARTBEAT") for i in range(300)]
    assert [g[1] for g in got if g[0] == "ATTITUDE"] == list(range(150))
    assert set(link.routes) == {1}  # no garbage became a vehicle


@pytest.mark.timeout(10)
def test_stream_connection_strings():
    assert parse_connection("tcp:127.0.0.1:5760") == parse_connection("tcp:127.0.0.1:5760?budget=0")
    s = parse_connection("serial:/dev/ttyUSB0")
    assert (s.kind, s.host, s.port, s.budget_bytes_s) == ("serial", "/dev/ttyUSB0", 57600, 5760.0)
    s = parse_connection("/dev/ttyACM0,115200")
    assert (s.kind, s.host, s.port, s.budget_bytes_s) == ("serial", "/dev/ttyACM0", 115200, 11520.0)
    assert parse_connection("/dev/ttyS1:921600?budget=4000").budget_bytes_s == 4000.0
    assert parse_connection("udpin:0.0.0.0:14550?budget=20000").budget_bytes_s == 20000.0
    assert parse_connection("tcpin:0.0.0.0:5760").kind == "tcpin"
    for bad in ("serial:/dev/ttyUSB0:12345", "serial:/dev/ttyUSB0:fast", "tcp:h:0", "tcp:h", "serial:",
                "udpin:0.0.0.0:14550?budget=-1", "udpin:0.0.0.0:14550?rate=5", "/dev/ttyUSB0?budget=x"):
        with pytest.raises(LinkError):
            parse_connection(bad)
    assert parse_serial_device("/dev/pts/3") == ("/dev/pts/3", 57600)
    with pytest.raises(LinkError, match="cannot open serial device"):
        GcsLink.open(["serial:/dev/no-such-tty:57600"])


def wait_until(cond, *parts, tries: int = 2000) -> None:
    """Until cond() holds (cond polls what it needs): select on the transports' descriptors, bounded."""
    fds = [p.fileno() for p in parts]
    for _ in range(tries):
        if cond():
            return
        select.select(fds, [], [], 0.005)
    raise AssertionError("condition not reached")


def polled(*parts):
    """A condition that polls every transport (accepts, connects) and is true once all are connected."""
    def cond():
        for p in parts:
            p.receive()
        return all(p.connected_peers() for p in parts)
    return cond


@pytest.mark.timeout(20)
def test_tcp_round_trip_and_the_client_reconnects_after_the_server_returns():
    srv = TcpServerTransport(("127.0.0.1", 0))
    port = srv.local_address[1]
    cli = TcpClientTransport(("127.0.0.1", port), backoff_s=0.01, max_backoff_s=0.05)
    try:
        wait_until(polled(srv, cli), srv, cli)
        assert cli.send(b"ping", ("127.0.0.1", port))
        got = []
        wait_until(lambda: got.extend(srv.receive()) or got, srv)
        assert got[0][0] == b"ping"
        peer = got[0][1]
        assert srv.send(b"pong", peer)
        back = []
        wait_until(lambda: back.extend(cli.receive()) or back, cli)
        assert back == [(b"pong", ("127.0.0.1", port))]
        srv.close()
        wait_until(lambda: cli.receive() == [] and not cli.connected, cli)
        assert not cli.send(b"lost", ("127.0.0.1", port)) and cli.send_errors == 1
        srv = TcpServerTransport(("127.0.0.1", port))  # the vehicle restarts on its port
        wait_until(polled(srv, cli), srv, cli)
        assert cli.connects == 2 and cli.disconnects == 1
    finally:
        cli.close()
        srv.close()


@pytest.mark.timeout(10)
def test_tcp_client_backs_off_exponentially_while_refused():
    probe = TcpServerTransport(("127.0.0.1", 0))
    port = probe.local_address[1]
    probe.close()  # nobody listens there now
    clock = SimClock()  # binary fractions of a second: exact sums
    cli = TcpClientTransport(("127.0.0.1", port), backoff_s=1 / 8, max_backoff_s=1 / 2, clock=clock)
    try:
        attempts = [0.0] * cli.attempts  # the first, from the constructor
        for step in range(256):  # 2 s of fake time in steps of 1/128 s
            clock.t = step / 128
            before = cli.attempts
            cli.receive()
            if cli.attempts > before:
                attempts.append(clock.t)
            for _ in range(50):  # a refused loopback connect completes within a few polls
                if cli._pending is None:
                    break
                select.select([cli.fileno()], [], [], 0.01)
                cli.receive()
        gaps = [b - a for a, b in zip(attempts, attempts[1:])]
        assert gaps[:3] == [0.125, 0.25, 0.5] and set(gaps[3:]) == {0.5}, attempts
        assert not cli.connected and cli.connects == 0 and cli.failed_attempts == len(attempts)
    finally:
        cli.close()


def pty_pair():
    master, slave = os.openpty()
    tty.setraw(slave)
    return master, slave, os.ttyname(slave)


@pytest.mark.timeout(10)
def test_serial_on_a_pty_round_trip_pacing_and_reopen():
    master, slave, name = pty_pair()
    clock = SimClock()
    ser = SerialTransport(name, 57600, clock=clock, reopen_s=0.5)
    try:
        addr = ser.local_address
        assert addr == (name, 57600) and ser.connected_peers() == [addr]
        os.write(master, b"\xfe\x01")
        os.write(master, b"\x02\x03")
        data = b""
        for _ in range(200):
            data += b"".join(d for d, _a in ser.receive())
            if len(data) == 4:
                break
            select.select([ser.fileno()], [], [], 0.01)
        assert data == b"\xfe\x01\x02\x03"
        # pacing: at most the line rate plus one burst, whole units or nothing (20 kB/s offered for 1 s)
        unit = b"x" * 100
        out = b""
        sent = 0
        for k in range(101):
            clock.t = k * 0.01
            sent += ser.send(unit, addr) + ser.send(unit, addr)
            while select.select([master], [], [], 0)[0]:
                out += os.read(master, 65536)
        assert 5760 + 1900 <= sent * 100 <= 5760 + 2048 + 100
        assert ser.dropped_units == 202 - sent
        while len(out) < sent * 100:
            assert select.select([master], [], [], 1.0)[0]
            out += os.read(master, 65536)
        assert out == unit * sent
        # the pty's other side goes away: hang-up, then reopened once it is back
        os.close(slave)
        os.close(master)
        for _ in range(100):
            ser.receive()
            if not ser.connected_peers():
                break
            select.select([ser.fileno()], [], [], 0.01)
        assert not ser.connected_peers() and not ser.send(b"x", addr)
    finally:
        ser.close()
    with pytest.raises(TransportError, match="unsupported baud"):
        SerialTransport(name, 12345)


@pytest.mark.timeout(10)
def test_bandwidth_meter_warns_once_counts_and_drops_over_budget():
    clock = SimClock()
    m = BandwidthMeter(5760.0, clock)
    frame = 51  # a SET_ATTITUDE_TARGET (MAVLink 2, zeros trimmed)
    # 50 Hz for one vehicle: 2.55 kB/s fits 57600 baud
    for k in range(150):
        clock.t = k / 50
        assert m.offer(frame)
    assert m.take_warning() is None and 2500 < m.rate_bytes_s < 2600
    # 50 Hz for three vehicles: 7.65 kB/s does not
    for k in range(450):
        clock.t = 3.0 + k / 150
        m.offer(frame)
    w = m.take_warning()
    assert w is not None and "7.7 kB/s" in w and "5.8 kB/s" in w and m.take_warning() is None
    assert m.over_budget_windows >= 2 and m.dropped_frames > 0
    # over 3 s at 7.65 kB/s offered, what passed is the budget (plus the first burst)
    assert m.dropped_frames * frame == pytest.approx(3 * (7650 - 5760) - 0.25 * 5760, rel=0.1)
    assert BandwidthMeter(None, clock).offer(10 ** 6)


@pytest.mark.timeout(10)
def test_gcs_link_warns_once_when_a_link_cannot_carry_its_setpoints():
    clock = SimClock()
    t = ChunkStream()
    warnings = []
    ch = Channel(0, parse_connection("serial:/dev/fake:57600"), t, clock=clock)
    link = GcsLink([ch], on_warning=warnings.append)
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    t.chunks = [mavlink.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3).pack(enc)]
    link.receive()
    msg = link.mav.set_attitude_target_encode(0, 1, 1, 0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0.5)
    for k in range(1000):  # 200 Hz x 51 B = 10 kB/s on a 5.76 kB/s radio
        clock.t = k / 200
        link.send(msg, 1)
    assert len(warnings) == 1 and warnings[0].startswith("link serial:/dev/fake:57600 sends ")
    assert link.counters.not_sent["over_budget"] > 300
    assert sum(map(len, t.sent)) <= 5 * 5760 + 0.25 * 5760 + 51
    (rep,) = link.link_report()
    assert rep["connection"] == "serial:/dev/fake:57600" and rep["budget_bytes_s"] == 5760.0
    assert rep["over_budget_frames"] == link.counters.not_sent["over_budget"] and rep["over_budget_windows"] >= 3
    assert rep["peak_tx_bytes_s"] == pytest.approx(200 * 51, rel=0.02)
    assert Pacer(100.0, 10.0, clock).take(10) and not Pacer(100.0, 10.0, clock).take(11)


@pytest.mark.timeout(10)
def test_setpoint_budget_is_checked_before_flying():
    t = ChunkStream()
    link = GcsLink([Channel(0, parse_connection("serial:/dev/fake:57600"), t)])
    enc = {s: mavlink.MAVLink(None, srcSystem=s, srcComponent=1) for s in (1, 2, 3)}
    t.chunks = [mavlink.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3).pack(enc[s]) for s in (1, 2, 3)]
    link.receive()
    assert link.setpoint_budget_warnings([1], 50.0) == []  # 2.55 kB/s on 5.76
    assert link.setpoint_budget_warnings([1, 2], 50.0) == []  # 5.1 kB/s
    (w,) = link.setpoint_budget_warnings([1, 2, 3], 50.0)  # 7.65 kB/s
    assert w.startswith("link serial:/dev/fake:57600: 3 vehicles at 50 Hz need 7.") and "5.8 kB/s" in w
    (w,) = link.setpoint_budget_warnings([1], 200.0)
    assert "1 vehicle at 200 Hz" in w
    assert t.sent == []  # a prediction: nothing sent


@pytest.mark.timeout(20)
def test_gcs_tcpin_learns_a_vehicle_that_connects_and_answers_it():
    link = GcsLink.open(["tcpin:127.0.0.1:0"])
    port = link.channels[0].transport.local_address[1]
    veh = TcpClientTransport(("127.0.0.1", port), backoff_s=0.01)
    enc = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
    try:
        wait_until(lambda: veh.receive() == [] and veh.connected, veh)
        hb = mavlink.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3).pack(enc)
        got = []
        # the frame in two writes: the GCS's parser joins them
        assert veh.send(hb[:5], veh.remote) and veh.send(hb[5:], veh.remote)
        wait_until(lambda: got.extend(link.receive()) or got, *[ch.transport for ch in link.channels])
        assert [m.get_type() for m, _c, _a in got] == ["HEARTBEAT"] and 7 in link.routes
        assert link.send(link.mav.heartbeat_encode(6, 8, 0, 0, 4), 7)
        back = []
        wait_until(lambda: back.extend(veh.receive()) or back, veh)
        p = mavlink.MAVLink(None)
        assert [m.get_type() for m in p.parse_buffer(b"".join(d for d, _a in back))] == ["HEARTBEAT"]
    finally:
        veh.close()
        link.close()
