"""The mission-flight room of the firmware: what AUTO (ArduPilot) / MISSION (PX4) flies from the stored mission
(`agents.mission.MissionStore` holds the items and speaks the protocol): take off, fly to each waypoint within its
acceptance radius, hold there for its hold time, change speed, return to launch, land; then hold at the end."""
from __future__ import annotations

import enum
import math

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agents import encode as E
from agents.mission import NAV_COMMANDS, RELATIVE_FRAMES, MissionItem, MissionStore
from agents.personality import Behaviour
from model.geometry import lla_to_ned

WAYPOINT_RADIUS_M = 1.0
"""A waypoint counts as reached within this distance when its param2 (acceptance radius) is 0."""


class MissionPhase(enum.Enum):
    CLIMB = "climb"  # from the ground, first up to the item's (or the takeoff) altitude
    GO = "go"  # towards the item's target
    HOLD = "hold"  # at a waypoint, for its hold time
    LAND = "land"  # descending (NAV_LAND, or RTL inside AUTO)


def global_target_ned(lat_deg, lon_deg, z_m: float, frame: int, here_ned_m, home_ned_m, origin_lat_lon_alt):
    """A mission item's or DO_REPOSITION's target, world NED (flat earth about the origin).  Latitude and
    longitude None, 0, 0 or not finite: here; a non-finite altitude: the present one; `z_m` above home in the
    relative frames, AMSL otherwise."""
    lat, lon = lat_deg, lon_deg
    if lat is None or not (math.isfinite(lat) and math.isfinite(lon)) or (lat == 0 and lon == 0):
        north, east = float(here_ned_m[0]), float(here_ned_m[1])
    else:
        ned = lla_to_ned(lat, lon, 0.0, origin_lat_lon_alt)
        north, east = float(ned[0]), float(ned[1])
    if not math.isfinite(z_m):
        down = float(here_ned_m[2])
    elif frame in RELATIVE_FRAMES:
        down = float(home_ned_m[2]) - z_m
    else:
        down = origin_lat_lon_alt[2] - z_m
    return north, east, down


class MissionFlight:
    """Vehicle `fw.index` flying its mission."""

    def __init__(self, fw, store: MissionStore) -> None:
        self.fw = fw
        self.store = store
        self.seq: int | None = None
        """The item being flown (None: start the current item afresh)."""
        self.phase = MissionPhase.GO
        self.goal = (0.0, 0.0, 0.0)
        self.until_s = math.inf
        self.done = False

    @property
    def landing(self) -> bool:
        return self.phase is MissionPhase.LAND

    def restart_item(self) -> None:
        """Resume at the current item (ArduPilot MIS_RESTART 0, PX4 alike)."""
        self.seq = None

    def restart(self) -> None:
        """A new mission, a clear or a new current item: the item is (re)started, MISSION_CURRENT announced."""
        self.seq = None
        self.done = False
        self.fw.send(self.current_message())

    def current_message(self):
        m = self.store
        in_mission = self.fw.modes.behaviour is Behaviour.MISSION
        if not m.flyable():
            state = mavlink.MISSION_STATE_NO_MISSION
        elif self.done:
            state = mavlink.MISSION_STATE_COMPLETE
        elif in_mission:
            state = mavlink.MISSION_STATE_ACTIVE
        else:
            state = mavlink.MISSION_STATE_NOT_STARTED if m.current == m.first_seq else mavlink.MISSION_STATE_PAUSED
        return E.mission_current(m.current, m.total, state, in_mission)

    def cannot_start(self) -> str | None:
        """Why AUTO / MISSION cannot be entered now (None: it can)."""
        fw = self.fw
        items = self.store.flyable()
        if not any(it.command in NAV_COMMANDS for it in items):
            return "no mission"
        if fw.personality.mission_needs_takeoff_on_ground and fw.modes.armed and not fw.land.flying:
            nxt = next((it for it in items[self.store.current - self.store.first_seq:]
                        if it.command in NAV_COMMANDS), None)
            if nxt is None or nxt.command != mavlink.MAV_CMD_NAV_TAKEOFF:
                return "Missing Takeoff Cmd"  # ArduCopter's ModeAuto::init
        return None

    def _target(self, it: MissionItem) -> tuple[float, float, float]:
        fw = self.fw
        return global_target_ned(it.lat_deg if it.has_position else None, it.lon_deg, it.z, it.frame,
                                 fw.plant.pos_ned_m[fw.index], fw.plant.home_ned_m[fw.index], fw.home_lat_lon_alt)

    def next_item(self) -> None:
        fw, store = self.fw, self.store
        it = store.item(store.current)
        if it is not None and it.command in NAV_COMMANDS:
            fw.send(E.mission_item_reached(it.seq))
        store.current += 1
        self.seq = None
        if store.item(store.current) is None:
            store.current = store.first_seq + len(store.flyable())
            self.done = True
            fw.statustext(mavlink.MAV_SEVERITY_INFO, "Mission complete")
            last_nav = next((x for x in reversed(store.flyable()) if x.command in NAV_COMMANDS), None)
            last_wp = last_nav is not None and last_nav.command == mavlink.MAV_CMD_NAV_WAYPOINT
            # hold at the last waypoint (reached within its radius: the vehicle comes back to it)
            fw.shaper.go_to(fw.index, self.goal if last_wp else fw.plant.pos_ned_m[fw.index])
            fw.shaper.stop_moving(fw.index)
        fw.send(self.current_message())

    def fly(self, t_s: float) -> None:
        """Fly the current item, then the next, then hold."""
        fw = self.fw
        i, shaper, modes = fw.index, fw.shaper, fw.modes
        fw.setpoints.fly_position()
        if self.done:
            return
        it = self.store.item(self.store.current)
        if it is None:
            self.done = True
            return
        here = fw.plant.pos_ned_m[i]
        if self.seq != it.seq:  # start the item
            self.seq, self.phase, self.until_s = it.seq, MissionPhase.GO, math.inf
            shaper.stop_moving(i)
            if it.command == mavlink.MAV_CMD_DO_CHANGE_SPEED:
                if math.isfinite(it.param2) and it.param2 > 0:
                    shaper.set_speed_xy(i, it.param2)
                self.next_item()
                return
            if it.command == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
                fw.rtl.restart()
                if fw.personality.mission_rtl_mode is not None:  # PX4's navigator hands over to AUTO.RTL
                    modes.set_mode(fw.personality.mission_rtl_mode)
                    return
            north, east, down = self._target(it)
            if it.command == mavlink.MAV_CMD_NAV_TAKEOFF:
                north, east = float(here[0]), float(here[1])
                modes.set_taking_off(True)
            elif it.command == mavlink.MAV_CMD_NAV_LAND:
                down = float(here[2])  # fly over the landing point at the present height, then descend
            if not fw.land.flying and it.command in (mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_TAKEOFF):
                # on the ground: climb first (PX4 takes off to the item's or MIS_TAKEOFF_ALT, whichever higher)
                floor = fw.params.get("MIS_TAKEOFF_ALT", 0.0)
                self.phase = MissionPhase.CLIMB
                self.goal = (north, east, min(down, float(fw.plant.home_ned_m[i][2]) - floor))
                shaper.go_to(i, (float(here[0]), float(here[1]), self.goal[2]))
                modes.intend_airborne(modes.armed)
                modes.set_taking_off(True)
                return
            self.goal = (north, east, down)
            shaper.go_to(i, self.goal)
        gx, gy, gz = self.goal
        if self.phase is MissionPhase.CLIMB:
            if fw.land.flying and abs(here[2] - shaper.goal_pos_ned_m[i][2]) < 0.15:
                modes.set_taking_off(False)
                if it.command == mavlink.MAV_CMD_NAV_TAKEOFF:
                    self.next_item()
                else:
                    self.phase = MissionPhase.GO
                    shaper.go_to(i, self.goal)
            return
        if it.command == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:  # ArduPilot: RTL inside AUTO, then land
            if self.phase is MissionPhase.GO and fw.rtl.fly_home():
                self.phase = MissionPhase.LAND
            if self.phase is MissionPhase.LAND:
                fw.rtl.descend()
            return
        if it.command == mavlink.MAV_CMD_NAV_LAND:
            if self.phase is MissionPhase.GO and math.hypot(here[0] - gx, here[1] - gy) < 0.3:
                self.phase = MissionPhase.LAND
            if self.phase is MissionPhase.LAND:
                fw.rtl.descend()
            return
        dist = math.dist(tuple(here), (gx, gy, gz))
        if it.command == mavlink.MAV_CMD_NAV_TAKEOFF:
            if abs(here[2] - gz) < 0.15 or here[2] < gz:
                modes.set_taking_off(False)
                self.next_item()
            return
        radius = it.param2 if math.isfinite(it.param2) and it.param2 > 0 else WAYPOINT_RADIUS_M
        if self.phase is MissionPhase.GO and dist < radius:
            hold = it.param1 if math.isfinite(it.param1) and it.param1 > 0 else 0.0
            self.phase, self.until_s = MissionPhase.HOLD, t_s + hold
        if self.phase is MissionPhase.HOLD and t_s >= self.until_s:
            self.next_item()
