"""Replay of a recorded flight (a .tlog: every frame with its 64-bit big-endian microsecond stamp) in the web view.

The tlog's frames are decoded by pymavlink (checksums checked) and fed, at their recorded instants, through the ground station's own
`gcs.fleet.Fleet` (discovery, clocks, the common NED frame, loss) and the same snapshot builder as a live view,
so a replay shows what the GCS saw.  Snapshots are taken every `KEYFRAME_S` of recorded time in one pass at
start; playing, pausing, the speed and the time slider then only pick which one the page gets.  The frames the
GCS sent (its own sysid) are ignored, except that they are counted.

When the tlog lies beside the `log.npz` that swarm-gcs run writes, the leader's recorded reference path is drawn
too; beside its `flight.view.npz` (gcs/web/sidecar.py), the mission as the live page showed it: the phase and
mission time, the roles, the formation slots, the errors (table and plot) and the mission's events.
"""
from __future__ import annotations

import bisect
import dataclasses
import math
import struct
import time
from collections import deque
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs.fleet import Fleet
from gcs.web import WebError
from gcs.web.server import WebServer
from gcs.web.sidecar import load_sidecar, sidecar_path
from gcs.web.snapshot import Encoder, Snapshot, SnapshotBuilder
from link.framing import frame_size_at

KEYFRAME_S = 0.1
SPEEDS = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0)
_STAMP = struct.Struct(">Q")


class ReplayError(WebError):
    """The tlog cannot be replayed (missing, empty, not a tlog); one line for users."""


def read_tlog(path: Path) -> tuple[list[tuple[float, object]], int]:
    """(unix seconds, decoded message) of every record of a tlog whose frame pymavlink decodes (checksum
    included), and how many bytes were skipped: anything else (a torn record, junk) is stepped over byte by
    byte until the next record that decodes."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise ReplayError(f"cannot read {path}: {exc.strerror or exc}") from None
    parser = mavlink.MAVLink(None)
    out: list[tuple[float, object]] = []
    i, n, bad = 0, len(data), 0
    while i + 10 <= n:
        size = frame_size_at(data, i + 8)  # after the 8-byte stamp; 0: no frame starts there
        m = None
        if size and i + 8 + size <= n:
            try:
                m = parser.decode(bytearray(data[i + 8:i + 8 + size]))
            except Exception:  # pymavlink raises MAVError, and struct or index errors on some garbage
                m = None
            if isinstance(m, mavlink.MAVLink_unknown):
                m = None  # an id this dialect lacks has no checksum to check: treated as junk
        if m is None:
            bad += 1
            i += 1  # resynchronise byte by byte
            continue
        out.append((_STAMP.unpack_from(data, i)[0] * 1e-6, m))
        i += 8 + size
    return out, bad + max(0, n - i)


class _ReplayStation:
    """What the snapshot builder reads of a station: the fleet, the (recorded) wall clock, message hooks."""

    def __init__(self, wall) -> None:
        self.wall = wall
        self.fleet = Fleet(wall_clock=wall)
        self.on_message: list = []
        self.newly_lost: list = []


@dataclasses.dataclass
class Recording:
    t_s: list[float]  # keyframe times, s from the first frame
    frames: list[Snapshot]
    end_s: float
    decoded: int
    bad: int
    gcs_frames: int
    mission: bool = False  # the sidecar was there: phase, slots, errors and the mission's events are shown


def load(path: Path, keyframe_s: float = KEYFRAME_S) -> Recording:
    records, bad = read_tlog(path)
    if not records:
        raise ReplayError(f"{path}: no MAVLink frame in it (not a tlog?)")
    t_first = records[0][0]
    now = [t_first]
    st = _ReplayStation(lambda: now[0])
    builder = SnapshotBuilder(st, kind="replay")
    ref = _reference_path(Path(path).with_name("log.npz"))
    side = load_sidecar(sidecar_path(path))
    pending = list(side.events) if side is not None else []
    last_k = [-1]

    def keyframe() -> Snapshot:
        k = side.index(st.fleet.t_s) if side is not None else None
        if k is not None:
            for j in range(last_k[0] + 1, k + 1):  # the records since the last keyframe: error history
                point = side.hist_point(j)
                if point is not None:
                    builder._push_hist(point)
            last_k[0] = max(last_k[0], k)
        while pending and pending[0][0] <= st.fleet.t_s:
            _, t_mission, kind, text = pending.pop(0)
            builder.event(kind, text, t_mission)
        snap = builder.build()
        if ref is not None:
            snap.ref_path_ne_m, snap.ref_version = ref, 1
        snap.phase = "replay"
        if k is not None:
            side.overlay(snap, k)
        return snap

    times: list[float] = []
    frames: list[Snapshot] = []
    decoded = gcs = 0
    next_t = 0.0
    for t_unix, m in records:
        now[0] = max(now[0], t_unix)
        decoded += 1
        if st.fleet.handle(m) is None and m.get_srcSystem() == st.fleet.gcs_sysid:
            gcs += 1
        for cb in st.on_message:
            cb(m)
        st.fleet.check_lost()
        while now[0] - t_first >= next_t:
            times.append(next_t)
            frames.append(keyframe())
            next_t += keyframe_s
    end = now[0] - t_first
    if not times or times[-1] < end:
        times.append(end)
        frames.append(keyframe())
    return Recording(times, frames, end, decoded, bad, gcs, mission=side is not None)


def _reference_path(npz: Path) -> np.ndarray | None:
    try:
        with np.load(npz) as z:
            ref = np.asarray(z["leader_ref_ned_m"], dtype=float)
    except (OSError, KeyError, ValueError):
        return None
    if ref.ndim != 2 or ref.shape[1] != 3 or not len(ref):
        return None
    step = max(1, len(ref) // 400)
    ref = ref[::step, :2]
    return ref[np.all(np.isfinite(ref), axis=1)]


class Player:
    """Play, pause, speed and seek over a recording; `tick()` (its own thread's loop) publishes the frame due."""

    def __init__(self, rec: Recording, server: WebServer, *, wall=time.monotonic, speed: float = 1.0,
                 playing: bool = False) -> None:
        self.rec = rec
        self.server = server
        self._wall = wall
        self.t_s = 0.0
        self.speed = speed
        self.playing = playing
        self._controls: deque = deque(maxlen=64)
        self._last_wall = wall()
        self.seek = 0  # generation: a client that sees it change starts afresh (trails, history, events)
        self._last_published: tuple | None = None
        server.on_control = self._controls.append  # server thread -> this loop

    def _apply(self, msg: dict) -> None:
        action = msg.get("action")
        if action == "play":
            if self.t_s >= self.rec.end_s:
                self.t_s = 0.0
                self.seek += 1
            self.playing = True
        elif action == "pause":
            self.playing = False
        elif action == "speed":
            v = float(msg["value"])
            if not (math.isfinite(v) and 0.01 <= v <= 1000.0):
                return
            self.speed = v
        elif action == "seek":
            v = float(msg["t_s"])
            if math.isfinite(v):
                self.t_s = min(max(v, 0.0), self.rec.end_s)
                self.seek += 1

    def tick(self) -> None:
        while self._controls:
            try:
                self._apply(self._controls.popleft())
            except (KeyError, TypeError, ValueError):
                self.server.counters["bad_messages"] += 1
        wall = self._wall()
        if self.playing:
            self.t_s = min(self.rec.end_s, self.t_s + (wall - self._last_wall) * self.speed)
            if self.t_s >= self.rec.end_s:
                self.playing = False
        self._last_wall = wall
        i = max(0, bisect.bisect_right(self.rec.t_s, self.t_s + 1e-9) - 1)
        key = (i, self.playing, self.speed, self.seek, round(self.t_s, 2))
        if key == self._last_published:
            return
        self._last_published = key
        extra = {"t_s": self.t_s, "end_s": self.rec.end_s, "playing": self.playing, "speed": self.speed,
                 "seek": self.seek}
        self.server.publish(dataclasses.replace(self.rec.frames[i], extra=extra))


def make_server(host: str, port: int, rate_hz: float = 20.0) -> WebServer:
    return WebServer(host, port, encode=Encoder(), token=None, rate_hz=rate_hz)
