"""The MAVLink mission protocol of one vehicle (upload, download, clear, set current), as pure state: messages
in, messages out, time passed in.  What a stored mission makes the vehicle fly is `agents.mission_flight`'s AUTO
(ArduPilot) / MISSION (PX4) behaviour; this module holds the items and speaks the protocol.

Personality differences (ArduPilot's AP_Mission and GCS_MAVLink mission handlers, PX4's MavlinkMissionManager):

- ArduPilot keeps its home as item 0: a download starts with the home position (seq 0), an uploaded item 0 is
  taken as home's placeholder and never flown, and the mission starts at item 1.  PX4 flies from item 0.
- Items are MISSION_ITEM_INT (MISSION_ITEM, float coordinates, is answered too); upload is driven by the
  vehicle's MISSION_REQUEST_INT, re-requested every `RETRY_S` and given up after `RETRIES` tries.
- MISSION_ACK codes: ACCEPTED, ERROR (an item outside an upload), NO_SPACE (more than `MAX_ITEMS`),
  UNSUPPORTED_FRAME, UNSUPPORTED (a command we do not fly), INVALID_PARAM7 (a non-finite altitude),
  INVALID_SEQUENCE (a download request past the end), UNSUPPORTED for fence and rally uploads.
"""
from __future__ import annotations

import math

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agents import decode as D
from agents import encode as E
from agents.decode import MissionItem

MAX_ITEMS = 700
"""Mission capacity (ArduPilot's SITL storage holds about 700 items; PX4 more)."""
RETRY_S = 0.5
RETRIES = 6
MISSION = mavlink.MAV_MISSION_TYPE_MISSION

NAV_COMMANDS = (mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_TAKEOFF, mavlink.MAV_CMD_NAV_LAND,
                mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH)
"""The navigation commands a mission may hold (flown by the vehicle)."""
DO_COMMANDS = (mavlink.MAV_CMD_DO_CHANGE_SPEED,)
"""The other commands a mission may hold (acted on when reached)."""
GLOBAL_FRAMES = (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                 mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
RELATIVE_FRAMES = (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)


def check_item(item: MissionItem) -> int:
    """MAV_MISSION_ACCEPTED, or the MISSION_ACK code refusing the item."""
    if item.command in NAV_COMMANDS:
        if item.command != mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH and item.frame not in GLOBAL_FRAMES:
            return mavlink.MAV_MISSION_UNSUPPORTED_FRAME
        if item.command != mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH and not math.isfinite(item.z):
            return mavlink.MAV_MISSION_INVALID_PARAM7
        if not (-90.0 <= item.lat_deg <= 90.0 and -180.0 <= item.lon_deg <= 180.0):
            return mavlink.MAV_MISSION_INVALID_PARAM5_X
        return mavlink.MAV_MISSION_ACCEPTED
    if item.command in DO_COMMANDS:
        return mavlink.MAV_MISSION_ACCEPTED
    return mavlink.MAV_MISSION_UNSUPPORTED


class MissionStore:
    """The items of one vehicle and its side of the mission protocol.

    ``handle(msg, t_s)`` and ``tick(t_s)`` return the messages to send; `home_item` makes ArduPilot's item 0.
    """

    def __init__(self, home_at_zero: bool) -> None:
        self.home_at_zero = home_at_zero
        self.items: list[MissionItem] = []
        """The mission as uploaded (ArduPilot: items[0] is home's placeholder)."""
        self.current = self.first_seq
        self.changed = 0
        """Counts completed uploads and clears (the vehicle restarts its mission on a change)."""
        self._up: list[MissionItem] | None = None
        self._up_count = 0
        self._up_peer = (0, 0)
        self._up_last_s = 0.0
        self._up_tries = 0
        self.refused = 0

    @property
    def first_seq(self) -> int:
        return 1 if self.home_at_zero else 0

    @property
    def count(self) -> int:
        """Items on the vehicle as a download lists them (ArduPilot: home included)."""
        if self.home_at_zero:
            return max(1, len(self.items))
        return len(self.items)

    @property
    def total(self) -> int:
        """MISSION_CURRENT.total: the mission items without ArduPilot's home."""
        return len(self.items) - (1 if self.home_at_zero and self.items else 0)

    def flyable(self) -> list[MissionItem]:
        return self.items[self.first_seq:]

    def item(self, seq: int) -> MissionItem | None:
        return self.items[seq] if self.first_seq <= seq < len(self.items) else None

    # ---- protocol ---------------------------------------------------------------------------------------
    def handle(self, msg, t_s: float, home_item) -> list:
        """One mission message addressed to the vehicle -> the replies.  `home_item()` -> MissionItem (seq 0)."""
        kind = msg.get_type()
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        mtype = getattr(msg, "mission_type", MISSION)
        if kind == "MISSION_COUNT":
            return self._on_count(msg, peer, mtype, t_s)
        if kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            return self._on_item(msg, peer, mtype, t_s)
        if kind == "MISSION_REQUEST_LIST":
            count = self.count if mtype == MISSION else 0
            return [mavlink.MAVLink_mission_count_message(*peer, count, mtype)]
        if kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            return self._on_request(msg, peer, mtype, home_item, as_int=kind == "MISSION_REQUEST_INT")
        if kind == "MISSION_CLEAR_ALL":
            if mtype != MISSION:
                return [self._ack(peer, mavlink.MAV_MISSION_UNSUPPORTED, mtype)]
            self.items = []
            self._up = None
            self.current = self.first_seq
            self.changed += 1
            return [self._ack(peer, mavlink.MAV_MISSION_ACCEPTED, mtype)]
        if kind == "MISSION_SET_CURRENT":
            self.set_current(int(msg.seq))
            return []
        return []  # MISSION_ACK of a download: nothing to do

    def set_current(self, seq: int) -> bool:
        if self.item(seq) is None:
            self.refused += 1
            return False
        self.current = seq
        return True

    def _ack(self, peer, code: int, mtype: int = MISSION):
        if code != mavlink.MAV_MISSION_ACCEPTED:
            self.refused += 1
        return mavlink.MAVLink_mission_ack_message(*peer, code, mtype)

    def _on_count(self, msg, peer, mtype, t_s) -> list:
        if mtype != MISSION:
            return [self._ack(peer, mavlink.MAV_MISSION_UNSUPPORTED, mtype)]
        n = int(msg.count)
        if n > MAX_ITEMS:
            return [self._ack(peer, mavlink.MAV_MISSION_NO_SPACE)]
        if n == 0:
            self.items, self._up = [], None
            self.current = self.first_seq
            self.changed += 1
            return [self._ack(peer, mavlink.MAV_MISSION_ACCEPTED)]
        self._up, self._up_count, self._up_peer = [], n, peer
        return [self._request(t_s)]

    def _request(self, t_s: float):
        self._up_last_s = t_s
        self._up_tries = 0
        return mavlink.MAVLink_mission_request_int_message(*self._up_peer, len(self._up or ()), MISSION)

    def _on_item(self, msg, peer, mtype, t_s) -> list:
        if self._up is None or mtype != MISSION or peer != self._up_peer:
            return [self._ack(peer, mavlink.MAV_MISSION_ERROR, mtype)]
        expected = len(self._up)
        if msg.seq != expected:  # a repeat or a jump: ask again for the one expected
            return [self._request(t_s)]
        item = D.mission_item(msg)
        code = check_item(item)
        if code != mavlink.MAV_MISSION_ACCEPTED and not (self.home_at_zero and msg.seq == 0):
            self._up = None  # ArduPilot takes any item 0 as home's placeholder
            return [self._ack(peer, code)]
        self._up.append(item)
        if len(self._up) < self._up_count:
            return [self._request(t_s)]
        self.items, self._up = self._up, None
        self.current = self.first_seq
        self.changed += 1
        return [self._ack(peer, mavlink.MAV_MISSION_ACCEPTED)]

    def _on_request(self, msg, peer, mtype, home_item, as_int: bool) -> list:
        seq = int(msg.seq)
        if mtype != MISSION or not 0 <= seq < self.count:
            return [self._ack(peer, mavlink.MAV_MISSION_INVALID_SEQUENCE, mtype)]
        it = home_item() if self.home_at_zero and seq == 0 else self.items[seq]
        return [E.mission_item(*peer, seq, it, seq == self.current, as_int, MISSION)]

    def tick(self, t_s: float) -> list:
        """Re-request an awaited upload item every RETRY_S; give up after RETRIES tries."""
        if self._up is None or t_s - self._up_last_s < RETRY_S:
            return []
        self._up_tries += 1
        if self._up_tries > RETRIES:
            self._up = None
            self.refused += 1
            return [mavlink.MAVLink_mission_ack_message(*self._up_peer, mavlink.MAV_MISSION_OPERATION_CANCELLED,
                                                        MISSION)]
        self._up_last_s = t_s
        return [mavlink.MAVLink_mission_request_int_message(*self._up_peer, len(self._up), MISSION)]
