"""The land detector room of the firmware: on the ground or flying, the MAVLink landed state, and the automatic
disarms on the ground (before a takeoff: the personality's `disarm_delay`; after a landing: PX4's
COM_DISARM_LAND)."""
from __future__ import annotations

import enum


LAND_DETECT_S = 1.0
"""Time on the ground (descending or idle) before a landing counts as complete (ArduPilot's land detector)."""


class LandedState(enum.Enum):
    """EXTENDED_SYS_STATE.landed_state (`agents.encode` maps it to MAV_LANDED_STATE)."""

    ON_GROUND = "on_ground"
    IN_AIR = "in_air"
    TAKEOFF = "takeoff"
    LANDING = "landing"


class LandDetector:
    """Vehicle `fw.index` on the ground or in the air."""

    def __init__(self, fw) -> None:
        self.fw = fw
        self.flying = False
        self.ground_since_s = 0.0
        """When the vehicle last touched the ground (while armed: reset at each tick in the air)."""
        self.landed_state = LandedState.ON_GROUND
        self.landed_disarm_at_s: float | None = None
        """PX4: when COM_DISARM_LAND disarms after the last landing."""

    def on_arm(self, t_s: float) -> None:
        self.ground_since_s = t_s

    def on_disarm(self) -> None:
        self.flying = False

    def disarmed(self, on_ground: bool) -> None:
        self.flying = False
        self.landed_state = LandedState.ON_GROUND if on_ground else LandedState.IN_AIR

    def settle_on_ground(self) -> None:
        self.landed_state = LandedState.ON_GROUND

    def touch(self, t_s: float, on_ground: bool) -> bool:
        """One tick armed; True when a landing has just completed (on the ground for LAND_DETECT_S)."""
        if on_ground:
            if self.flying and t_s - self.ground_since_s >= LAND_DETECT_S:
                self.flying = False
                return True
        else:
            self.ground_since_s = t_s
            self.flying = True
        return False

    def classify(self, *, landing: bool, taking_off: bool) -> None:
        if not self.flying:
            self.landed_state = LandedState.ON_GROUND
        elif landing:
            self.landed_state = LandedState.LANDING
        elif taking_off:
            self.landed_state = LandedState.TAKEOFF
        else:
            self.landed_state = LandedState.IN_AIR

    def preflight_disarm_due(self, t_s: float, armed_at_s: float) -> bool:
        """Armed on the ground without a takeoff for the personality's disarm delay (<= 0: never)."""
        ref = self.fw.personality.disarm_delay
        delay = self.fw.params[ref.name] / ref.per_si
        return delay > 0 and t_s - max(armed_at_s, self.ground_since_s) >= delay

    def disarm_after_landing(self, t_s: float) -> None:
        """PX4: COM_DISARM_LAND counts from touchdown (the land detector took LAND_DETECT_S of it)."""
        name = self.fw.personality.land_disarm_param
        self.landed_disarm_at_s = t_s + max(0.0, self.fw.params[name] - LAND_DETECT_S)

    def landed_disarm_due(self, t_s: float) -> bool:
        at = self.landed_disarm_at_s
        if at is None:
            return False
        if self.flying or self.fw.params[self.fw.personality.land_disarm_param] <= 0:
            self.landed_disarm_at_s = None
            return False
        if t_s >= at:
            self.landed_disarm_at_s = None
            return True
        return False
