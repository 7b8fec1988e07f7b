"""What a tlog cannot hold, recorded beside it for the replay: the mission's phase, roles, formation slots and
errors, and its events (`flight.view.npz` next to `flight.tlog`, written by swarm-gcs run).

The tlog has every frame both ways, but the mission phase, the slot each follower was sent to and its formation
error live only in the ground station.  `ViewRecorder.tick()` (on the GCS thread, once per loop turn) samples
them 10 times a second of *fleet time* (no wall clock: the same run gives the same record) through the web
view's own `SnapshotBuilder`; `save()` writes them as plain arrays (no pickles).  The replay feeds the tlog
through a fresh `Fleet`, whose fleet time is the live one's (the same frames in the same order), so
`Sidecar.at(fleet_t_s)` finds the record of each keyframe: the latest at or before it, if at most `STALE_S` old.
"""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np

from gcs.web.snapshot import Snapshot, SnapshotBuilder

PERIOD_S = 0.1  # fleet seconds between two records
STALE_S = 1.0  # a record older than this at a keyframe is not shown (the mission had ended, or a gap)
MISSION_EVENTS = ("phase", "promotion", "refusal", "mission", "command")  # the fleet's own the replay remakes


def sidecar_path(tlog: Path) -> Path:
    return Path(tlog).with_name(Path(tlog).stem + ".view.npz")


class ViewRecorder:
    def __init__(self, station, mission) -> None:
        self.st = station
        self.builder = SnapshotBuilder(station, mission)
        self._mission = mission
        self._next_t = -math.inf
        self._events_seen = 0
        self.rows: list[tuple] = []
        self.events: list[tuple[float, float, str, str]] = []  # (fleet t, mission t, kind, text)

    def tick(self, *_args) -> None:
        t = self.st.fleet.t_s
        if t < self._next_t:
            return
        self._next_t = t + PERIOD_S
        m = self._mission()
        if m is None or m.plan is None:
            return
        self.builder.sample()
        snap = self.builder.build()
        for e in self.builder.events:
            if e[0] > self._events_seen and e[2] in MISSION_EVENTS:
                self.events.append((t, e[1], e[2], e[3]))
        self._events_seen = self.builder.events[-1][0] if self.builder.events else 0
        self.rows.append((snap.fleet_t_s, snap.t_s, snap.phase, snap.scenario, snap.leader, snap.sysid, snap.role,
                          snap.err_m, snap.slots_ned_m))

    def close(self) -> None:
        self.builder.close()

    def save_beside(self, tlog: Path) -> Path | None:
        return self.save(sidecar_path(tlog))

    def save(self, path: Path) -> Path | None:
        """Write the record (None when there is nothing: then an earlier flight's is removed, its tlog is gone)."""
        if not self.rows:
            Path(path).unlink(missing_ok=True)
            return None
        ids = sorted({s for r in self.rows for s in r[5]})
        col = {s: i for i, s in enumerate(ids)}
        k, n = len(self.rows), len(ids)
        m = max((0 if r[8] is None else len(r[8])) for r in self.rows)
        role = np.full((k, n), "", dtype="<U12")
        err = np.full((k, n), np.nan)
        slots = np.full((k, max(m, 1), 3), np.nan)
        for i, r in enumerate(self.rows):
            cols = [col[s] for s in r[5]]
            role[i, cols] = r[6]
            err[i, cols] = np.asarray(r[7], dtype=float)
            if r[8] is not None and len(r[8]):
                slots[i, :len(r[8])] = r[8]
        np.savez_compressed(
            path, fleet_t_s=np.array([r[0] for r in self.rows]), t_s=np.array([r[1] for r in self.rows]),
            phase=np.array([r[2] for r in self.rows], dtype=str), scenario=np.array(self.rows[-1][3]),
            leader=np.array([-1 if r[4] is None else r[4] for r in self.rows]), sysids=np.array(ids, dtype=int),
            role=role, err_m=err, slots_ned_m=slots, events=np.array(json.dumps(self.events)))
        return Path(path)


@dataclasses.dataclass
class Sidecar:
    fleet_t_s: np.ndarray
    t_s: np.ndarray
    phase: np.ndarray
    scenario: str
    leader: np.ndarray
    sysids: list[int]
    role: np.ndarray
    err_m: np.ndarray
    slots_ned_m: np.ndarray
    events: list

    def index(self, fleet_t_s: float) -> int | None:
        k = int(np.searchsorted(self.fleet_t_s, fleet_t_s + 1e-9, side="right")) - 1
        if k < 0 or fleet_t_s - self.fleet_t_s[k] > STALE_S:
            return None
        return k

    def hist_point(self, k: int) -> tuple[float, float, float] | None:
        """(mission t, worst follower's formation error, the leader's tracking error) of record k, if flying."""
        roles, err = self.role[k], self.err_m[k]
        fe = err[(roles == "follower") & np.isfinite(err)]
        le = err[(roles == "leader") & np.isfinite(err)]
        if not fe.size and not le.size:
            return None
        return (float(self.t_s[k]), float(fe.max()) if fe.size else math.nan, float(le[0]) if le.size else math.nan)

    def overlay(self, snap: Snapshot, k: int) -> None:
        """Record k's mission onto a replay snapshot (its vehicles in its own order)."""
        col = {s: i for i, s in enumerate(self.sysids)}
        idx = [col.get(s) for s in snap.sysid]
        snap.phase = str(self.phase[k])
        snap.scenario = self.scenario
        snap.t_s = float(self.t_s[k]) + (snap.fleet_t_s - float(self.fleet_t_s[k]))
        snap.leader = None if self.leader[k] < 0 else int(self.leader[k])
        snap.role = [str(self.role[k, i]) if i is not None else "" for i in idx]
        snap.err_m = [float(self.err_m[k, i]) if i is not None else math.nan for i in idx]
        sl = self.slots_ned_m[k]
        sl = sl[np.all(np.isfinite(sl), axis=1)]
        snap.slots_ned_m = sl if len(sl) else None


def load_sidecar(path: Path) -> Sidecar | None:
    """The sidecar, or None when there is none (a tlog from elsewhere) or it does not read."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return Sidecar(
                fleet_t_s=np.asarray(z["fleet_t_s"], dtype=float), t_s=np.asarray(z["t_s"], dtype=float),
                phase=z["phase"], scenario=str(z["scenario"]), leader=np.asarray(z["leader"], dtype=int),
                sysids=[int(s) for s in z["sysids"]], role=z["role"], err_m=np.asarray(z["err_m"], dtype=float),
                slots_ned_m=np.asarray(z["slots_ned_m"], dtype=float), events=json.loads(str(z["events"])))
    except (OSError, KeyError, ValueError, TypeError):
        return None
