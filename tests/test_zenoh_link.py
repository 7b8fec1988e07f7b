"""The Zenoh link (link.zenoh_transport) in one process: safe config defaults, the key layout, routing by key
(one vehicle, the whole group), each sample parsed as a datagram on both sides, the key as the binding,
liveliness loss, and a one-line error (never a hang) when the endpoint is unreachable.

Sessions meet over tcp on 127.0.0.1 (a listening peer; no router needed in one process); every session is
closed in `finally`."""
from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs.link import GcsLink, LinkError, parse_connection
from link.transport import TransportError
from link.zenoh_transport import (MAX_SAMPLE_BYTES, ZenohGroupTransport, ZenohOptions, ZenohVehicleLink, build_config, down_key,
                                  open_session, parse_target, up_key)
from tests.zenoh_support import ROOT, free_tcp_port, wait_until as _wait

pytestmark = pytest.mark.network


def cfg_value(cfg, key):
    return json.loads(cfg.get_json(key))


def test_config_defaults_are_safe():
    c = build_config(ZenohOptions(connect=("tcp/127.0.0.1:7447",)))
    assert cfg_value(c, "scouting/multicast/enabled") is False
    assert cfg_value(c, "listen/endpoints") == []  # never Zenoh's default of every interface
    assert cfg_value(c, "mode") == "client"
    assert cfg_value(c, "connect/endpoints") == ["tcp/127.0.0.1:7447"]
    assert cfg_value(c, "connect/exit_on_failure") is True and cfg_value(c, "connect/timeout_ms") == 5000
    p = build_config(ZenohOptions(listen=("tcp/127.0.0.1:7447",), lease_s=1.0))
    assert cfg_value(p, "mode") == "peer" and cfg_value(p, "listen/endpoints") == ["tcp/127.0.0.1:7447"]
    assert cfg_value(p, "transport/link/tx/lease") == 1000
    with pytest.raises(TransportError, match="endpoint"):
        build_config(ZenohOptions())
    with pytest.raises(TransportError, match="mode"):
        build_config(ZenohOptions(connect=("tcp/127.0.0.1:1",), mode="broker"))


def test_config_file_is_the_base(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "peer", queries_default_timeout: 12345, // a comment: JSON5\n'
                 '  listen: { endpoints: ["tcp/127.0.0.1:0"] } }')
    c = build_config(ZenohOptions(connect=("tcp/127.0.0.1:7447",), config_file=str(f)))
    assert cfg_value(c, "mode") == "peer" and cfg_value(c, "queries_default_timeout") == 12345
    assert cfg_value(c, "scouting/multicast/enabled") is False  # ours unless the file says otherwise
    assert cfg_value(c, "listen/endpoints") == ["tcp/127.0.0.1:0"]
    (tmp_path / "bad.json5").write_text("{ mode: ")
    with pytest.raises(TransportError, match="bad.json5"):
        build_config(ZenohOptions(connect=("tcp/127.0.0.1:7447",), config_file=str(tmp_path / "bad.json5")))


def test_connection_strings():
    assert parse_target("tcp/127.0.0.1:7447") == ("swarm", ("tcp/127.0.0.1:7447",))
    assert parse_target("alpha@tcp/10.0.0.1:7447,tls/h:7448") == ("alpha", ("tcp/10.0.0.1:7447", "tls/h:7448"))
    spec = parse_connection("zenoh:alpha@tcp/127.0.0.1:7447")
    assert spec.kind == "zenoh" and str(spec) == "zenoh:alpha@tcp/127.0.0.1:7447"
    for bad in ("zenoh:", "zenoh:127.0.0.1:7447", "zenoh:a/b@tcp/127.0.0.1:1", "zenoh:*@tcp/127.0.0.1:1"):
        with pytest.raises(LinkError):
            parse_connection(bad)
    assert up_key("g", 7) == "quadswarm/g/7/up" and down_key("g", 0) == "quadswarm/g/*/down"


def _frames(sysid: int, n: int, compid: int = 1) -> list[bytes]:
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    return [mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, i, 3, 3)
            .pack(mav) for i in range(n)]


@pytest.fixture
def pair():
    """A listening vehicle link (peer) and a ground station's link to it (client), group 'g'."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    vlink = ZenohVehicleLink(ZenohOptions(listen=(ep,), lease_s=1.0), "g")
    try:
        gcs = GcsLink.open([f"zenoh:g@{ep}"])
        try:
            yield vlink, gcs
        finally:
            gcs.close()
    finally:
        vlink.close()


@pytest.mark.timeout(30)
def test_routing_by_key_samples_as_datagrams_and_the_key_as_binding(pair):
    from agents.mavlink_endpoint import MavlinkEndpoint

    vlink, gcs = pair
    v1, v2 = vlink.transport(1), vlink.transport(2)
    ch = gcs.channels[0]
    tr = ch.transport
    _wait(lambda: tr.alive >= {1, 2}, "both liveliness tokens", tr)
    # one sample with three frames; then one frame split over two samples: each sample is a datagram, so the two
    # halves are two faults (counted, dropped), and the next whole frame is intact, not eaten by the first half
    f1 = _frames(1, 5)
    assert v1.send(b"".join(f1[:3]), vlink.gcs_address)
    v1.send(f1[3][:7], vlink.gcs_address)
    v1.send(f1[3][7:], vlink.gcs_address)
    v1.send(f1[4], vlink.gcs_address)
    # a frame of sysid 9 on vehicle 2's key: counted and dropped, vehicle 2's own frame kept
    v2.send(_frames(9, 1)[0] + _frames(2, 1)[0], vlink.gcs_address)
    got: list = []
    _wait(lambda: got.extend(gcs.receive()) or len(got) >= 5, "five frames", tr)
    assert sorted((m.get_srcSystem(), m.custom_mode) for m, _c, _a in got) == [(1, 0), (1, 1), (1, 2), (1, 4), (2, 0)]
    assert gcs.counters.refused["wrong_key"] == 1 and gcs.counters.dropped.total == 2
    assert gcs.counters.dropped["truncated"] == 1, gcs.counters.dropped.nonzero()
    assert gcs.routes[1] == (ch, ("quadswarm/g", 1)) and 9 not in gcs.routes
    # garbage keys and oversized samples are counted and dropped before they reach a queue
    s = vlink._shared.session
    s.put("quadswarm/g/x/up", b"\xfd")
    s.put("quadswarm/g/3/up", bytes(MAX_SAMPLE_BYTES + 1))
    _wait(lambda: gcs.receive() == [] and tr.bad_keys == 1 and tr.dropped == 1, "the two drops")
    # down: one vehicle by its key, broadcasts (target 0) to every vehicle of the group in one put
    e1, e2 = MavlinkEndpoint(v1, 1, gcs_address=vlink.gcs_address), MavlinkEndpoint(v2, 2)
    assert gcs.send(gcs.mav.command_long_encode(2, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0), 2)
    assert gcs.send(gcs.mav.heartbeat_encode(6, 8, 0, 0, 4))
    assert tr.sent == 2
    rx1, rx2 = [], []
    _wait(lambda: (rx1.extend(e1.receive(0.0)), rx2.extend(e2.receive(0.0))) and len(rx1) >= 1 and len(rx2) >= 2,
          "the command and the broadcast heartbeat")
    assert [m.get_type() for m, _ in rx1] == ["HEARTBEAT"]
    assert sorted(m.get_type() for m, _ in rx2) == ["COMMAND_LONG", "HEARTBEAT"]
    assert e1.counters.bad.total == 0 and e2.counters.bad.total == 0
    # the vehicle side too: a sample that ends inside a frame (anyone can put on a vehicle's key) is a truncated
    # datagram, and the ground station's next frame is not eaten by it
    frame = gcs.pack(gcs.mav.heartbeat_encode(6, 8, 0, 0, 4))
    tr.send(frame[:5], ("quadswarm/g", 1))
    tr.send(frame, ("quadswarm/g", 1))
    rx1.clear()
    _wait(lambda: rx1.extend(e1.receive(0.0)) or rx1, "the whole frame")
    assert len(rx1) == 1 and e1.counters.bad["truncated"] == 1
    # the endpoint sends to the one group address: one put per flush
    e1.send(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3))
    e1.flush(0.0)
    assert v1.sent == 5


@pytest.mark.timeout(30)
def test_liveliness_loss_and_no_revival_by_a_late_frame(pair):
    vlink, gcs = pair
    v1, v2 = vlink.transport(1), vlink.transport(2)
    tr = gcs.channels[0].transport
    _wait(lambda: tr.alive >= {1, 2}, "both tokens", tr)
    v1.send(_frames(1, 1)[0], vlink.gcs_address)
    _wait(lambda: gcs.receive(), "a frame of vehicle 1", tr)
    assert gcs.take_lost() == []
    v1.close()
    lost: list = []
    _wait(lambda: lost.extend(gcs.take_lost()) or lost, "vehicle 1's loss", tr)
    assert lost == [1] and tr.alive == {2}
    # a frame on vehicle 1's key after its token went (one still in flight) is dropped, not a revival
    vlink._shared.session.put(up_key("g", 1), _frames(1, 1)[0])
    _wait(lambda: gcs.receive() == [] and tr.after_loss == 1, "the late frame's drop")
    # a vehicle that comes back (a new token) is heard again
    v1b = vlink.transport(1)
    _wait(lambda: 1 in tr.alive, "vehicle 1's new token", tr)
    v1b.send(_frames(1, 1)[0], vlink.gcs_address)
    _wait(lambda: gcs.receive(), "vehicle 1 again", tr)
    # vehicle 2 was never routed here (never sent a frame): its loss is not this link's to report
    v2.close()
    _wait(lambda: tr.alive == {1}, "vehicle 2's token going", tr)
    assert gcs.take_lost() == []


@pytest.mark.timeout(30)
def test_unreachable_endpoint_is_one_line_after_the_open_timeout():
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    t0 = time.monotonic()
    with pytest.raises(TransportError) as err:
        open_session(ZenohOptions(connect=(ep,), open_timeout_s=0.5))
    assert time.monotonic() - t0 < 10.0
    assert "\n" not in str(err.value) and ep in str(err.value)
    with pytest.raises(TransportError):
        ZenohGroupTransport(ZenohOptions(connect=(ep,), open_timeout_s=0.5), "g")
    # both command lines: one line on stderr, non-zero exit, no traceback
    procs = [subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              stdin=subprocess.DEVNULL)
             for cmd in ([sys.executable, "-m", "agents.cli", "--zenoh", ep, "--zenoh-open-timeout", "0.5",
                          "--quiet"],
                         [sys.executable, "-m", "gcs.cli", "console", "--connect", f"zenoh:{ep}",
                          "--zenoh-open-timeout", "0.5"])]
    try:
        for p in procs:
            _out, err = p.communicate(timeout=60)
            assert p.returncode != 0, err
            lines = err.strip().splitlines()
            assert len(lines) == 1 and "error" in lines[0] and "Traceback" not in err, err
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()


@pytest.mark.timeout(60)
def test_ctrl_c_closes_the_sessions_and_exits_zero(tmp_path):
    """SIGINT to swarm-sitl on Zenoh (a session with callbacks keeps a process alive unless closed) and to
    swarm-router: both exit 0, promptly, with no traceback."""
    import signal

    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen([sys.executable, "-m", "link.zenoh_router", "--listen", ep], cwd=ROOT,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sitl = None
    try:
        assert router.stdout.readline().startswith("swarm-router: listening on " + ep)
        sitl = subprocess.Popen([sys.executable, "-m", "agents.cli", "-n", "2", "--zenoh", ep, "--group", "c",
                                 "--status-interval", "0.2"], cwd=ROOT, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        for line in sitl.stdout:  # the vehicle table, then status lines: the swarm runs on its session
            if line.startswith("t="):
                break
        for proc in (sitl, router):
            proc.send_signal(signal.SIGINT)
            _out, err = proc.communicate(timeout=15)
            assert proc.returncode == 0 and "Traceback" not in err, err
    finally:
        for proc in (sitl, router):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait()


@pytest.mark.timeout(60)
def test_a_flood_of_every_key_sysid_and_compid_keeps_the_ground_stations_tables_bounded(pair):
    """What the Zenoh side keys by source is the key, `(quadswarm/<group>, sysid)`, sysid 1..250.  Three times
    over, a flood of 8,000 HEARTBEATs (every sysid on its own key from 32 compids each, other compids each time:
    the key as binding holds, all taken by the link), 25,000 frames of other sysids on those keys (wrong_key) and
    samples on 1,000 keys that are no sysid: no parser (a sample is a datagram), at most MAX_SEQ_WINDOWS sequence
    windows (the rest evicted, counted), one fleet vehicle per sysid, and the third flood grows RSS by less than
    5 MB (1 KB kept for each of its 8,000 new sources would be 8 MB; the first flood, which builds the tables to
    their limits, grew it by 20.7-21.1 MB here, the second by 1.0-1.6 and the third by 0.4-1.3).  (Over UDP the
    100,000-source flood: tests/test_fuzz_gcs.py.)"""
    from gcs.link import MAX_SEQ_WINDOWS
    from gcs.station import Station
    from tests.fuzz_frames import rss_bytes

    vlink, gcs = pair
    st = Station(gcs)
    s = vlink._shared.session
    tr = gcs.channels[0].transport
    v = vlink.transport(1)
    _wait(lambda: 1 in tr.alive, "the token", tr)
    n_compids = 32
    rss = [rss_bytes()]
    for flood in (1, 2, 3):
        for sysid in range(1, 251):
            frames = [_frames(sysid, 1, (compid + n_compids * (flood - 1)) % 256)[0] for compid in range(n_compids)]
            s.put(up_key("g", sysid), b"".join(frames))
            s.put(up_key("g", sysid), b"".join(_frames(1 + sysid % 250, 100)))  # another sysid's: wrong_key
            for k in range(4):
                s.put(f"quadswarm/g/x{sysid}-{k}/up", frames[0])
            if sysid % 25 == 0:
                st.drain()
        _wait(lambda: st.drain() is not None and tr.bad_keys == 1000 * flood
              and gcs.counters.refused["wrong_key"] == 25_000 * flood and gcs.counters.rx_datagrams >= 500 * flood,
              "the flood", tr, 30.0)
        rss.append(rss_bytes())
    t = gcs.table_report()
    assert t["parsers"]["size"] == 0
    assert t["seq_windows"] == {"size": MAX_SEQ_WINDOWS, "limit": MAX_SEQ_WINDOWS,
                                "evicted": 3 * 250 * n_compids - MAX_SEQ_WINDOWS}, t
    assert len(st.fleet.vehicles) == 250 and tr.dropped == 0 and gcs.counters.dropped.total == 0
    v.close()
    grown = [round((b - a) / 1e6, 1) for a, b in zip(rss, rss[1:])]
    print(f"\nRSS growth per flood: {grown} MB")
    assert rss[3] - rss[2] < 5e6, grown
