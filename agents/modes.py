"""The modes-and-arming room of the firmware: the flight mode, armed or not, the pre-arm checks, the takeoff
flags, and the HEARTBEAT's system status.  Entering a mode resets the other rooms to hold where the vehicle is
(`ModesAndArming.set_mode`)."""
from __future__ import annotations

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agents.personality import Behaviour

B = Behaviour
ARMING_FORBIDDEN = (B.LAND, B.RTL)
TAKEOFF_INTENT = (B.TAKEOFF, B.MISSION)
"""Behaviours that lift off as soon as the vehicle is armed."""


class ModesAndArming:
    """Vehicle `fw.index`'s mode and arming state."""

    def __init__(self, fw) -> None:
        self.fw = fw
        self.mode = fw.personality.boot_mode
        self.armed = False
        self.armed_at_s = 0.0
        """When the vehicle armed, or last touched down (the pre-flight disarm delay counts from it)."""
        self.airborne_intent = False
        """Armed on the ground: whether the current behaviour asks to lift off (else motors idle)."""
        self.taking_off = False
        self.takeoff_alt_m = 0.0
        self.system_status = mavlink.MAV_STATE_STANDBY

    @property
    def behaviour(self) -> Behaviour:
        return self.fw.personality.behaviour[self.mode]

    # ---- small changes from the other rooms --------------------------------------------------------------
    def intend_airborne(self, lift: bool = True) -> None:
        self.airborne_intent = lift

    def set_taking_off(self, taking_off: bool) -> None:
        self.taking_off = taking_off

    def set_status(self, system_status: int) -> None:
        self.system_status = system_status

    def restart_disarm_timer(self) -> None:
        self.armed_at_s = self.fw.t_s

    def landed(self) -> None:
        self.airborne_intent = False
        self.taking_off = False

    # ---- modes -------------------------------------------------------------------------------------------
    def allows_arming(self, name: str) -> bool:
        fw = self.fw
        b = fw.personality.behaviour[name]
        if b in ARMING_FORBIDDEN:
            return False
        if b is B.MISSION:  # ArduCopter: not in AUTO (AUTO_OPTIONS 0); PX4: with a mission to fly
            return fw.personality.arms_in_mission_mode and fw.mission_flight.cannot_start() is None
        if b is B.OFFBOARD:
            return fw.setpoints.offboard_signal_ok()
        return True

    def request_mode(self, name: str) -> bool:
        fw = self.fw
        p = fw.personality
        if name not in p.modes:
            return False
        if name == self.mode:
            return True
        b = p.behaviour[name]
        if b is B.OFFBOARD and not fw.setpoints.offboard_signal_ok():
            fw.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Switching to Offboard is currently not available")
            return False
        if b in (B.LAND, B.RTL, B.TAKEOFF) and not self.armed and p.auto_modes_need_arming:
            return False
        if b is B.MISSION:
            why = fw.mission_flight.cannot_start()
            if why is not None:
                fw.statustext(mavlink.MAV_SEVERITY_CRITICAL, f"{p.mission_label}: {why}")
                return False
        self.set_mode(name)
        return True

    def set_mode(self, name: str, announce: bool = True) -> None:
        """Enter a mode: each starts from holding where the vehicle is."""
        fw = self.fw
        i, p, plant, shaper = fw.index, fw.personality, fw.plant, fw.shaper
        self.mode = name
        b = p.behaviour[name]
        here = plant.pos_ned_m[i]
        shaper.hold(i, here)
        shaper.snap(i)
        fw.setpoints.on_mode_change()
        fw.failsafes.on_mode_change()
        fw.rtl.restart()
        params = fw.params
        shaper.set_speeds(i, *(params[ref.name] / ref.per_si for ref in (p.speed_xy, p.speed_up, p.speed_dn)))
        if b is B.TAKEOFF:
            home_down = plant.home_ned_m[i][2]
            shaper.go_to_down(i, home_down - self.takeoff_alt_m if not fw.land.flying
                              else min(here[2], home_down - self.takeoff_alt_m))
            if self.armed:
                self.airborne_intent = True
        elif b is B.OFFBOARD:
            fw.setpoints.resume_offboard()
        self.taking_off = b is B.TAKEOFF
        if b is B.MISSION:
            fw.mission_flight.restart_item()
            if self.armed and not fw.land.flying:
                self.airborne_intent = True
        if announce:
            fw.statustext(mavlink.MAV_SEVERITY_INFO, f"Mode {name}")

    def takeoff(self, alt_m: float) -> None:
        """GUIDED's NAV_TAKEOFF: climb to alt_m above home."""
        fw = self.fw
        i = fw.index
        self.takeoff_alt_m = alt_m
        fw.setpoints.takeoff(fw.plant.pos_ned_m[i], fw.plant.home_ned_m[i][2] - alt_m)
        self.airborne_intent = True
        self.taking_off = True

    def set_takeoff_alt(self, alt_m: float) -> None:
        self.takeoff_alt_m = alt_m

    # ---- arming ------------------------------------------------------------------------------------------
    def prearm_failure(self) -> str | None:
        fw = self.fw
        i, plant = fw.index, fw.plant
        if not self.allows_arming(self.mode):
            return f"mode {self.mode} does not allow arming"
        if fw.params.get("ARMING_CHECK", 1) == 0:
            return None
        sticks = fw.sticks.read(fw.t_s) if self.behaviour is B.STABILIZE else None
        if sticks is not None and self.mode in fw.personality.manual_throttle_modes and sticks[3] > 0.05:
            return "throttle too high"
        if not bool(plant.on_ground[i]):
            return "vehicle not on the ground"
        v = plant.vel_ned_m_s[i]
        if float(np.linalg.norm(v)) > 0.5:
            return "vehicle moving"
        if plant.battery_pct[i] < 10.0:
            return "battery low"
        return None

    def arm(self) -> None:
        fw = self.fw
        self.armed = True
        self.armed_at_s = fw.t_s
        fw.land.on_arm(fw.t_s)
        self.airborne_intent = self.behaviour in TAKEOFF_INTENT
        fw.mission_flight.restart_item()
        self.system_status = mavlink.MAV_STATE_ACTIVE
        fw.shaper.snap(fw.index)
        fw.statustext(mavlink.MAV_SEVERITY_INFO, "Arming motors")

    def disarm(self, why: str) -> None:
        fw = self.fw
        self.armed = False
        self.airborne_intent = False
        fw.land.on_disarm()
        self.system_status = mavlink.MAV_STATE_STANDBY
        fw.failsafes.on_disarm()
        fw.statustext(mavlink.MAV_SEVERITY_INFO, f"Disarming motors ({why})")
