"""What a mission records for its report (gcs/report.py): telemetry in fleet time, the leader's references in
mission time (mission time = fleet time - t0, applied by the report), the commands' lag."""
from __future__ import annotations

import dataclasses

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs.fleet import Fleet


@dataclasses.dataclass
class Recording:
    """Telemetry (fleet time) and leader references (mission time), per sysid."""

    pos: dict[int, list] = dataclasses.field(default_factory=dict)  # (t, x, y, z, vx, vy, vz)
    att: dict[int, list] = dataclasses.field(default_factory=dict)  # (t, w, x, y, z)
    pwm: dict[int, list] = dataclasses.field(default_factory=dict)  # (t, p1..p4)
    armed: dict[int, list] = dataclasses.field(default_factory=dict)  # (t, armed)
    leader_ref: list = dataclasses.field(default_factory=list)  # (t, x, y, z, yaw, leader sysid)
    latency_s: list = dataclasses.field(default_factory=list)


class Recorder:
    """A station's `on_message` hook filling a `Recording` from every message of a known vehicle."""

    def __init__(self, fleet: Fleet, rec: Recording) -> None:
        self.fleet = fleet
        self.rec = rec

    def on_message(self, m) -> None:
        sid = m.get_srcSystem()
        fleet = self.fleet
        v = fleet.vehicles.get(sid)
        if v is None:
            return
        mid = m.get_msgId()
        s = v.slot
        off = v.clock_offset_s or 0.0
        if mid == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            o = fleet.origin_ned_m[s]
            self.rec.pos.setdefault(sid, []).append((m.time_boot_ms * 1e-3 - off, m.x + o[0], m.y + o[1],
                                                     m.z + o[2], m.vx, m.vy, m.vz))
        elif mid == mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            self.rec.att.setdefault(sid, []).append((m.time_boot_ms * 1e-3 - off, m.q1, m.q2, m.q3, m.q4))
        elif mid == mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW and m.port == 0:
            self.rec.pwm.setdefault(sid, []).append((m.time_usec * 1e-6 - off, m.servo1_raw, m.servo2_raw,
                                                     m.servo3_raw, m.servo4_raw))
        elif mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT and v.compid == m.get_srcComponent():
            lst = self.rec.armed.setdefault(sid, [])
            if not lst or lst[-1][1] != v.armed:
                lst.append((fleet.t_s, v.armed))
