"""Snapshots of the ground station for the web view: read-only, taken on the GCS thread, encoded elsewhere.

`SnapshotBuilder.build()` copies what the page shows out of the station (fleet arrays, vehicle fields) and the
mission (phase, roles, errors, slots, reference path) into a `Snapshot` that nothing else references, so the
server thread can encode it while the GCS goes on flying.  The copy is columnar (about 2 microseconds per
vehicle); the encoding (`Encoder`, one binary WebSocket message: a small JSON head and typed-array columns)
runs on the server thread.

The wire format (little-endian), one message per snapshot:

    uint32 L | L bytes of UTF-8 JSON (the head) | zero padding to a multiple of 4 |
    int32[3N] north, east, down of the N vehicles, mm (column after column; MISSING_MM where unknown) |
    float32[5N] yaw deg, battery %, link age s, message rate /s, error m (NaN where unknown) |
    int32[3M] the M formation slots (north, east, down mm, row after row)

The head carries N and M, the mission's scalars, the events new to that client, and what changes seldom only
when it changed for that client: the vehicles' discrete columns (sysid, autopilot, mode, armed, role, lost) as
`v`, the reference path, the error history (whole the first time, then the points it lacks).

Frames and units: positions are the fleet's common NED frame, metres; yaw is degrees from north, clockwise
(NED heading); times are seconds of mission time once a mission flies (fleet time before, and in `watch`).
"""
from __future__ import annotations

import dataclasses
import json
import math
import struct
from collections import deque
from collections.abc import Callable

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs.events import EventKind
from gcs.fleet import autopilot_name
from gcs.profiles import profile_for
from model.geometry import heading_to_ned
from scenarios.outputs import json_clean

ERROR_HISTORY_MAX = 4000
EVENTS_SENT = 60
REF_PATH_POINTS = 240
RATE_WINDOW_S = 1.0
_WEB_KIND = {EventKind.PROMOTED: "promotion", EventKind.FAILED: "refusal", EventKind.PHASE: "phase"}
"""The page's kind (its colour) of a mission event; every other kind is "mission"."""
SEVERITY_NAMES = ("EMERGENCY", "ALERT", "CRITICAL", "ERROR", "WARNING", "NOTICE", "INFO", "DEBUG")
STATUSTEXT_KEPT = 200  # between two builds (no page open: nothing is built)
MISSING_MM = -2 ** 31  # an int32 position the page shows as unknown
MAX_MM = 2 ** 31 - 1
FLOAT_COLUMNS = ("yaw_deg", "battery_pct", "link_age_s", "rate_hz", "err_m")
_U32 = struct.Struct("<I")


@dataclasses.dataclass
class Snapshot:
    kind: str  # "live" | "watch" | "replay"
    t_s: float  # the time shown: mission time once flying, else fleet time
    fleet_t_s: float
    phase: str
    scenario: str
    leader: int | None
    sysid: list[int]
    pos_ned_m: np.ndarray  # (N, 3)
    yaw_deg: np.ndarray  # (N,)
    autopilot: list[str]
    mode: list[str]
    armed: list[bool]
    battery_pct: list[float]
    link_age_s: np.ndarray
    rate_hz: list[float]
    err_m: list[float]  # the leader's tracking error, a follower's formation error
    role: list[str]
    lost: list[bool]
    slots_ned_m: np.ndarray | None  # (M, 3) where the followers should be
    ref_version: int
    ref_path_ne_m: np.ndarray | None  # (K, 2) the leader's reference path
    obstacles: list[tuple[float, float, float]]  # (north, east, radius) m
    events: tuple  # (id, t_s, kind, text) the latest EVENTS_SENT
    hist: list  # (t_s, formation error max m, leader error m), append-only
    hist_len: int
    extra: dict = dataclasses.field(default_factory=dict)  # replay: t_s, end_s, playing, speed, seek


def yaw_deg_of(q_wxyz: np.ndarray) -> np.ndarray:
    """NED heading (deg, clockwise from north) of (N, 4) quaternions body -> NED; NaN where unknown."""
    w, x, y, z = q_wxyz[:, 0], q_wxyz[:, 1], q_wxyz[:, 2], q_wxyz[:, 3]
    return np.degrees(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


def _obstacles(spec) -> list[tuple[float, float, float]]:
    """(north, east, radius) of the scenario's obstacles, when its spec has any (duck-typed: a sequence of
    objects or mappings with a centre/position in NED and a radius)."""
    out = []
    for ob in getattr(spec, "obstacles", None) or ():
        get = ob.get if isinstance(ob, dict) else (lambda k, d=None, ob=ob: getattr(ob, k, d))
        c = next((get(k) for k in ("center_ned_m", "centre_ned_m", "pos_ned_m", "center") if get(k) is not None),
                 None)
        r = next((get(k) for k in ("radius_m", "radius") if get(k) is not None), None)
        try:
            out.append((float(c[0]), float(c[1]), float(r)))
        except (TypeError, ValueError, IndexError):
            continue
    return out


class SnapshotBuilder:
    """Builds snapshots of one station and (optionally) the mission it flies.

    mission: a callable returning the current Mission or None (the console replaces its mission).  The
    builder listens to STATUSTEXT through `station.on_message` (one id comparison per message) and notices
    losses itself, so `watch` (no mission) has an event log too.
    """

    def __init__(self, station, mission: Callable[[], object] | None = None, *, kind: str = "live") -> None:
        self.st = station
        self._mission = mission or (lambda: None)
        self.kind = kind
        self.events: deque = deque(maxlen=500)
        self._event_id = 0
        self._mission_seen: tuple[int, int] | None = None  # (id(mission), events consumed)
        self._lost: dict[int, bool] = {}
        self._rate_w0 = np.zeros(0)  # by slot: the wall time and frame count its rate window started at
        self._rate_f0 = np.zeros(0)
        self._rate = np.zeros(0)
        self._hist: list = []
        self._ref: tuple[object, int, np.ndarray | None] = (None, 0, None)
        self._mode_names: dict[tuple[int, int], str] = {}
        self._statustext: deque = deque(maxlen=STATUSTEXT_KEPT)
        self._autopilots: dict[int, str] = {}
        self._obstacles: tuple[object, list] = (None, [])
        station.on_message.append(self._on_message)

    def close(self) -> None:
        if self._on_message in self.st.on_message:
            self.st.on_message.remove(self._on_message)

    # ---- event log ---------------------------------------------------------------------------------
    def event(self, kind: str, text: str, t_s: float | None = None) -> None:
        self._event_id += 1
        self.events.append((self._event_id, self._now() if t_s is None else t_s, kind, text))

    def _on_message(self, m) -> None:
        if m.get_msgId() == mavlink.MAVLINK_MSG_ID_STATUSTEXT:
            self._statustext.append((m.get_srcSystem(), m.severity, m.text))

    def _now(self) -> float:
        m = self._mission()
        t0 = getattr(m, "t0_s", math.nan)
        return self.st.fleet.t_s - t0 if m is not None and math.isfinite(t0) else self.st.fleet.t_s

    def _collect_events(self, mission) -> None:
        for sid, severity, text in self._statustext:
            text = text.rstrip("\x00") if isinstance(text, str) else str(text)
            sev = SEVERITY_NAMES[severity] if 0 <= severity < len(SEVERITY_NAMES) else str(severity)
            kind = "failsafe" if severity <= mavlink.MAV_SEVERITY_WARNING or "failsafe" in text.lower() else "status"
            self.event(kind, f"vehicle {sid} {sev}: {text}")
        self._statustext.clear()
        for v in self.st.fleet.by_slot:
            was = self._lost.get(v.sysid, False)
            if v.lost != was:
                self._lost[v.sysid] = v.lost
                self.event("loss" if v.lost else "found",
                           f"vehicle {v.sysid} LOST" if v.lost else f"vehicle {v.sysid} heard again")
        if mission is None:
            return
        key = id(mission)
        if self._mission_seen is None or self._mission_seen[0] != key:
            self._mission_seen = (key, 0)
        done = self._mission_seen[1]
        evs = mission.events
        for e in evs[done:]:
            if e.kind is EventKind.LOST:
                continue  # the builder's own loss event says it
            self.event(_WEB_KIND.get(e.kind, "mission"), e.text, e.t_s)
        self._mission_seen = (key, len(evs))

    # ---- the snapshot ------------------------------------------------------------------------------
    def sample(self) -> None:
        """What must not wait for a page (the view calls it at its rate whether a snapshot is built or not): the
        event log, and a point of the error history."""
        mission = self._mission()
        self._collect_events(mission)
        if mission is not None and mission.phase.value == "fly" and mission.plan is not None:
            form_err = mission.form_err_m
            fe = [form_err.get(f.sysid, math.nan) for f in mission.followers]
            fe = [e for e in fe if math.isfinite(e)]
            self._push_hist((self._now(), max(fe) if fe else math.nan, mission.lead_err_m))

    def build(self, extra: dict | None = None) -> Snapshot:
        st = self.st
        fleet = st.fleet
        mission = self._mission()
        self._collect_events(mission)
        vs = fleet.by_slot
        n = len(vs)
        pos = fleet.pos_ned_m[:n].copy()
        yaw = yaw_deg_of(fleet.q_wxyz[:n])
        # one pass over the vehicles' own fields, the rest on arrays by slot (by_slot only grows)
        cols = [(v.sysid, v.autopilot, v.custom_mode, v.armed, v.battery_remaining_pct, v.lost, v.last_seen_t_s,
                 v.frames) for v in vs]
        sysid, autopilot, custom, armed, battery, lost, last_seen, frames = (
            map(list, zip(*cols)) if n else ([] for _ in range(8)))
        rates = self._rates(st.wall(), np.array(frames, dtype=float), np.array(lost, dtype=bool))
        names = self._mode_names
        modes = [names.get(key) or self._mode_name(v, key) for v, key in zip(vs, zip(autopilot, custom))]
        leader = None
        roles = [""] * n
        errs = [math.nan] * n
        slots = None
        phase = "watch" if self.kind == "watch" else "idle"
        scenario = ""
        t_show = fleet.t_s
        if mission is not None:
            phase = mission.phase_label()
            scenario = mission.spec.name
            t_show = self._now()
            if mission.leader is not None:
                leader = mission.leader.sysid
            part = {v.sysid for v in mission.participants}
            fol = {f.sysid for f in mission.followers}
            fly = mission.phase.value == "fly"
            form_err, dropped = mission.form_err_m, mission.dropped
            for i, sid in enumerate(sysid):
                if sid == leader:
                    roles[i] = "leader"
                    errs[i] = mission.lead_err_m if fly else math.nan
                elif sid in fol:
                    roles[i] = "follower"
                    errs[i] = form_err.get(sid, math.nan) if fly else math.nan
                elif sid in dropped:
                    roles[i] = "dropped"
                elif sid in part:
                    roles[i] = "participant"
            if fly and mission.plan is not None:
                slots = self._slots(mission, t_show)
            self._update_ref(mission)
            if self._obstacles[0] is not mission.spec:
                self._obstacles = (mission.spec, _obstacles(mission.spec))
        return Snapshot(
            kind=self.kind, t_s=t_show, fleet_t_s=fleet.t_s, phase=phase, scenario=scenario, leader=leader,
            sysid=sysid, pos_ned_m=pos, yaw_deg=yaw, autopilot=[self._autopilot(a) for a in autopilot], mode=modes,
            armed=armed, battery_pct=battery, link_age_s=fleet.t_s - np.array(last_seen, dtype=float),
            rate_hz=rates, err_m=errs, role=roles, lost=lost, slots_ned_m=slots, ref_version=self._ref[1],
            ref_path_ne_m=self._ref[2], obstacles=self._obstacles[1], events=tuple(self.events)[-EVENTS_SENT:],
            hist=self._hist, hist_len=len(self._hist), extra=dict(extra or {}))

    def _rates(self, wall: float, frames: np.ndarray, lost: np.ndarray) -> np.ndarray:
        """Each vehicle's frames per second of wall time, over windows of at least RATE_WINDOW_S (NaN until its
        first window ends; 0 when lost), by slot."""
        n = len(frames)
        if len(self._rate_w0) < n:  # new vehicles: their first window starts now
            grow = n - len(self._rate_w0)
            self._rate_w0 = np.concatenate((self._rate_w0, np.full(grow, wall)))
            self._rate_f0 = np.concatenate((self._rate_f0, frames[-grow:]))
            self._rate = np.concatenate((self._rate, np.full(grow, math.nan)))
        dt = wall - self._rate_w0
        due = dt >= RATE_WINDOW_S
        if due.any():
            self._rate[due] = (frames[due] - self._rate_f0[due]) / dt[due]
            self._rate_w0[due] = wall
            self._rate_f0[due] = frames[due]
        return np.where(lost, 0.0, self._rate)

    def _mode_name(self, v, key: tuple[int, int]) -> str:
        name = self._mode_names[key] = profile_for(v, 1.0, 1.0).mode_name(v)
        return name

    def _autopilot(self, code: int) -> str:
        name = self._autopilots.get(code)
        if name is None:
            name = self._autopilots[code] = autopilot_name(code)
        return name

    def _push_hist(self, point: tuple) -> None:
        if self._hist and point[0] <= self._hist[-1][0]:
            return
        if len(self._hist) >= ERROR_HISTORY_MAX:
            self._hist = self._hist[::2]  # a new list: snapshots already taken keep theirs
        self._hist.append(point)

    def _slots(self, mission, tm: float) -> np.ndarray | None:
        lead = mission.leader
        if lead is None or not mission.followers:
            return None
        try:
            ref = mission.formation.slot_ref(tm)
            yaw = mission.formation.leader_sample(tm)[3]
        except (AttributeError, TypeError, ValueError):
            return None
        rows = [mission.formation.rows.get(f.sysid) for f in mission.followers]
        rows = [r for r in rows if r is not None and r < len(ref.offset_frd_m)]
        off = np.asarray(ref.offset_frd_m)[rows]
        return self.st.fleet.pos_ned_m[lead.slot] + heading_to_ned(yaw, off)

    def _update_ref(self, mission) -> None:
        traj = mission.trajectory
        key = (id(traj), mission.shift_ned_m.tobytes()) if traj is not None else None
        if key == self._ref[0]:
            return
        path = None
        if traj is not None:
            t = np.linspace(traj.t0_s, traj.t_end_s, REF_PATH_POINTS)
            p = traj.sample_many(t)["pos_ned_m"] + mission.shift_ned_m
            path = p[:, :2].copy()
        self._ref = (key, self._ref[1] + 1, path)


def _numbers(a, nd: int) -> str:
    """A JSON array of floats rounded to nd decimals, non-finite as null (numpy does the rounding and listing)."""
    text = json.dumps(np.round(np.asarray(a, dtype=float), nd).tolist())
    return text.replace("-Infinity", "null").replace("Infinity", "null").replace("NaN", "null")


def _mm(a) -> np.ndarray:
    """Metres -> int32 millimetres (exact to the mm on the page), MISSING_MM where not finite or out of range."""
    a = np.asarray(a, dtype=float) * 1000.0
    ok = np.isfinite(a) & (np.abs(a) < MAX_MM)
    return np.where(ok, np.round(np.where(ok, a, 0.0)), MISSING_MM).astype("<i4")


class Encoder:
    """Snapshot -> one binary message for one client (server thread only; the format: the module's docstring).

    What every client gets is encoded once per snapshot; per client, `client` (its own dict) remembers what it
    already has, so the discrete columns, the reference path, the error history and the event log go only when
    new to it: the columns when they changed, the path when its version changed, the history once (and after a
    replay's seek or a thinning), then the points newer than its last, the events newer than its last.
    """

    def __init__(self) -> None:
        self._base: tuple[object, str, str, bytes] = (None, "", "", b"")
        self._cols: tuple[tuple | None, str] = (None, "")
        self._ref: tuple[int, str] = (-1, "null")
        self._events: dict[int, str] = {}

    def __call__(self, snap: Snapshot, client: dict) -> bytes:
        if self._base[0] is not snap:
            self._base = (snap, *self._encode_base(snap))
        _, head, cols, body = self._base
        parts = [head]
        seek = snap.extra.get("seek", 0)
        if client.get("seek", 0) != seek:
            client.clear()
            client["seek"] = seek
        if client.get("cols") != cols:
            client["cols"] = cols
            parts.append(',"v":' + cols)
        last = client.get("event", 0)
        new = [e for e in snap.events if e[0] > last]
        if new:
            client["event"] = new[-1][0]
        parts.append(',"events":[' + ",".join(self._event(e) for e in new) + "]")
        if client.get("ref") != snap.ref_version:
            client["ref"] = snap.ref_version
            if self._ref[0] != snap.ref_version:
                p = snap.ref_path_ne_m
                self._ref = (snap.ref_version, "null" if p is None else _numbers(p, 3))
            parts.append(',"ref_path":' + self._ref[1])
        have = client.get("hist_len", -1)
        if client.get("hist_id") != id(snap.hist) or have > snap.hist_len:  # new to it, or thinned since
            parts.append(',"hist":' + _numbers(np.array(snap.hist[:snap.hist_len], dtype=float).reshape(-1, 3), 4))
        elif snap.hist_len > have:  # every point since its last (it may have skipped snapshots)
            parts.append(',"hist_add":' + _numbers(np.array(snap.hist[have:snap.hist_len], dtype=float)
                                                   .reshape(-1, 3), 4))
        client["hist_id"], client["hist_len"] = id(snap.hist), snap.hist_len
        parts.append("}")
        text = "".join(parts).encode()
        pad = -(4 + len(text)) % 4
        return b"".join((_U32.pack(len(text)), text, b" " * pad, body))

    def _event(self, e: tuple) -> str:
        text = self._events.get(e[0])
        if text is None:
            if len(self._events) > 2000:
                self._events.clear()
            text = self._events[e[0]] = json.dumps([e[0], json_clean(e[1]), e[2], e[3]])
        return text

    def _encode_base(self, snap: Snapshot) -> tuple[str, str, bytes]:
        n = len(snap.sysid)
        slots = np.zeros((0, 3)) if snap.slots_ned_m is None else np.asarray(snap.slots_ned_m, dtype=float)
        head = json.dumps(json_clean({
            "type": "snapshot", "kind": snap.kind, "t_s": snap.t_s, "fleet_t_s": snap.fleet_t_s,
            "phase": snap.phase, "scenario": snap.scenario, "leader": snap.leader, "n": n,
            "m": None if snap.slots_ned_m is None else len(slots),
            "obstacles": [list(o) for o in snap.obstacles],
            "extra": snap.extra,
            "ref_version": snap.ref_version}), separators=(",", ":"))[:-1]
        key = (snap.sysid, snap.autopilot, snap.mode, snap.armed, snap.role, snap.lost)
        if key != self._cols[0]:  # seldom: comparing the lists costs a tenth of encoding them
            self._cols = (key, json.dumps(dict(zip(("sysid", "autopilot", "mode", "armed", "role", "lost"), key)),
                                          separators=(",", ":")))
        cols = self._cols[1]
        pos = np.asarray(snap.pos_ned_m, dtype=float).reshape(n, 3)
        floats = np.array([np.asarray(getattr(snap, c), dtype=float).reshape(n) for c in FLOAT_COLUMNS],
                          dtype="<f4")
        body = b"".join((_mm(pos.T).tobytes(), floats.tobytes(), _mm(slots.reshape(-1, 3)).tobytes()))
        return head, cols, body
