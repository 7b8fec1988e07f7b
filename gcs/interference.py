"""Is each flying participant still flying what the GCS commands?  (gcs/mission.py's module docstring.)

Departures: a duplicate sysid (two live sources, gcs.fleet); disarmed, or in another mode than the profile's
control mode, in `HEARTBEAT_PERSIST` consecutive HEARTBEATs (one frame is not enough); an attitude departing
from every recent command (gcs.trust.AttitudeWatch: tolerance and persistence), and, with the vehicle's
attitude-target echo, only when its target is not the GCS's either (not a disturbance); and only in the air: a
vehicle on the ground (not `airborne`: armed on its pad before its thrust lifts it, touched down) cannot take the
tilt it is commanded, and its autopilot echoes a level target meanwhile, so its attitude is not judged there."""
from __future__ import annotations

import math
from collections.abc import Callable

from gcs.fleet import Fleet, Vehicle
from gcs.profiles import Profile
from gcs.trust import AttitudeWatch

HEARTBEAT_PERSIST = 2
"""Consecutive HEARTBEATs showing a foreign armed state or mode that make it interference."""


class InterferenceCheck:
    def __init__(self, control_hz: float) -> None:
        self.period_s = 1.0 / control_hz
        self._hb_departures: dict[int, tuple[int, int]] = {}  # sysid -> (heartbeats seen, consecutive departures)
        self._att_checked: dict[int, float] = {}
        self._tgt_checked: dict[int, float] = {}
        self._next_check_s = -math.inf

    def forget(self, sysid: int) -> None:
        """A vehicle restarted (rejoin): its heartbeats and checks start afresh."""
        for d in (self._hb_departures, self._att_checked, self._tgt_checked):
            d.pop(sysid, None)

    def check(self, fleet: Fleet, participants: list[Vehicle], profiles: dict[int, Profile],
              watch: dict[int, AttitudeWatch], taken_out, take_out: Callable[[Vehicle, str], None],
              airborne: Callable[[Vehicle], bool]) -> None:
        """Once per control period: `take_out(v, why)` for every participant (not lost, not taken out yet)
        that departs from what it was commanded (its attitude only while `airborne(v)`)."""
        if fleet.t_s < self._next_check_s:
            return  # once per control period (the samples come at the control rate at most)
        self._next_check_s = fleet.t_s + self.period_s
        for v in participants:
            if v.lost or v.sysid in taken_out:
                continue
            prof = profiles[v.sysid]
            why = None
            if v.duplicate is not None:
                why = v.duplicate
            seen, n = self._hb_departures.get(v.sysid, (v.heartbeats, 0))
            if why is None and v.heartbeats != seen:
                foreign = not v.armed or not prof.in_mode(v, prof.control_mode)
                n = n + 1 if foreign else 0
                if n >= HEARTBEAT_PERSIST:
                    why = ("disarmed by another sender" if not v.armed
                           else f"mode {prof.mode_name(v)} set by another sender")
            self._hb_departures[v.sysid] = (v.heartbeats, n)
            w = watch.get(v.sysid)
            grounded = w is not None and not airborne(v)
            t_tgt = float(fleet.target_t_s[v.slot])
            if w is not None and t_tgt > self._tgt_checked.get(v.sysid, -math.inf):
                self._tgt_checked[v.sysid] = t_tgt
                w.observe_target(t_tgt, fleet.target_q_wxyz[v.slot])
            t_att = float(fleet.att_t_s[v.slot])
            if why is None and w is not None and t_att > self._att_checked.get(v.sysid, -math.inf):
                self._att_checked[v.sysid] = t_att
                err = w.observe(t_att, fleet.q_wxyz[v.slot])
                if grounded:
                    err = None
                # with a target echo, only when the vehicle's target is not ours either (not a disturbance)
                if err is not None and (not w.has_target or w.targets_foreign(t_att)):
                    why = (f"attitude {math.degrees(err):.0f} deg off the commanded for {w.persist_s:g} s"
                           + (", its attitude target not the GCS's" if w.has_target else ""))
            if grounded:
                w.grounded()
            if why is not None:
                take_out(v, why)
