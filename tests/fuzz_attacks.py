"""The attacks of tests/test_fuzz_gcs.py and tests/test_fuzz_vehicle.py (and bench/bench_fuzz.py): hostile
datagrams from `tests.fuzz_frames`, built on each side's vocabulary, delivered on an in-memory network.

`GcsAttack`: at the ground station, from an attacker's own address (any sysid: the genuine ones, phantoms, the
GCS's own, 0) and, with content the fleet must refuse or mutated past decoding, forged from the vehicles' own
addresses.  `VehicleAttack`: at the vehicles, mutations of harmless frames and valid frames every firmware must
refuse, each with the reason the vehicle must count (`expected`).
"""
from __future__ import annotations

import math
import random

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agents.decode import MAX_BODY_RATE_RAD_S
from gcs.fleet import NON_VEHICLE_TYPES
from link.transport import MemoryNetwork
from tests.fuzz_frames import KINDS, FrameSource, HostileStream, _floaty, decodes_as

NAN, INF = math.nan, math.inf
GCS = ("gcs", 14550)
"""tests.harness.GCS_ADDRESS"""


class Pace:
    """`n` hostile datagrams spread evenly over a mission's path (10 % ahead, so that all are sent before its end):
    `due(mission, control_hz)` once per step of the path -> how many to send now."""

    def __init__(self, n: int) -> None:
        self.n, self.sent = n, 0
        self._per_step: float | None = None
        self._owed = 0.0

    def due(self, mission, control_hz: float) -> int:
        if self._per_step is None:  # the path's length is known once it starts
            self._per_step = 1.1 * self.n / (mission.t_end_s * control_hz)
        self._owed += self._per_step
        k = min(int(self._owed), self.n - self.sent)
        self._owed -= k
        self.sent += k
        return k


# ---- at the ground station ---------------------------------------------------------------------------------
GCS_ATTACKER = ("attacker", 6666)


def _q(rng: random.Random) -> list[float]:
    """A quaternion: NaN/inf, zero, huge, slightly or far from unit, or (rarely) unit."""
    k = rng.randrange(5)
    if k == 0:
        return [_floaty(rng, 1.0) for _ in range(4)]
    if k == 1:
        return [0.0, 0.0, 0.0, 0.0]
    if k == 2:
        return [rng.choice((1e20, -3e38, 7.0)), 0.0, 0.0, 0.0]
    if k == 3:
        return [1.0 + rng.choice((2e-3, -5e-3, 0.5)), 0.0, 0.0, 0.0]
    return [1.0, 0.0, 0.0, 0.0]


def _ms(rng: random.Random) -> int:
    return rng.choice((0, 1, 2**32 - 1, rng.randrange(2**32)))


VEHICLE_MESSAGES = [  # what vehicles send a GCS, with random and hostile fields
    lambda r, e: e.heartbeat_encode(r.randrange(40), r.randrange(20), r.randrange(256), r.randrange(2**32),
                                    r.randrange(10)),
    lambda r, e: e.local_position_ned_encode(_ms(r), *[_floaty(r, r.uniform(-5, 5)) for _ in range(6)]),
    lambda r, e: e.attitude_quaternion_encode(_ms(r), *_q(r), *[_floaty(r, 0.0) for _ in range(3)]),
    lambda r, e: e.attitude_encode(_ms(r), *[_floaty(r, 0.1) for _ in range(6)]),
    lambda r, e: e.attitude_target_encode(_ms(r), r.randrange(256), _q(r), *[_floaty(r, 0.0) for _ in range(3)],
                                          _floaty(r, 0.5)),
    lambda r, e: e.home_position_encode(r.randrange(-2**31, 2**31), r.randrange(-2**31, 2**31),
                                        r.randrange(-2**31, 2**31), *[_floaty(r, 0.0) for _ in range(3)], _q(r),
                                        *[_floaty(r, 0.0) for _ in range(3)]),
    lambda r, e: e.command_ack_encode(r.randrange(65536), r.randrange(256)),
    lambda r, e: e.param_value_encode(r.randbytes(16), _floaty(r, 1.0), r.randrange(256), r.randrange(65536),
                                      r.randrange(65536)),
    lambda r, e: e.sys_status_encode(*[r.randrange(2**32)] * 3, r.randrange(65536), r.randrange(65536),
                                     r.randrange(-32768, 32768), r.randrange(-128, 128), *[r.randrange(65536)] * 6),
    lambda r, e: e.statustext_encode(r.randrange(256), r.randbytes(50)),
    lambda r, e: e.servo_output_raw_encode(r.randrange(2**32), r.randrange(256), *[r.randrange(65536)] * 8),
    lambda r, e: e.global_position_int_encode(_ms(r), *[r.randrange(-2**31, 2**31)] * 4,
                                              *[r.randrange(-32768, 32768)] * 3, r.randrange(65536)),
    lambda r, e: e.extended_sys_state_encode(r.randrange(256), r.randrange(256)),
    lambda r, e: e.system_time_encode(r.randrange(2**64), _ms(r)),
]

# valid frames whose content the fleet must refuse: a NaN, an inf, a quaternion off unit length, or a
# position, speed or rate no quadrotor has
REFUSED_CONTENT = [
    lambda r, e: e.local_position_ned_encode(_ms(r), *_one_bad(r, 6)),
    lambda r, e: e.attitude_quaternion_encode(_ms(r), *_bad_q(r), 0.0, 0.0, 0.0),
    lambda r, e: e.attitude_quaternion_encode(_ms(r), 1.0, 0.0, 0.0, 0.0, *_one_bad(r, 3)),
    lambda r, e: e.attitude_encode(_ms(r), *_one_bad(r, 6)),
    lambda r, e: e.attitude_target_encode(_ms(r), 7, _bad_q(r), 0.0, 0.0, 0.0, 0.5),
    lambda r, e: e.home_position_encode(0, 0, 0, *_one_bad(r, 3), [1, 0, 0, 0], 0, 0, 0),
    lambda r, e: e.param_value_encode(b"ANGLE_MAX", r.choice((float("nan"), float("inf"))), 9, 1, 0),
    lambda r, e: e.local_position_ned_encode(_ms(r), r.choice((3e38, -2e6)), 0.0, -1.0, 0.0, 0.0, 0.0),
    lambda r, e: e.attitude_quaternion_encode(_ms(r), 1.0, 0.0, 0.0, 0.0, 0.0, r.choice((1e30, -5e3)), 0.0),
]


def _one_bad(rng: random.Random, n: int) -> list[float]:
    vals = [rng.uniform(-5, 5) for _ in range(n)]
    vals[rng.randrange(n)] = rng.choice((float("nan"), float("inf"), -float("inf")))
    return vals


def _bad_q(rng: random.Random) -> list[float]:
    q = _q(rng)
    while all(np.isfinite(q)) and abs(np.linalg.norm(q) - 1.0) <= 1e-3:
        q = _q(rng)
    return q


def _is_vehicle_heartbeat_of(sysids) -> callable:
    def reject(data: bytes) -> bool:
        return any(m.get_msgId() == mavlink.MAVLINK_MSG_ID_HEARTBEAT and m.get_srcSystem() in sysids
                   and m.type not in NON_VEHICLE_TYPES and m.autopilot != mavlink.MAV_AUTOPILOT_INVALID
                   and m.get_srcComponent() == 1 for m in decodes_as(data))
    return reject


class GcsAttack:
    """Hostile datagrams at the GCS: from an attacker's own address (any sysid: the genuine ones, phantoms,
    the GCS's own, 0) and, with content the fleet must refuse or mutated past decoding, forged from the
    vehicles' own addresses (as anyone on a UDP link can)."""

    def __init__(self, net: MemoryNetwork, genuine: dict[int, tuple], seed: int) -> None:
        self.net = net
        self.genuine = genuine
        self.vocab = FrameSource(VEHICLE_MESSAGES)
        self.refused = FrameSource(REFUSED_CONTENT)
        self.rng = random.Random(seed + 1)
        sysids = list(genuine) + [0, 255] + list(range(100, 110))
        self.stream = HostileStream(
            seed, valid=lambda r: self.vocab.frame(r, r.choice(sysids), r.choice((1, 1, 0, 190, r.randrange(256))),
                                                   v1=r.random() < 0.3),
            hostile=lambda r: self.vocab.frame(r, r.choice(sysids), r.choice((1, 1, 190, r.randrange(256)))),
            reject=_is_vehicle_heartbeat_of(set(genuine)))
        self.attacker = net.endpoint(GCS_ATTACKER)
        self.by_kind = dict.fromkeys(KINDS + ("forged_refused", "forged_mutated"), 0)
        self.sent = 0
        self.forged: set[bytes] = set()  # frames forged from a vehicle's address (none may be accepted)

    def send(self, n: int) -> None:
        rng = self.rng
        for _ in range(n):
            if rng.random() < 0.1:  # forged from a genuine vehicle's address
                sysid = rng.choice(list(self.genuine))
                src = self.genuine[sysid]
                if rng.random() < 0.6:
                    data, kind = self.refused.frame(rng, sysid, 1), "forged_refused"
                    self.forged.add(data)
                else:  # only what holds no valid frame: nothing believable from there
                    data, kind = self.stream.next_undecodable()[1], "forged_mutated"
            else:
                kind, data = self.stream.next()
                src = GCS_ATTACKER
            self.net._deliver(data, src, GCS)
            self.by_kind[kind] += 1
            self.sent += 1
        self.attacker.receive(1 << 20)  # what vehicles and the GCS sent back to the attacker: discarded


# ---- at the vehicles ------------------------------------------------------------------------------------
VEHICLE_ATTACKER = ("attacker", 7777)

# valid frames a vehicle answers or ignores without changing what it flies (the bases of the mutations)
HARMLESS = [
    lambda r, e: e.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0),
    lambda r, e: e.timesync_encode(0, r.randrange(2**62)),
    lambda r, e: e.timesync_encode(r.randrange(1, 2**62), r.randrange(2**62)),
    lambda r, e: e.param_request_read_encode(0, 0, b"ANGLE_MAX", -1),
    lambda r, e: e.command_long_encode(0, 0, mavlink.MAV_CMD_GET_HOME_POSITION, 0, 0, 0, 0, 0, 0, 0, 0),
    lambda r, e: e.mission_request_list_encode(0, 0),
    lambda r, e: e.command_ack_encode(r.randrange(65536), r.randrange(256)),
    lambda r, e: e.attitude_encode(0, 1.0, 2.0, 3.0, 0.0, 0.0, 0.0),
]


def _unit_q(r):
    v = np.array([r.gauss(0, 1) for _ in range(4)])
    return list(v / np.linalg.norm(v))


# (reason the vehicle must count, builder): valid frames addressed to the vehicle (target 0: every vehicle)
REFUSALS = [
    ("nonfinite", lambda r, e: e.set_attitude_target_encode(0, 0, 0, 0b111, [r.choice((NAN, INF)), 0, 0, 0], 0, 0, 0,
                                                            0.5)),
    ("nonfinite", lambda r, e: e.set_attitude_target_encode(0, 0, 0, 0, [1, 0, 0, 0], 0, -INF, NAN, 0.5)),
    ("nonfinite", lambda r, e: e.set_attitude_target_encode(0, 0, 0, 0b111, [1, 0, 0, 0], 0, 0, 0,
                                                            r.choice((NAN, INF, -INF)))),
    ("bad_quaternion", lambda r, e: e.set_attitude_target_encode(
        0, 0, 0, r.choice((0, 0b111)), r.choice(([0, 0, 0, 0], [1e20, 0, 0, 0], [3e38, 3e38, 0, 0], [0.5, 0.5, 0, 0],
                                                  [1.01, 0, 0, 0])), 0, 0, 0, 0.5)),
    ("absurd_rate", lambda r, e: e.set_attitude_target_encode(0, 0, 0, 0, _unit_q(r),
                                                              r.choice((1e6, -3e38, 2 * MAX_BODY_RATE_RAD_S)), 0, 0,
                                                              0.5)),
    ("bad_mask", lambda r, e: e.set_attitude_target_encode(0, 0, 0, 0b1000_0111, [1, 0, 0, 0], 0, 0, 0, 0.5)),
    ("nonfinite", lambda r, e: e.set_position_target_local_ned_encode(
        0, 0, 0, mavlink.MAV_FRAME_LOCAL_NED, 0b110111111000, r.choice((NAN, INF)), 0, -1, 0, 0, 0, 0, 0, 0, 0, 0)),
    ("bad_mask", lambda r, e: e.set_position_target_local_ned_encode(
        0, 0, 0, mavlink.MAV_FRAME_LOCAL_NED, 0b110111111111, 0, 0, -1, 0, 0, 0, 0, 0, 0, 0, 0)),
    ("bad_frame", lambda r, e: e.set_position_target_local_ned_encode(
        0, 0, 0, r.choice((0, 6, 99)), 0b110111111000, 0, 0, -1, 0, 0, 0, 0, 0, 0, 0, 0)),
    ("refused", lambda r, e: e.command_long_encode(0, 0, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                   r.choice((NAN, INF, 2.0, -1.0)), 21196, 0, 0, 0, 0, 0)),
    ("refused", lambda r, e: e.command_long_encode(0, 0, mavlink.MAV_CMD_DO_SET_MODE, 0, NAN, r.choice((NAN, INF)),
                                                   0, 0, 0, 0, 0)),
    ("refused", lambda r, e: e.command_int_encode(0, 0, 0, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 0, NAN, INF, 0,
                                                  0, 0, 0, 0)),
    ("refused", lambda r, e: e.param_set_encode(0, 0, b"ANGLE_MAX", r.choice((NAN, INF, -INF)),
                                                mavlink.MAV_PARAM_TYPE_REAL32)),
    ("refused", lambda r, e: e.param_set_encode(0, 0, r.randbytes(8).hex().upper().encode()[:16], 1.0,
                                                mavlink.MAV_PARAM_TYPE_REAL32)),
    ("not_for_us", lambda r, e: e.command_long_encode(77, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0,
                                                      0, 0, 0)),
    ("not_for_us", lambda r, e: e.set_attitude_target_encode(0, r.randrange(4, 250), 1, 0b111, [0.7, 0.7, 0, 0], 0,
                                                             0, 0, 1.0)),
]


class VehicleAttack:
    """Hostile datagrams at every vehicle's address: the mutations of `tests.fuzz_frames` built on harmless frames,
    and every refusal of REFUSALS (with spoofed source sysids and compids: a GCS's, a vehicle's, any)."""

    def __init__(self, net: MemoryNetwork, vehicles: list[tuple], seed: int) -> None:
        self.net, self.vehicles = net, vehicles
        self.rng = random.Random(seed + 1)
        self.harmless = FrameSource(HARMLESS)
        self.refusals = [FrameSource([b]) for _, b in REFUSALS]
        srcs = (255, 250, 245, 1, 2, 3, 0)
        self.stream = HostileStream(
            seed, valid=lambda r: self.harmless.frame(r, r.choice(srcs), r.choice((190, 1, 0)), v1=r.random() < 0.3),
            hostile=self._refusal)
        self.attacker = net.endpoint(VEHICLE_ATTACKER)
        self.by_kind = dict.fromkeys(KINDS, 0)
        self.expected = [dict() for _ in vehicles]  # per vehicle: reason -> refusals sent
        self._last_reason = None
        self.sent = 0

    def _refusal(self, r) -> bytes:
        k = r.randrange(len(REFUSALS))
        self._last_reason = REFUSALS[k][0]
        return self.refusals[k].frame(r, r.choice((255, 250, 1, 2, 3, 0)), r.choice((190, 1, 0, r.randrange(256))),
                                      v1=r.random() < 0.2)

    def send(self, n: int) -> None:
        for _ in range(n):
            i = self.rng.randrange(len(self.vehicles))
            kind, data = self.stream.next()
            if kind == "hostile_values":
                e = self.expected[i]
                e[self._last_reason] = e.get(self._last_reason, 0) + 1
            self.net._deliver(data, VEHICLE_ATTACKER, self.vehicles[i])
            self.by_kind[kind] += 1
            self.sent += 1
        self.attacker.receive(1 << 20)  # the vehicles' answers to the attacker: discarded
