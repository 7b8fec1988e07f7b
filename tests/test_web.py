"""The web view in a real headless Chromium (tests/web_browser.py).

In-memory: the real firmware and the real GCS (tests/harness.py) fly paper-s1 with the web view attached as in
swarm-gcs run; the test steps them in simulated time and waits for the page to show each step's snapshot, so
every figure read off the page is checked against the snapshot the GCS published at that instant.
Over UDP: `swarm-gcs run --web` flying swarm-sitl, commanded from the page with the token it printed; `swarm-gcs
watch` sending nothing but the stream requests it was told to make.  Each test saves a screenshot in its tmp dir.
"""
from __future__ import annotations

import json
import math
import re
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from gcs.mission import Phase
from gcs.web.sidecar import ViewRecorder, sidecar_path
from gcs.web.server import WINDOW, LatestSlot, WebServer, parse_web_address
from gcs.web.view import WebView
from link.transport import free_udp_port
from scenarios.mission import build_plan
from scenarios.outputs import json_clean
from scenarios.spec import load
from tests import harness
from tests.web_browser import Page, chromium

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def browser():
    with chromium() as ctx:
        yield ctx


class Live:
    """paper-s1 in the harness with a WebView, stepped in lockstep with the page."""

    def __init__(self, tlog_path=None) -> None:
        self.h = harness.build(load("paper-s1"), personalities=["ardupilot", "px4", "ardupilot"], tlog_path=tlog_path)
        self.view = WebView(self.h.station, mission=lambda: self.h.mission).start(out=lambda s: None)
        # as swarm-gcs run: the replay's sidecar beside the tlog
        self.record = ViewRecorder(self.h.station, lambda: self.h.mission) if tlog_path is not None else None

    def step(self, seconds: float) -> None:
        h = self.h
        for _ in range(int(round(seconds * h.swarm.config.control_hz))):
            h.swarm.step()
            h.clock.t = h.swarm.t_s
            h.mission.step(h.station.poll())
            if self.record is not None:
                self.record.tick()
            self.view.tick()

    def until(self, cond, max_s: float) -> None:
        t_end = self.h.swarm.t_s + max_s
        while not cond() and self.h.swarm.t_s < t_end:
            self.step(0.1)
        assert cond(), f"not reached within {max_s} s of simulated time"

    def published(self):
        return self.view.server.slot.get()[1]

    def settle(self, page, max_s: float = 10.0):
        """Step until the view has published a snapshot of the fleet as it is now, and the page holds it.  (The
        view builds a snapshot only once the page has taken the last one, so the snapshot published when a
        slow page last asked may be much older than the fleet: a page must not be checked against it.)"""
        t_now = self.h.station.fleet.t_s
        self.until(lambda: self.published() is not None and self.published().fleet_t_s >= t_now, max_s)
        snap = self.published()
        page.wait_fleet_time(snap.fleet_t_s)
        return snap

    def close(self) -> None:
        self.view.close()
        self.h.close()


@pytest.fixture(scope="module")
def live(browser):
    lv = Live()
    lv.until(lambda: lv.h.mission.phase == Phase.FLY and lv.h.mission.mission_time() > 8.0, 60.0)
    page = Page(browser, lv.view.server.url)
    yield lv, page
    page.close()
    lv.close()


def _no_errors(page: Page) -> None:
    assert page.errors == [], page.errors


@pytest.mark.timeout(60)
def test_page_loads_without_console_errors_and_shows_every_vehicle(live, tmp_path):
    lv, page = live
    lv.step(0.2)
    lv.settle(page)
    rows = page.rows()
    assert [r["sysid"] for r in rows] == [1, 2, 3]
    cells = {r["sysid"]: r["cells"] for r in rows}
    assert cells[1][1] == "leader" and cells[2][1] == "follower" and cells[3][1] == "follower"
    assert cells[2][2] == "PX4" and cells[1][2] == "ArduPilot"
    assert cells[1][3] == "GUIDED_NOGPS" and cells[2][3] == "OFFBOARD" and all(c[4] == "yes" for c in cells.values())
    assert all(c[9] == "ok" for c in cells.values())
    assert page.js("document.getElementById('phase').textContent") in ("spread", "form-up", "path")
    assert page.js("document.getElementById('conn').textContent") == "connected"
    assert "NED, metres" in page.js("document.body.innerText")
    snap = page.js("window.quadswarm.last")
    assert snap["slots"] is not None and len(snap["slots"]) == 2 and len(page.js("window.quadswarm.refPath")) > 10
    page.screenshot(tmp_path / "live.png")
    _no_errors(page)


@pytest.mark.timeout(60)
def test_positions_change_as_the_swarm_moves(live, tmp_path):
    lv, page = live
    lv.until(lambda: lv.h.mission.phase_label() == "path", 30.0)
    lv.step(0.1)
    lv.settle(page)
    before = page.js("window.quadswarm.last.v")
    lv.step(3.0)
    snap = lv.settle(page)
    after = page.js("window.quadswarm.last.v")
    # the page shows exactly what the GCS published (mm), and the swarm moved along its path
    assert after["n"] == (np.round(snap.pos_ned_m[:, 0] * 1000) / 1000).tolist()  # int32 mm on the wire
    assert after["e"] == (np.round(snap.pos_ned_m[:, 1] * 1000) / 1000).tolist()
    moved = [math.hypot(after["n"][i] - before["n"][i], after["e"][i] - before["e"][i]) for i in range(3)]
    assert min(moved) > 0.3, moved
    fleet = lv.h.station.fleet
    assert np.allclose(snap.pos_ned_m, fleet.pos_ned_m[:3], atol=0.2)  # at most one build period old
    # (how many snapshots per second the page gets is a rate of the wall clock: bench/bench_web.py measures it;
    # the harness steps faster than real time, so the latest-value slot rightly drops some here)
    page.screenshot(tmp_path / "moving.png")
    _no_errors(page)


@pytest.mark.timeout(60)
def test_token_gate_refuses_commands_without_the_token(live, tmp_path):
    lv, page = live
    n0 = len(page.js("window.quadswarm.replies"))
    page.js("window.quadswarm.send({type: 'command', command: 'land'})")
    page.js("window.quadswarm.send({type: 'command', command: 'rtl', token: 'guess'})")
    page.page.click("button[data-cmd=hold]")  # the page's own button, token field empty
    page.wait("n => window.quadswarm.replies.length >= n + 3", n0)
    replies = page.js("window.quadswarm.replies")[n0:]
    assert [r["ok"] for r in replies] == [False, False, False]
    assert all(r["text"].startswith("refused") for r in replies)
    lv.step(0.5)
    m = lv.h.mission
    assert not m.landing_requested and m.phase == Phase.FLY and not m.aborted
    assert lv.view.server.counters["refused"] >= 3 and not lv.view.server.commands
    lv.settle(page)
    assert "refused" in page.js("document.getElementById('events').innerText")
    page.screenshot(tmp_path / "refused.png")
    _no_errors(page)


@pytest.mark.timeout(60)
def test_killed_vehicle_is_marked_lost_within_2_s(live, tmp_path):
    lv, page = live
    victim = lv.h.swarm.vehicles[2]  # sysid 3, a follower
    assert victim.sysid == 3
    victim.endpoint.transport.send = lambda data, addr: False  # killed: silent ...
    victim.endpoint.transport.close()  # ... and deaf
    t_kill = lv.h.station.fleet.t_s
    while "3" not in page.js("Object.keys(window.quadswarm.lostAt)"):
        assert lv.h.station.fleet.t_s - t_kill < 4.0, "the page never marked vehicle 3 lost"
        lv.step(0.1)
        lv.settle(page)
    t_marked = page.js("window.quadswarm.lostAt[3]")
    assert t_marked - t_kill <= 2.0, (t_kill, t_marked)
    row = {r["sysid"]: r for r in page.rows()}[3]
    assert row["lost"] and row["cells"][9] == "LOST"
    assert "vehicle 3 LOST" in page.js("document.getElementById('events').innerText")
    assert not {r["sysid"]: r for r in page.rows()}[2]["lost"]
    page.screenshot(tmp_path / "lost.png")
    _no_errors(page)


@pytest.mark.timeout(60)
def test_hold_with_the_token_hands_the_vehicles_to_their_hold_mode(live, tmp_path):
    lv, page = live  # runs after the kill: vehicles 1 and 2 fly on
    page.page.fill("#token", lv.view.token)
    page.page.click("button[data-cmd=hold]")
    page.wait("() => window.quadswarm.replies.some(r => r.ok && r.command === 'hold')")
    lv.until(lambda: lv.h.mission.finished, 2.0)
    m = lv.h.mission
    assert m.aborted and "hold" in (m.error or "")
    fleet = lv.h.station.fleet
    lv.until(lambda: not lv.view.busy(), 10.0)  # each switch confirmed in its HEARTBEAT
    lv.step(0.2)  # and a snapshot built since
    lv.settle(page)
    modes = {r["sysid"]: r["cells"][3] for r in page.rows()}
    assert modes[1] == "LOITER" and modes[2] == "HOLD", modes
    assert fleet.vehicles[1].armed and fleet.vehicles[2].armed  # held in the air, not landed
    events = page.js("document.getElementById('events').innerText")
    assert "vehicle 1: hold (LOITER) ok" in events and "vehicle 2: hold (HOLD) ok" in events
    page.screenshot(tmp_path / "hold.png")
    _no_errors(page)


@pytest.mark.timeout(60)
def test_rtl_with_the_token_sends_the_vehicles_home(live, tmp_path):
    lv, page = live  # runs after hold: vehicles 1 and 2 hold in the air, the mission handed over
    fleet = lv.h.station.fleet
    pos0 = fleet.pos_ned_m[:2].copy()
    held = [fleet.vehicles[s].custom_mode for s in (1, 2)]
    n0 = len(page.js("window.quadswarm.replies"))
    page.js("window.quadswarm.send({type: 'command', command: 'rtl'})")  # no token: refused, nothing moves
    page.wait("n => window.quadswarm.replies.length > n", n0)
    assert page.js("window.quadswarm.replies")[n0]["text"].startswith("refused")
    lv.step(0.5)
    assert not lv.view.busy() and [fleet.vehicles[s].custom_mode for s in (1, 2)] == held
    lv.settle(page)
    assert {r["sysid"]: r["cells"][3] for r in page.rows()}[1] == "LOITER"
    page.page.fill("#token", lv.view.token)
    page.page.click("button[data-cmd=rtl]")
    page.wait("() => window.quadswarm.replies.some(r => r.ok && r.command === 'rtl')")
    lv.until(lambda: not lv.view.busy(), 10.0)  # each switch confirmed in its HEARTBEAT
    lv.step(4.0)  # and the vehicles' own RTL flies them: up to the return altitude, then home
    lv.settle(page)
    modes = {r["sysid"]: r["cells"][3] for r in page.rows()}
    assert modes[1] == "RTL" and modes[2] == "RTL", modes
    events = page.js("document.getElementById('events').innerText")
    assert "vehicle 1: rtl (RTL) ok" in events and "vehicle 2: rtl (RTL) ok" in events
    pos = fleet.pos_ned_m[:2]
    assert np.all(pos[:, 2] < pos0[:, 2] - 1.0), (pos0, pos)  # climbing to the return altitude
    page.screenshot(tmp_path / "rtl.png")
    _no_errors(page)


@pytest.mark.timeout(90)
def test_replay_reaches_the_end_of_a_recorded_tlog(browser, tmp_path):
    from gcs.web.replay import Player, load as load_replay, make_server

    tlog = tmp_path / "flight.tlog"
    lv = Live(tlog_path=tlog)
    try:
        lv.until(lambda: lv.h.mission.phase == Phase.FLY and lv.h.mission.mission_time() > 4.0, 60.0)
        seen = lv.view.builder.build()  # what the live page showed at this instant
        lv.until(lambda: lv.h.mission.mission_time() > 6.0, 10.0)
        final = lv.h.station.fleet.pos_ned_m[:3].copy()
        final_fleet_t = lv.h.station.fleet.t_s
        assert lv.record.save_beside(tlog) == sidecar_path(tlog)
    finally:
        lv.close()
    rec = load_replay(tlog)
    assert rec.end_s > 8.0 and rec.bad == 0 and rec.gcs_frames > 100 and rec.mission
    assert rec.frames[-1].sysid == [1, 2, 3]
    assert np.allclose(rec.frames[-1].pos_ned_m, final, atol=0.05)
    assert rec.frames[-1].fleet_t_s == pytest.approx(final_fleet_t, abs=0.05)  # the live fleet's time, again
    # the mission as the live page showed it (the sidecar, recorded every 0.1 s of fleet time)
    k = max(i for i, f in enumerate(rec.frames) if f.fleet_t_s <= seen.fleet_t_s)
    again = rec.frames[k]
    assert seen.fleet_t_s - again.fleet_t_s < 0.2
    assert again.phase == seen.phase and again.leader == seen.leader == 1 and again.role == seen.role
    assert again.t_s == pytest.approx(seen.t_s, abs=0.2)
    assert again.slots_ned_m.shape == (2, 3) and np.allclose(again.slots_ned_m, seen.slots_ned_m, atol=0.25)
    assert np.allclose(again.err_m, seen.err_m, atol=0.05, equal_nan=True)
    assert again.hist_len > 10 and any(e[2] == "phase" for e in again.events)
    server = make_server("127.0.0.1", 0).start()
    stop = threading.Event()
    player = Player(rec, server, speed=1.0)

    def loop():
        while not stop.is_set():
            player.tick()
            stop.wait(0.02)

    th = threading.Thread(target=loop, daemon=True)
    th.start()
    page = Page(browser, server.url)
    try:
        page.wait("() => window.quadswarm.last && window.quadswarm.last.extra.end_s > 0")
        assert page.js("document.getElementById('replay').hidden") is False
        assert page.js("document.getElementById('commands').hidden") is True  # a replay commands nothing
        page.page.select_option("#speed", "64")
        page.page.click("#play")
        page.wait("() => window.quadswarm.last.extra.t_s >= window.quadswarm.last.extra.end_s"
                  " && !window.quadswarm.last.extra.playing", timeout_s=30.0)
        page.wait("() => window.quadswarm.frames > 0 && !window.quadswarm.drawPending")  # the last one drawn
        last = page.js("window.quadswarm.last")
        assert last["phase"] == rec.frames[-1].phase and last["phase"] in ("spread", "form-up", "path")
        assert page.js("document.getElementById('phase').textContent") == last["phase"]
        assert len(last["slots"]) == 2 and page.js("window.quadswarm.histLen") > 10  # slots, the error plot
        assert "phase" in page.js("document.getElementById('events').innerText")
        v = page.js("window.quadswarm.last.v")
        assert v["sysid"] == [1, 2, 3]
        assert np.allclose(np.column_stack((v["n"], v["e"], v["d"])), final, atol=0.05)
        assert float(page.js("document.getElementById('rt').textContent")) == pytest.approx(rec.end_s, abs=0.06)
        page.screenshot(tmp_path / "replay_end.png")
        # the slider seeks back
        page.js("window.quadswarm.send({type: 'control', action: 'seek', t_s: 1.0})")
        page.wait("() => Math.abs(window.quadswarm.last.extra.t_s - 1.0) < 1e-6")
        _no_errors(page)
    finally:
        page.close()
        stop.set()
        th.join(5)
        server.close()


# ---- the server alone --------------------------------------------------------------------------------------
def test_latest_slot_and_json_safety():
    s = LatestSlot()
    assert s.get() == (0, None)
    s.put("a")
    s.put("b")
    assert s.get() == (2, "b")
    assert json_clean({"x": [1.0, math.nan, math.inf], "y": (2, -math.inf)}) == {"x": [1.0, None, None],
                                                                                  "y": [2, None]}
    assert parse_web_address("8080") == ("127.0.0.1", 8080)
    assert parse_web_address("0.0.0.0:0") == ("0.0.0.0", 0)


@pytest.mark.timeout(30)
def test_server_serves_only_its_own_files_and_drops_for_slow_clients():
    srv = WebServer("127.0.0.1", 0, encode=lambda snap, client: json.dumps({"type": "snapshot", "n": snap}), rate_hz=50,
                    ack_timeout_s=120.0).start()  # (no acknowledgement is given up on within the test)
    try:
        assert srv.host == "127.0.0.1"
        page = urllib.request.urlopen(srv.url, timeout=5).read().decode()
        assert "<canvas" in page and "http" not in page.replace("http-equiv", "")  # nothing fetched from elsewhere
        for f in ("app.js", "style.css"):
            body = urllib.request.urlopen(srv.url + f, timeout=5).read().decode()
            assert "http://" not in body and "https://" not in body and "@import" not in body
        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(srv.url + "etc/passwd", timeout=5)
        assert e.value.code == 404
        e.value.close()
        # a client that reads nothing while 2000 snapshots are put: it is fed the latest, the rest are dropped
        from websockets.sync.client import connect

        with connect(srv.url.replace("http", "ws") + "ws", open_timeout=5) as ws:
            assert json.loads(ws.recv(timeout=5))["type"] == "hello"
            srv.slot.put(0)
            assert json.loads(ws.recv(timeout=5))["n"] == 0
            for i in range(1, 2000):
                srv.slot.put(i)
            seen = []
            while not seen or seen[-1] != 1999:
                seen.append(json.loads(ws.recv(timeout=5))["n"])
                ws.send(json.dumps({"type": "ack"}))
            assert len(seen) < 50 and srv.counters["dropped"] > 1900
            # flow control: with WINDOW snapshots unacknowledged, no more is sent, and none is wanted
            ws.send(json.dumps({"type": "ack"}))  # the first one's
            for i in range(WINDOW):
                srv.slot.put(2000 + i)
                assert json.loads(ws.recv(timeout=5))["n"] == 2000 + i
            srv.publish(3000)
            t_end = time.monotonic() + 10.0  # the feeding task sees it and waits for the window: wants none more
            while srv.wants_snapshot() and time.monotonic() < t_end:
                threading.Event().wait(0.01)
            assert not srv.wants_snapshot()
            with pytest.raises(TimeoutError):
                ws.recv(timeout=0.2)  # and sends nothing
            ws.send(json.dumps({"type": "ack"}))
            assert json.loads(ws.recv(timeout=5))["n"] == 3000
            ws.send("not json")
            assert json.loads(ws.recv(timeout=5))["ok"] is False
            ws.send(json.dumps({"type": "command", "command": "land", "token": "x"}))
            reply = json.loads(ws.recv(timeout=5))
            assert reply["ok"] is False and "read-only" in reply["text"]
    finally:
        srv.close()
    assert not srv._thread.is_alive()


# ---- over UDP, as a user runs it --------------------------------------------------------------------------
def _read_line(proc, pattern: str, timeout_s: float, stream="stderr") -> re.Match:
    out = getattr(proc, stream)
    lines = []
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        line = out.readline()
        if not line:
            break
        lines.append(line)
        m = re.search(pattern, line)
        if m:
            return m
    raise AssertionError(f"no line matching {pattern!r} in {lines!r}")


def _stop(page, *procs) -> None:
    if page is not None:
        page.close()
    for p in procs:
        if p.poll() is None:
            p.kill()
        p.wait(10)


def _drain(stream, sink: list) -> threading.Thread:
    th = threading.Thread(target=lambda: sink.extend(iter(stream.readline, "")), daemon=True)
    th.start()
    return th


@pytest.mark.network
@pytest.mark.timeout(120)
def test_run_web_over_udp_land_from_the_page_with_the_token(browser, tmp_path):
    spec = load("paper-s1")
    pads = tmp_path / "pads.json"
    pads.write_text(json.dumps(build_plan(spec).spawn_ned_m.tolist()))
    gcs_port = free_udp_port()
    base = free_udp_port()
    sitl = subprocess.Popen([str(BIN / "swarm-sitl"), "-n", "3", "--gcs", f"127.0.0.1:{gcs_port}", "--base-port",
                             str(base), "--bind", "127.0.0.1", "--layout", str(pads), "--speedup", "5", "--quiet",
                             "--duration", "120"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    gcs = subprocess.Popen([str(BIN / "swarm-gcs"), "run", "paper-s1", "--out", str(tmp_path / "out"), "--connect",
                            f"udpin:127.0.0.1:{gcs_port}", "--web", "127.0.0.1:0", "--no-plots", "--quiet"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    page = None
    try:
        m = _read_line(gcs, r"web view (http://127\.0\.0\.1:\d+/) \(read-only\); with commands: (\S+#token=(\S+))",
                       60.0)
        url, url_token, token = m.group(1), m.group(2), m.group(3)
        err: list = []
        _drain(gcs.stderr, err)
        page = Page(browser, url)
        page.wait("() => window.quadswarm.last && window.quadswarm.last.phase === 'take-off'"
                  " && window.quadswarm.last.v.d[0] < -0.3", timeout_s=60.0)
        assert [r["sysid"] for r in page.rows()] == [1, 2, 3]
        assert page.js("document.getElementById('commands').hidden") is False
        page.page.fill("#token", token)
        page.page.click("button[data-cmd=land]")
        page.wait("() => window.quadswarm.replies.length > 0")
        reply = page.js("window.quadswarm.replies[0]")
        assert reply["ok"] is True and reply["command"] == "land", reply
        page.wait("() => window.quadswarm.last.phase === 'land (requested)'", timeout_s=10.0)
        page.screenshot(tmp_path / "landing.png")
        _no_errors(page)
        assert gcs.wait(timeout=60) == 1  # landed and disarmed on request: an interrupted mission
        metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
        assert any("landing requested" in str(e) for e in metrics["events"]), metrics["events"]
        assert metrics["outcome"] != "COMPLETE" and not metrics["lost"]
        from gcs.web.replay import load as load_replay

        rec = load_replay(tmp_path / "out" / "flight.tlog")  # with the sidecar swarm-gcs run wrote beside it
        assert rec.mission and {f.phase for f in rec.frames} >= {"take-off", "land (requested)"}
        assert url_token.startswith(url)
    finally:
        _stop(page, *(gcs, sitl))


@pytest.mark.network
@pytest.mark.timeout(60)
def test_watch_is_listen_only(browser, tmp_path):
    port = free_udp_port()
    base = free_udp_port()
    sitl = subprocess.Popen([str(BIN / "swarm-sitl"), "-n", "2", "--personality", "px4", "--gcs",
                             f"127.0.0.1:{port}", "--base-port", str(base), "--bind", "127.0.0.1", "--quiet",
                             "--duration", "60"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    watch = subprocess.Popen([str(BIN / "swarm-gcs"), "watch", "--connect", f"udpin:127.0.0.1:{port}", "--web",
                              "127.0.0.1:0", "--request-streams", "10", "--duration", "30"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    page = None
    try:
        url = _read_line(watch, r"web view (http://127\.0\.0\.1:\d+/) \(read-only\)$", 60.0).group(1)
        page = Page(browser, url)
        page.wait("() => window.quadswarm.last && window.quadswarm.last.v.sysid.length === 2"
                  " && window.quadswarm.last.v.n.every(x => x !== null)", timeout_s=20.0)
        assert page.js("document.getElementById('commands').hidden") is True
        assert page.js("window.quadswarm.last.kind") == "watch"
        rows = page.rows()
        assert [r["cells"][2] for r in rows] == ["PX4", "PX4"] and all(r["cells"][4] == "no" for r in rows)
        # placed in the common frame by their homes: swarm-sitl's line layout, 2 m apart
        page.wait("() => Math.hypot(window.quadswarm.last.v.n[0] - window.quadswarm.last.v.n[1],"
                  " window.quadswarm.last.v.e[0] - window.quadswarm.last.v.e[1]) > 1.5", timeout_s=10.0)
        page.js("window.quadswarm.send({type: 'command', command: 'land', token: 'x'})")
        page.wait("() => window.quadswarm.replies.length > 0")
        assert "read-only" in page.js("window.quadswarm.replies[0].text")
        page.screenshot(tmp_path / "watch.png")
        _no_errors(page)
        watch.send_signal(2)  # Ctrl-C: leaves
        out, _ = watch.communicate(timeout=20)
        m = re.search(r"(\d+) vehicles heard, (\d+) frames received, (\d+) sent", out)
        assert m and int(m.group(1)) == 2 and int(m.group(2)) > 50
        assert int(m.group(3)) == 2 * 4  # the stream (and home) requests it was told to make, nothing else
    finally:
        _stop(page, *(watch, sitl))


@pytest.mark.network
@pytest.mark.timeout(60)
def test_console_serves_the_page_with_its_token():
    port = free_udp_port()
    con = subprocess.Popen([str(BIN / "swarm-gcs"), "console", "--connect", f"udpin:127.0.0.1:{port}", "--web",
                            "127.0.0.1:0"], stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           text=True)
    try:
        m = _read_line(con, r"web view (http://127\.0\.0\.1:\d+/) \(read-only\); with commands: \S+#token=\S+", 60.0)
        page = urllib.request.urlopen(m.group(1), timeout=10).read().decode()
        assert "QuadSwarm" in page and "/app.js" in page
        out, err = con.communicate("quit\n", timeout=30)
        assert con.returncode == 0 and "Traceback" not in err
    finally:
        _stop(None, con)


def test_tlog_reader_skips_and_counts_what_is_not_a_frame(tmp_path):
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from gcs.web.replay import ReplayError, load as load_replay, read_tlog

    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    frames = [enc.heartbeat_encode(2, 3, 0, 0, 4).pack(enc) for _ in range(3)]
    stamp = (1_800_000_000_000_000).to_bytes(8, "big")
    good = b"".join(stamp + f for f in frames)
    path = tmp_path / "x.tlog"
    path.write_bytes(good[:len(good) // 3 + 13] + b"\x00garbage" + good + good[:20])  # torn, junk, whole, truncated
    records, bad = read_tlog(path)
    assert [bytes(m.get_msgbuf()) for _, m in records] == frames[:1] + frames and bad > 0  # only the torn one lost
    assert all(t == pytest.approx(1_800_000_000.0) for t, _ in records)
    rec = load_replay(path)
    assert rec.frames[-1].sysid == [1] and rec.frames[-1].autopilot == ["ArduPilot"]
    (tmp_path / "empty.tlog").write_bytes(b"not a tlog at all")
    with pytest.raises(ReplayError, match="no MAVLink frame"):
        load_replay(tmp_path / "empty.tlog")
    from gcs.cli import main

    assert main(["replay", str(tmp_path / "empty.tlog"), "--web", "0"]) == 2
    assert main(["replay", str(tmp_path / "missing.tlog"), "--web", "0"]) == 2
    assert main(["watch", "--web", "nope"]) == 2


def test_view_builds_one_snapshot_per_period_whatever_the_turn_rate():
    """The view's own wall-clock schedule (gcs.web.view.Pacer) on a fake clock, through WebView.tick with the
    server not started: at most one snapshot per period, built on the first turn of it a page wants one in
    (even when the page did not at the period's first turn), and none skipped while the loop turns at least
    once a period, whether it turns 140 times a period or less often than once."""
    from types import SimpleNamespace

    from gcs.fleet import Fleet

    wall = [0.0]
    st = SimpleNamespace(fleet=Fleet(), on_message=[], wall=lambda: wall[0])
    view = WebView(st, rate_hz=20.0)
    srv = view.server
    built: list[float] = []
    srv.publish = lambda snap: (built.append(wall[0]), srv.slot.put(snap))

    def turns(times, hungry=lambda t: True):
        for t in times:
            wall[0] = t
            srv._hungry = {1} if hungry(t) else set()
            view.tick()

    turns(np.arange(0.0, 1.0, 0.00037))  # 135 turns a period: one snapshot in each of the 20 periods
    assert len(built) == 20 and np.allclose(np.diff(built), 0.05, atol=0.001)
    built.clear()
    turns(np.arange(1.0, 3.0, 0.13))  # a turn less often than a period: one snapshot per turn
    assert len(built) == 16
    built.clear()
    rng = np.random.default_rng(1)
    ts = 3.0 + np.cumsum(rng.exponential(0.02, 500))
    turns(ts)  # irregular turns: one snapshot in every period that had a turn
    k = np.floor(np.array(built) / 0.05 + 1e-9)
    assert len(set(k)) == len(k) == len(set(np.floor(ts / 0.05 + 1e-9)))
    built.clear()
    t0 = np.ceil(ts[-1] / 0.05) * 0.05
    # the page takes the last one only late in each period: built then, not a period later
    def phase(t):
        return (t - t0) / 0.05 % 1.0

    turns(t0 + np.arange(0.0, 1.0, 0.005), hungry=lambda t: phase(t) > 0.62)  # turns at phase 0.1, 0.2, ...
    assert len(built) == 20 and all(0.65 < phase(t) < 0.75 for t in built)
    built.clear()
    turns(t0 + 1.0 + np.arange(0.0, 1.0, 0.005), hungry=lambda t: False)  # no page wants one: none
    assert built == [] and view.errors == 0
