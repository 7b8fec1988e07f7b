"""swarm-sitl's batch-encoded telemetry (agents.swarm._telemetry with link.batch_codec.FleetEncoder) against the
pymavlink path, byte for byte: the same fleet flown twice in process (a capturing transport per vehicle, no
socket, simulated time), once with `batch_telemetry` on and once off, must send the same datagrams, in the same
order, to the same addresses, sequence numbers included.

The fleet mixes what can make the two differ: ArduPilot and PX4 personalities (their default streams differ),
stream rates set per vehicle over the wire (SET_MESSAGE_INTERVAL, including intervals that are no multiple of the
control period, and a change mid-run), commands whose COMMAND_ACKs, PARAM_VALUEs and STATUSTEXTs pymavlink packs
between the batch-encoded frames (one sequence per vehicle), REQUEST_MESSAGE of a batched message, a signed
vehicle (pymavlink signs every frame of it), and a flight (armed, taking off) so that the values change."""
from __future__ import annotations

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agents import encode as E
from agents import personality as P
from agents.swarm import SwarmConfig, SwarmSitl, VehicleSpec
from link.signing import Signing

pytestmark = pytest.mark.timeout(120)

GCS = ("gcs", 14550)
KEY = bytes(range(32))
EPOCH_S = 1.75e9


class Capture:
    """A transport that keeps every datagram sent and delivers what the test puts in `inbox`."""

    def __init__(self, addr) -> None:
        self.local_address = addr
        self.sent: list[tuple[bytes, tuple]] = []
        self.inbox: list[tuple[bytes, tuple]] = []

    def send(self, data: bytes, addr) -> bool:
        self.sent.append((bytes(data), addr))
        return True

    def receive(self, max_datagrams: int = 1024):
        out, self.inbox = self.inbox[:max_datagrams], self.inbox[max_datagrams:]
        return out

    def fileno(self):
        return None

    def close(self) -> None:
        pass


def _command(target: int, command: int, *params: float) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    p = list(params) + [0.0] * (7 - len(params))
    return mavlink.MAVLink_command_long_message(target, 1, command, 0, *p).pack(mav)


# (tick, vehicle index, command, params): the ground station's commands, the same in both runs
INTERVAL = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
SCRIPT = [
    (1, 0, INTERVAL, P.MSG_LOCAL_POSITION_NED, 33_333),        # 30 Hz: no multiple of the 5 ms control period
    (1, 0, INTERVAL, P.MSG_SERVO_OUTPUT_RAW, 5_000),           # 200 Hz: every tick
    (1, 2, INTERVAL, P.MSG_GLOBAL_POSITION_INT, 100_000),
    (1, 2, INTERVAL, P.MSG_ATTITUDE_TARGET, 40_000),
    (1, 2, INTERVAL, P.MSG_SYS_STATUS, 200_000),
    (2, 3, INTERVAL, P.MSG_ATTITUDE, 7_000),                   # 142.9 Hz
    (2, 4, INTERVAL, P.MSG_ATTITUDE_QUATERNION, -1),           # stopped
    (3, 1, INTERVAL, P.MSG_HEARTBEAT, 250_000),
    (300, 0, INTERVAL, P.MSG_LOCAL_POSITION_NED, 12_500),      # mid-run changes: 80 Hz
    (300, 2, INTERVAL, P.MSG_GLOBAL_POSITION_INT, 0),          # back to its default
    (301, 4, INTERVAL, P.MSG_ATTITUDE_QUATERNION, 20_000),     # started again, 50 Hz
    (302, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, P.MSG_HEARTBEAT),
    (302, 3, mavlink.MAV_CMD_REQUEST_MESSAGE, P.MSG_SYS_STATUS),
    (302, 3, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, P.MSG_ATTITUDE),
    (303, 5, INTERVAL, P.MSG_SERVO_OUTPUT_RAW, 10_000),        # the signed vehicle refuses it (unsigned)
]
PERSONALITIES = [P.ARDUPILOT, P.PX4, P.ARDUPILOT, P.PX4, P.ARDUPILOT, P.PX4]


def _fly(batch: bool, seconds: float = 2.5, *, calls: list | None = None) -> list[list[tuple[bytes, tuple]]]:
    """Every vehicle's datagrams (data, destination) over `seconds` of simulated time."""
    box: list[SwarmSitl] = []
    transports = [Capture(("sitl", 18570 + i)) for i in range(len(PERSONALITIES))]
    specs = [VehicleSpec(10 + i, p, transports[i], signing=Signing(KEY, clock=lambda: EPOCH_S + box[0].t_s)
                         if i == 5 else None) for i, p in enumerate(PERSONALITIES)]
    pos = np.stack((np.zeros(6), np.arange(6) * 3.0, np.zeros(6)), axis=1)
    swarm = SwarmSitl(specs, config=SwarmConfig(gcs_address=GCS), pos0_ned_m=pos, batch_telemetry=batch)
    box.append(swarm)
    if calls is not None:
        enc = swarm._batch_encoder
        real = enc.encode_rows

        def counted(name, rows, seq, **fields):
            calls.append((name, len(rows)))
            return real(name, rows, seq, **fields)
        enc.encode_rows = counted
    for i in (0, 1, 2, 3):  # fly: the values change every tick
        v = swarm.vehicles[i]
        v.modes.set_mode("GUIDED" if v.personality is P.ARDUPILOT else "OFFBOARD", announce=False)
        v.modes.arm()
        v.modes.takeoff(1.0 + i)
    for tick in range(int(seconds * swarm.config.control_hz)):
        for when, i, command, *params in SCRIPT:
            if when == tick:
                transports[i].inbox.append((_command(10 + i, command, *params), GCS))
        swarm.step()
    swarm.close()
    return [t.sent for t in transports]


def _frames(datagrams) -> list:
    mav = mavlink.MAVLink(None)
    mav.robust_parsing = True
    out = []
    for data, _addr in datagrams:
        out += mav.parse_buffer(data) or []
    return out


def test_batch_telemetry_sends_the_bytes_pymavlink_sends():
    calls: list = []
    batch = _fly(True, calls=calls)
    reference = _fly(False)
    for i, (got, want) in enumerate(zip(batch, reference)):
        assert len(got) == len(want), f"vehicle {i}: {len(got)} datagrams, pymavlink path {len(want)}"
        for k, (g, w) in enumerate(zip(got, want)):
            assert g == w, f"vehicle {i}, datagram {k} differs"
    # the oracle has teeth: the batch path ran for every batched message type, beside pymavlink's frames
    names = {name for name, _ in calls}
    assert names == set(E.BATCHED.values()), names
    assert max(n for _, n in calls) >= 4
    for i, sent in enumerate(batch):
        frames = _frames(sent)
        types = {m.get_type() for m in frames}
        assert "COMMAND_ACK" in types or i == 5, (i, types)
        seqs = np.array([m.get_seq() for m in frames])
        assert np.all(np.diff(seqs) % 256 == 1), f"vehicle {i}: its sequence numbers skip"
        if i == 5:
            assert all(m.get_msgbuf()[2] & 1 for m in frames), "the signed vehicle sent an unsigned frame"
    servo = [m for m in _frames(batch[0]) if m.get_type() == "SERVO_OUTPUT_RAW"]
    assert len(servo) >= 495, len(servo)  # the 200 Hz that SET_MESSAGE_INTERVAL asked for


def test_a_row_the_batch_encoder_refuses_is_packed_by_pymavlink_in_its_place(monkeypatch):
    """A value pymavlink would treat otherwise (stream_columns' `ok` False) is packed by pymavlink, with the
    sequence number of its place among the vehicle's frames."""
    real = E.stream_columns

    def refuse_some(msgid, tel, rows, vehicles):
        fields, ok = real(msgid, tel, rows, vehicles)
        return fields, ok & (np.arange(len(rows)) % 2 == 0)
    monkeypatch.setattr(E, "stream_columns", refuse_some)
    assert _fly(True, 0.5) == _fly(False, 0.5)


def test_stream_columns_refuses_what_pymavlink_would_refuse():
    """An infinity where GLOBAL_POSITION_INT wants an integer, a float beyond float32's range, a servo pulse
    beyond uint16: left to pymavlink (which raises on them, as it did before the batch path)."""
    swarm = SwarmSitl([VehicleSpec(1 + i, P.ARDUPILOT, Capture(("sitl", i))) for i in range(3)],
                      config=SwarmConfig(gcs_address=GCS))
    tel = swarm.fleet_telemetry(0.0)
    tel.vel_ned_m_s[1, 0] = np.inf
    tel.q_wxyz[2, 1] = 1e39
    tel.servo_pwm_us[0, 2] = 70000
    rows = np.arange(3)
    assert E.stream_columns(P.MSG_GLOBAL_POSITION_INT, tel, rows, swarm.vehicles)[1].tolist() == [True, False, True]
    assert E.stream_columns(P.MSG_ATTITUDE_QUATERNION, tel, rows, swarm.vehicles)[1].tolist() == [True, True, False]
    assert E.stream_columns(P.MSG_SERVO_OUTPUT_RAW, tel, rows, swarm.vehicles)[1].tolist() == [False, True, True]
    swarm.close()


def test_global_position_ints_scaled_integers_are_the_same_on_both_paths():
    """GLOBAL_POSITION_INT's scaled integers (1e7 degrees, mm, cm/s, cdeg; NaN -> 0, half to even, clamped) for one
    vehicle (`stream_message`) and for many (`stream_columns`), from one table (`GLOBAL_POSITION_INT_SCALED`):
    equal on every row the batch takes, over values from 1e-4 to 1e12, halves, NaNs and the fields' bounds."""
    swarm = SwarmSitl([VehicleSpec(1, P.ARDUPILOT, Capture(("sitl", 0)))], config=SwarmConfig(gcs_address=GCS))
    tel0 = swarm.fleet_telemetry(4294967.2951)  # time_boot_ms wraps
    swarm.close()
    rng = np.random.default_rng(3)
    n = 400
    mag = rng.choice([1e-4, 1.0, 1e3, 1e5, 1e8, 1e12], size=(n, 1))
    special = np.array([np.nan, 0.5, 1.5, -2.5, 0.00005, 0.000015, 359.995, -0.0, 2**31, -(2**31) - 1.0])

    def values(k):
        a = rng.normal(size=(n, k)) * mag
        pick = rng.random(a.shape) < 0.1
        a[pick] = rng.choice(special, size=int(pick.sum()))
        return a
    cols = {f: getattr(tel0, f)[[0] * n].copy() for f in tel0.__dataclass_fields__ if f != "t_s"}
    cols.update(lat_deg=values(1)[:, 0], lon_deg=values(1)[:, 0], alt_amsl_m=values(1)[:, 0],
                pos_local_ned_m=values(3), vel_ned_m_s=values(3), euler_rad=values(3))
    tel = type(tel0)(t_s=tel0.t_s, **cols)
    fields, ok = E.stream_columns(P.MSG_GLOBAL_POSITION_INT, tel, np.arange(n), [None] * n)
    snap = tel.snapshot()
    assert ok.all()
    for i in range(n):
        m = E.stream_message(P.MSG_GLOBAL_POSITION_INT, snap, i, None)
        assert [getattr(m, f) for f in fields] == [int(a[i]) for a in fields.values()], i
