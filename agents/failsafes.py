"""The failsafes room of the firmware: battery warnings, the attitude-target timeout (ArduCopter's GUID_TIMEOUT),
the offboard loss (PX4: HOLD, then LAND after QS_OFL_LAND_T) and the ground station loss (the personality's
GCS-loss parameters and actions).  `Failsafes` owns what they remember; what they do goes through the modes and
setpoints rooms."""
from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agents.personality import Behaviour
from agents.setpoints import SetpointKind

BATTERY_LOW_PCT = 10.0
BATTERY_CRITICAL_PCT = 2.0


class Failsafes:
    """Vehicle `fw.index`'s failsafes."""

    def __init__(self, fw) -> None:
        self.fw = fw
        self.battery_warned = 0
        """0 none, 1 low (< 10 %), 2 critical (<= 2 %)."""
        self.gcs_seen_s: float | None = None
        """When the last HEARTBEAT of our ground station (MAV_GCS_SYSID) arrived; None: never."""
        self.gcs_lost = False
        self.offboard_lost_s: float | None = None
        """When the offboard failsafe switched to HOLD (None: not in that failsafe)."""

    def gcs_heard(self, t_s: float) -> None:
        self.gcs_seen_s = t_s

    def on_disarm(self) -> None:
        self.gcs_lost = False

    def on_mode_change(self) -> None:
        self.offboard_lost_s = None

    def battery(self) -> None:
        """Battery: CRITICAL below 10 %, EMERGENCY at 2 % (announced; no action, as ArduPilot's FS_*_ACT = 0)."""
        fw = self.fw
        pct = fw.plant.battery_pct[fw.index]
        level = 2 if pct <= BATTERY_CRITICAL_PCT else 1 if pct < BATTERY_LOW_PCT else 0
        if level > self.battery_warned:
            self.battery_warned = level
            fw.statustext(mavlink.MAV_SEVERITY_EMERGENCY if level == 2 else mavlink.MAV_SEVERITY_CRITICAL,
                          f"Battery {'critical' if level == 2 else 'low'}: {pct:.0f}%")
        if fw.modes.armed and level:
            fw.modes.set_status(mavlink.MAV_STATE_EMERGENCY if level == 2
                                else max(fw.modes.system_status, mavlink.MAV_STATE_CRITICAL))

    def check(self, t_s: float, b: Behaviour) -> None:
        """The battery, PX4's landed auto-disarm, the setpoint, offboard and ground station failsafes, one tick
        (`b`: the behaviour when the tick began)."""
        fw = self.fw
        p, params, sp, modes = fw.personality, fw.params, fw.setpoints, fw.modes
        self.battery()
        if fw.land.landed_disarm_due(t_s):
            modes.disarm("landed")
            sp.off()
            return
        if sp.kind is SetpointKind.ATTITUDE and sp.attitude_active and p.attitude_timeout_param is not None:
            if t_s - sp.attitude_t_s > params[p.attitude_timeout_param]:
                sp.attitude_timed_out()
                fw.statustext(mavlink.MAV_SEVERITY_WARNING, "Guided setpoint timeout: level, hold alt")
        if b is Behaviour.OFFBOARD and t_s - sp.any_t_s > params["COM_OF_LOSS_T"]:
            action = p.offboard_loss_actions.get(int(params[p.offboard_loss_param]))
            fw.statustext(mavlink.MAV_SEVERITY_CRITICAL, f"Failsafe: offboard lost, {(action or 'hold').lower()}")
            if action == "DISARM":
                modes.disarm("offboard lost")
                sp.off()
                return
            modes.set_mode(action or p.navigator_hold_mode, announce=False)
            if action is None:
                self.offboard_lost_s = t_s  # hold, then land after QS_OFL_LAND_T
        if self.offboard_lost_s is not None and modes.mode == p.navigator_hold_mode and fw.land.flying:
            if t_s - self.offboard_lost_s >= params["QS_OFL_LAND_T"]:
                fw.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Failsafe: offboard lost, land")
                modes.set_mode(p.land_mode, announce=False)
        self._gcs_link(t_s)

    def _gcs_link(self, t_s: float) -> None:
        fw = self.fw
        p, params, modes = fw.personality, fw.params, fw.modes
        if self.gcs_seen_s is None:
            return
        lost = t_s - self.gcs_seen_s > params[p.gcs_loss_timeout_param]
        action = p.gcs_loss_actions.get(int(params[p.gcs_loss_enable_param]))
        if lost and action and fw.land.flying and not self.gcs_lost \
                and modes.behaviour is not Behaviour.LAND:  # a landing goes on (PX4 ignores it in LAND)
            self.gcs_lost = True
            modes.set_status(mavlink.MAV_STATE_CRITICAL)
            fw.statustext(mavlink.MAV_SEVERITY_CRITICAL, f"Failsafe: GCS lost, {action.lower()}")
            if action == "DISARM":
                modes.disarm("GCS lost")
                fw.setpoints.off()
                return
            modes.set_mode(action, announce=False)
        elif not lost and self.gcs_lost:
            self.gcs_lost = False
            modes.set_status(mavlink.MAV_STATE_ACTIVE)
            self.battery()
            fw.statustext(mavlink.MAV_SEVERITY_INFO, "GCS link regained")
