"""How a mission reads to a user: the flight's stage (`phase_label`) and the one-line status (`status_line`)."""
from __future__ import annotations

from typing import TYPE_CHECKING

from gcs.phase import Phase

if TYPE_CHECKING:
    from gcs.mission import Mission


def phase_label(m: "Mission") -> str:
    """The phase, and in flight the plan's stage: take-off, spread, form-up, path, hold, land."""
    p = m.formation.plan
    if m.phase != Phase.FLY or p is None:
        return m.phase.value
    tm = m.mission_time()
    if m.landing_requested:
        return "land (requested)"
    if tm < 0:
        return "take-off"
    if tm < p.t_spread_start_s:
        return "take-off"
    if tm < p.t_spread_end_s:
        return "spread"
    if tm < p.t_path_start_s:
        return "form-up"
    if tm < p.t_path_end_s:
        return "path"
    if tm < p.t_land_start_s:
        return "hold"
    return "land"


def status_line(m: "Mission") -> str:
    """Stage, mission time, the leader's and followers' errors (or what a procedure waits on), losses."""
    st = m.st
    parts = [f"{phase_label(m):<9}", f"t={m.mission_time():6.1f}s"]
    if m.phase == Phase.FLY:
        fm, cmd = m.formation, m.commander
        if fm.leader is not None:
            parts.append(f"leader {fm.leader.sysid} err {cmd.lead_err_m * 100:5.1f}cm")
        live = {f.sysid for f in fm.followers}
        errs = sorted((sid, e) for sid, e in cmd.form_err_m.items() if sid in live)
        if len(errs) > 8:
            worst = max(errs, key=lambda x: x[1])
            parts.append(f"formation cm worst {worst[0]}:{worst[1] * 100:.1f} of {len(errs)}")
        elif errs:
            parts.append("formation cm " + " ".join(f"{sid}:{e * 100:.1f}" for sid, e in errs))
    elif m.phase in (Phase.SETUP, Phase.ENGAGE, Phase.DISARM):
        waiting = [st.tasks.waiting_on(v.sysid) for v in m.participants]
        w = next((x for x in waiting if x), None)
        if w:
            parts.append(w)
    elif m.phase == Phase.WAIT:
        parts.append(f"{len(st.fleet.live())}/{m.spec.n_vehicles} vehicles")
    if m.lost_ever:
        parts.append("lost " + ",".join(map(str, m.lost_ever)))
    if m.taken_out:
        parts.append("interference " + ",".join(map(str, m.taken_out)))
    dup = [v.sysid for v in st.fleet.by_slot if v.duplicate]
    if dup:
        parts.append("DUPLICATE sysid " + ",".join(map(str, dup)))
    return "  ".join(parts)
