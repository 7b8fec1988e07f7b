"""The sticks room of the firmware: ArduPilot's RC_CHANNELS_OVERRIDE as a pilot's sticks (STABILIZE: lean angles
and throttle, mid-stick hover; ALT_HOLD: lean angles and a climb rate).  PX4 takes MANUAL_CONTROL, which is not
simulated: its personality does not take RC overrides."""
from __future__ import annotations

import math

from agents.decode import RcOverride
from model.geometry import wrap_pi
from model.quaternion import from_euler


class Sticks:
    """Vehicle `fw.index`'s last RC override."""

    def __init__(self, fw) -> None:
        self.fw = fw
        self.channels_us: tuple[int, int, int, int] | None = None
        self.t_s = -math.inf
        """When the last override arrived."""

    def on_override(self, rc: RcOverride) -> None:
        if self.fw.personality.takes_rc_override:
            self.channels_us = rc.channels_us
            self.t_s = self.fw.t_s

    def read(self, t_s: float):
        """Roll, pitch (rad), yaw rate (rad/s) and throttle 0..1 of an override within RC_OVERRIDE_TIME, or None."""
        rc = self.channels_us
        if rc is None:
            return None
        params = self.fw.params
        timeout = params["RC_OVERRIDE_TIME"]
        if timeout >= 0 and t_s - self.t_s > timeout:
            return None
        ch = [1500 if v in (0, 65535) else min(2000, max(1000, v)) for v in rc[:4]]
        ch[2] = 1000 if rc[2] in (0, 65535) else ch[2]
        lean = math.radians(params[self.fw.personality.lean_limit_cdeg] / 100.0)
        return ((ch[0] - 1500) / 500.0 * lean, (ch[1] - 1500) / 500.0 * lean,
                (ch[3] - 1500) / 500.0 * math.radians(params["PILOT_Y_RATE"]), (ch[2] - 1000) / 1000.0)

    def fly(self, sticks) -> None:
        """STABILIZE: sticks are lean angles and throttle (mid-stick = hover); ALT_HOLD: throttle is a climb rate
        (dead band +-10 % around mid-stick, the climb and descent speeds at the ends)."""
        fw = self.fw
        p, params, sp = fw.personality, fw.params, fw.setpoints
        roll, pitch, yaw_rate, thr = sticks
        yaw = float(wrap_pi(sp.demand.yaw_rad[fw.index] + yaw_rate / fw.control_hz))
        q = from_euler(roll, pitch, yaw)
        if fw.modes.mode in p.manual_throttle_modes:
            hover = params[p.hover_thrust_param]
            frac = thr / 0.5 * hover if thr <= 0.5 else hover + (thr - 0.5) / 0.5 * (1.0 - hover)
            sp.stick_attitude(q, yaw, yaw_rate, thrust_n=frac * fw.airframe.max_collective_thrust_n)
            lift = frac > hover * 1.02
        else:
            up, dn = p.speed_up, p.speed_dn
            if thr > 0.6:
                climb = (thr - 0.6) / 0.4 * params[up.name] / up.per_si
            elif thr < 0.4:
                climb = -(0.4 - thr) / 0.4 * params[dn.name] / dn.per_si
            else:
                climb = 0.0
            sp.stick_attitude(q, yaw, yaw_rate, climb_m_s=climb)
            lift = climb > 0.05
        if not fw.land.flying:
            fw.modes.intend_airborne(lift)
