"""The return-to-launch room of the firmware: RTL's climb to the return altitude, the flight home, and the landing
(LAND's descent at the landing speed, which RTL and a mission's NAV_LAND end with too)."""
from __future__ import annotations

import enum
import math

from agents.personality import LAND_HIGH_M


class RtlPhase(enum.IntEnum):
    START = 0
    CLIMB = 1  # to the return altitude (or stay higher)
    HOME = 2  # fly over home at that altitude
    LAND = 3  # over home: land (the mode stays RTL, as both firmwares do)


class ReturnToLaunch:
    """Vehicle `fw.index`'s RTL."""

    def __init__(self, fw) -> None:
        self.fw = fw
        self.phase = RtlPhase.START

    def restart(self) -> None:
        self.phase = RtlPhase.START

    @property
    def landing(self) -> bool:
        return self.phase is RtlPhase.LAND

    def descend(self) -> None:
        """Land where the vehicle is: descend at the landing speed (the land detector ends it)."""
        fw = self.fw
        i, p, params, shaper = fw.index, fw.personality, fw.params, fw.shaper
        fw.setpoints.fly_position()
        height = fw.plant.home_ned_m[i][2] - fw.plant.pos_ned_m[i][2]
        ref = p.land_speed if p.land_speed_high is None or height < LAND_HIGH_M else p.land_speed_high
        v = params[ref.name] / ref.per_si
        shaper.move_at(i, (0.0, 0.0, v), shaper.ref_pos_ned_m[i])
        shaper.set_speed_dn(i, max(v, 0.1))

    def fly_home(self) -> bool:
        """The climb to the return altitude and the flight home, one tick; True once above home (then land)."""
        fw = self.fw
        i, shaper = fw.index, fw.shaper
        fw.setpoints.fly_position()
        home = fw.plant.home_ned_m[i]
        here = fw.plant.pos_ned_m[i]
        ref = fw.personality.rtl_alt
        rtl_alt = fw.params[ref.name] / ref.per_si
        goal = shaper.goal_pos_ned_m[i]
        if self.phase is RtlPhase.START:
            shaper.go_to(i, (here[0], here[1], min(here[2], home[2] - rtl_alt)))
            self.phase = RtlPhase.CLIMB
        elif self.phase is RtlPhase.CLIMB and abs(here[2] - goal[2]) < 0.3:
            shaper.go_to(i, (home[0], home[1], goal[2]))
            self.phase = RtlPhase.HOME
        elif self.phase is RtlPhase.HOME and math.hypot(here[0] - home[0], here[1] - home[1]) < 0.5:
            self.phase = RtlPhase.LAND
        return self.phase is RtlPhase.LAND
