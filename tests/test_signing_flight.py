"""MAVLink 2 signing in flight: the real firmware and the real ground station on the deterministic harness (both
sides attacked in one paper-s1 mission), a mixed swarm, SETUP_SIGNING from the console, the tlog without keys."""
from __future__ import annotations

import hashlib
import itertools

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs import report
from gcs.console import Console
from gcs.link import TlogWriter
from link.signing import Signing, key_from_text
from link.transport import LastWrite
from scenarios.spec import load
from tests import harness

KEY = key_from_text("swarm key")
WRONG = key_from_text("not the swarm key")


def _first_frame(datagram: bytes) -> bytes:
    return datagram[:12 + datagram[1] + (13 if datagram[2] & 1 else 0)]


def _resign(frame: bytes, ts: int, key: bytes = WRONG) -> bytes:
    body = bytearray(frame[:-12]) + ts.to_bytes(6, "little")
    return bytes(body) + hashlib.sha256(key + bytes(body)).digest()[:6]


class Attacker:
    """Builds hostile frames impersonating `sysid`/`compid`: unsigned, signed with a wrong key, genuine frames
    with a flipped bit, re-stamped (future, past) with their old signature or a wrong key's, and replays."""

    KINDS = ("unsigned", "wrong_key", "bitflip", "future", "past", "replay")

    def __init__(self, sysid: int, compid: int, clock) -> None:
        self.plain = mavlink.MAVLink(LastWrite(), srcSystem=sysid, srcComponent=compid)
        self.keyed = mavlink.MAVLink(LastWrite(), srcSystem=sysid, srcComponent=compid)
        self.wrong = Signing(WRONG, clock=clock)
        self.clock = clock
        self.counts = dict.fromkeys(self.KINDS, 0)
        self.flip = itertools.count()

    def frame(self, kind: str, msg, genuine: list[bytes]) -> bytes:
        self.counts[kind] += 1
        if kind == "unsigned":
            self.plain.send(msg)
            return self.plain.file.buf
        if kind == "wrong_key":
            self.wrong.send(self.keyed, msg)
            return self.keyed.file.buf
        last = genuine[-1]
        if kind == "bitflip":
            b = bytearray(last)
            i = next(self.flip)
            b[len(b) - 1 - i % 13] ^= 1 << i % 8  # in the signature, its timestamp or its link id
            return bytes(b)
        if kind in ("future", "past"):
            ts = int.from_bytes(last[-12:-6], "little")
            ts = min(ts + 10**9, 2**48 - 1) if kind == "future" else max(ts - 10**9, 0)
            if next(self.flip) % 2:  # the genuine signature kept, or a wrong key's
                return last[:-12] + ts.to_bytes(6, "little") + last[-6:]
            return _resign(last, ts)
        return genuine[max(0, len(genuine) - 50 - next(self.flip) % 100)]  # an older genuine frame, verbatim


def _command(mav, target: int, which: int):
    """A forced disarm, LAND, a zero-thrust attitude setpoint, a position setpoint 50 m away."""
    if which == 0:
        return mav.command_long_encode(target, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0)
    if which == 1:
        return mav.set_mode_encode(target, 1, 9)
    if which == 2:
        return mav.set_attitude_target_encode(0, target, 1, 7, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0.0)
    return mav.set_position_target_local_ned_encode(0, target, 1, 1, 0x0DF8, 50.0, 50.0, -20.0, 0, 0, 0, 0, 0, 0,
                                                    0, 0)


def _telemetry(mav, t_ms: int, which: int):
    """A position 80 m away, an armed GUIDED ArduPilot HEARTBEAT, a 57-degree roll."""
    if which == 0:
        return mav.local_position_ned_encode(t_ms, 80.0, -80.0, -30.0, 5.0, 5.0, 0.0)
    if which == 1:
        return mav.heartbeat_encode(2, 3, 0x89, 4, 4)
    return mav.attitude_encode(t_ms, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0)


@pytest.mark.timeout(300)
def test_signed_mission_completes_under_attack_at_both_ends(tmp_path):
    """paper-s1, vehicles and ground station signing: 10,000 hostile commands and setpoints at the vehicles and
    10,000 forged telemetry frames at the ground station, from t = 0.5 s to 25.5 s.  Nothing hostile is accepted
    (each refusal counted by reason), no forged frame creates a stream, the vehicles say so by STATUSTEXT at most
    once per 5 s each, the ground station never sees a forged position or a phantom vehicle, and the mission
    COMPLETEs with the usual thresholds."""
    spec = load("paper-s1")
    h = harness.build(spec, signing_key=KEY, tlog_path=tmp_path / "flight.tlog")
    net = h.network
    sim_clock = lambda: harness.SIGNING_EPOCH_UNIX_S + h.swarm.t_s  # noqa: E731
    from_gcs: list[bytes] = []
    from_vehicles: list[bytes] = []
    deliver = net._deliver

    def tap(data, src, dst):
        if src == harness.GCS_ADDRESS:
            from_gcs.append(_first_frame(data))
        elif dst == harness.GCS_ADDRESS and src[0] == "veh":
            from_vehicles.append(_first_frame(data))
        return deliver(data, src, dst)

    net._deliver = tap
    evil = net.endpoint(("evil", 6666))
    at_vehicles = Attacker(h.station.link.sysid, h.station.link.compid, sim_clock)
    at_gcs = Attacker(1, 1, sim_clock)
    vehicles = [("veh", 18570 + i) for i in range(spec.n_vehicles)]
    kinds = itertools.cycle(Attacker.KINDS)
    gcs_kinds = itertools.cycle(Attacker.KINDS)
    tick = itertools.count()
    worst = {"pos": 0.0}
    offsets: dict[int, np.ndarray] = {}
    fleet = h.station.fleet

    def attack(k: int) -> None:
        t = h.swarm.t_s
        if 0.5 <= t < 25.5 and from_gcs and from_vehicles:
            for _ in range(2):  # 2 per tick at the vehicles: 10,000 in 25 s
                n = next(tick)
                target = 1 + n % spec.n_vehicles
                msg = _command(at_vehicles.plain, target, n // 3 % 4)
                evil.send(at_vehicles.frame(next(kinds), msg, from_gcs), vehicles[target - 1])
            for j in range(2):  # 2 per tick at the ground station: 400 frames/s of forged telemetry
                # as a real vehicle (1, 2, 3) or a phantom (7)
                at_gcs.plain.srcSystem = at_gcs.keyed.srcSystem = (1, 2, 3, 7)[(2 * k + j) % 4]
                msg = _telemetry(at_gcs.plain, int(t * 1000), k % 3)
                evil.send(at_gcs.frame(next(gcs_kinds), msg, from_vehicles), harness.GCS_ADDRESS)
        for v in fleet.live():  # the ground station's idea of each position vs the truth (origin offset aside)
            if v.slot is not None and np.isfinite(fleet.pos_t_s[v.slot]):
                d = fleet.pos_ned_m[v.slot] - h.swarm.fleet.state.pos_ned_m[v.sysid - 1]
                d0 = offsets.setdefault(v.sysid, d.copy())
                worst["pos"] = max(worst["pos"], float(np.abs(d - d0).max()))

    h.run(90.0, before_step=attack)
    assert h.mission.finished and h.mission.succeeded, (h.mission.error, h.mission.events[-3:])
    metrics, _ = report.write_outputs(h.mission, tmp_path, plots=False)
    assert metrics["outcome"] == "COMPLETE"
    assert metrics["formation_rms_m"] < 0.02 and metrics["formation_max_m"] < 0.10
    assert metrics["leader_tracking_rms_m"] < 0.02

    # the vehicles: 10,000 hostile frames, every one refused and counted by reason
    assert sum(at_vehicles.counts.values()) == 10_000
    eps = [v.endpoint for v in h.swarm.vehicles]
    total = {r: sum(ep.signing.counters[r] for ep in eps)
             for r in ("unsigned", "bad_signature", "replayed", "out_of_window", "too_many_streams")}
    c = at_vehicles.counts
    assert total == {"unsigned": c["unsigned"],
                     "bad_signature": c["wrong_key"] + c["bitflip"] + c["future"] + c["past"],
                     "replayed": c["replay"], "out_of_window": 0, "too_many_streams": 0}
    assert sum(ep.counters.signing_rejected for ep in eps) == 10_000
    for ep in eps:
        assert list(ep.signing.streams) == [(255, 190, 0)]  # only the ground station's genuine stream
        assert 1 <= ep.signing_texts <= 25.0 / 5.0 + 1  # rate-limited STATUSTEXT
        assert ep.signing.counters["accepted"] > 1000  # the genuine traffic kept flowing
        assert ("evil", 6666) not in ep.peers  # a refused sender is never sent telemetry

    # the ground station: 10,000 forged frames refused and counted, never a phantom, never a forged position
    link = h.station.link
    assert sum(at_gcs.counts.values()) == 10_000
    g = link.signing.counters
    cg = at_gcs.counts
    assert (g["unsigned"], g["bad_signature"], g["replayed"]) == (
        cg["unsigned"], cg["wrong_key"] + cg["bitflip"] + cg["future"] + cg["past"], cg["replay"])
    assert link.counters.refused["signing"] == 10_000
    assert sorted(v.sysid for v in fleet.by_slot) == [1, 2, 3]
    # forged positions were 80 m and more off; the same mission without the attack gives 0.698 m here (at
    # t = 15.5 s, vehicle 2: the fleet's origin offset for it is not constant), and so does this one
    assert worst["pos"] < 1.0
    assert link.signing_report()["signed_vehicles"] == [1, 2, 3]
    h.close()


def _run_station(h, seconds: float) -> None:
    """Vehicles and the bare station (no mission) stepped in turn."""
    for _ in range(int(seconds * h.swarm.config.control_hz)):
        h.swarm.step()
        h.clock.t = h.swarm.t_s
        h.station.poll()


@pytest.mark.timeout(60)
@pytest.mark.parametrize("allow", [True, False], ids=["allow-unsigned", "signed-only"])
def test_a_mixed_swarm_needs_allow_unsigned_and_shows_it(allow):
    """Vehicles 1 and 2 sign, vehicle 3 does not: a signing ground station finds vehicle 3 only with
    allow_unsigned, and then names it in its status and report; vehicle 3 (signing off) takes the signed frames."""
    h = harness.build(load("paper-s1"), signing_key=KEY, unsigned_vehicles=(3,), allow_unsigned=allow)
    _run_station(h, 3.0)
    link = h.station.link
    live = sorted(v.sysid for v in h.station.fleet.live())
    report_ = link.signing_report()
    assert report_["signed_vehicles"] == [1, 2]
    v3 = h.swarm.vehicles[2].endpoint
    assert not v3.signing.active and v3.counters.signing_rejected == 0
    if allow:
        assert v3.counters.rx_messages > 0  # the ground station's signed frames, taken by a vehicle without a key
        assert live == [1, 2, 3] and report_["unsigned_vehicles"] == [3]
        assert "UNSIGNED 3" in link.signing_status()
        assert link.signing.counters.rejected == 0
    else:
        assert live == [1, 2] and report_["unsigned_vehicles"] == []
        assert v3.counters.rx_messages == 0  # never heard from, so never sent to
        assert link.signing.counters["unsigned"] >= 3 and "refused" in link.signing_status()  # its 1 Hz HEARTBEATs
    h.close()


@pytest.mark.timeout(120)
def test_setup_signing_from_the_console_and_the_tlog_never_holds_a_key(tmp_path):
    """SETUP_SIGNING from the console turns signing on (each vehicle's key set, the ground station signs with it);
    an unsigned or wrongly signed SETUP_SIGNING is then refused; `signing off` (all-zero key) turns it off.  The
    tlog has no SETUP_SIGNING frame and no key bytes."""
    spec = load("paper-s1")
    tlog = tmp_path / "console.tlog"
    h = harness.build(spec, tlog_path=tlog)
    out: list[str] = []
    con = Console(h.station, out=out.append)

    def run_s(seconds: float) -> None:
        _run_station(h, seconds)

    run_s(2.0)
    assert len(h.station.fleet.live()) == 3
    con.handle("signing setup " + KEY.hex())
    run_s(1.0)
    eps = [v.endpoint for v in h.swarm.vehicles]
    assert all(ep.signing.active and ep.signing.key == KEY for ep in eps)
    assert all(ep.signing_changed for ep in eps)
    assert h.station.link.signing.key == KEY
    before = [ep.signing.counters["accepted"] for ep in eps]
    run_s(1.0)
    assert all(ep.signing.counters["accepted"] > b for ep, b in zip(eps, before))  # heartbeats, now signed
    assert all(ep.signing.counters.rejected == 0 for ep in eps)
    assert h.station.link.signing.counters["accepted"] > 0 and h.station.link.signing.counters.rejected == 0
    con.handle("signing")
    assert "signing on" in out[-1]
    con.handle("status")
    assert "signing: signed" in out

    # an attacker's SETUP_SIGNING (unsigned, or signed with its own key) cannot take the vehicles over
    evil = h.network.endpoint(("evil", 1))
    for key in (None, WRONG):
        mav = mavlink.MAVLink(LastWrite(), srcSystem=255, srcComponent=190)
        msg = mav.setup_signing_encode(0, 0, WRONG, 0)
        if key is None:
            mav.send(msg)
        else:
            Signing(key, clock=lambda: harness.SIGNING_EPOCH_UNIX_S + h.swarm.t_s).send(mav, msg)
        for i in range(3):
            evil.send(mav.file.buf, ("veh", 18570 + i))
    run_s(0.1)
    assert all(ep.signing.key == KEY for ep in eps)
    assert sum(ep.signing.counters["unsigned"] for ep in eps) == 3
    assert sum(ep.signing.counters["bad_signature"] for ep in eps) == 3

    con.handle("signing off")
    run_s(1.0)
    assert all(not ep.signing.active for ep in eps) and not h.station.link.signing.active
    h.close()
    data = tlog.read_bytes()
    assert KEY not in data and bytes(WRONG) not in data
    assert h.station.link.tlog.stripped == 2 * 3  # the two SETUP_SIGNING per vehicle, not written
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(tlog))
    types = set()
    while (m := log.recv_match()) is not None:
        types.add(m.get_type())
    log.close()
    assert "SETUP_SIGNING" not in types and "HEARTBEAT" in types


def test_tlog_writer_strips_setup_signing(tmp_path):
    w = TlogWriter(tmp_path / "t.tlog", wall_clock=lambda: 1.0)
    mav = mavlink.MAVLink(LastWrite(), 255, 190)
    for msg in (mav.heartbeat_encode(6, 8, 0, 0, 4), mav.setup_signing_encode(1, 1, KEY, 5)):
        for sign in (False, True):
            (Signing(KEY).send if sign else lambda m, x: m.send(x))(mav, msg)
            w.write(mav.file.buf)
    w.close()
    assert (w.frames, w.stripped) == (2, 2)
    assert KEY not in (tmp_path / "t.tlog").read_bytes()
