"""The web view of a running ground station: a snapshot builder, the server, and the page's commands.

`WebView.tick()` is the one hook in the GCS's event loop (swarm-gcs run, console, watch).  The view keeps its
own wall-clock schedule (`Pacer`): `rate_hz` periods a second (20; 15 above 100 vehicles, where each snapshot
costs the server more to send), phase-locked to the wall clock.  On the first loop turn of each period it
samples the event log and the error history; on the first turn of that period in which a page waits for a
snapshot (it has taken the last), it builds one and puts it in the server's latest-value slot: one snapshot per
period at most, whatever the loop's turn rate, and none built with no page open.  A period in which no turn comes
(a stalled loop) is skipped, never made up for by a burst.  It also runs the commands the page sent (queued by
the server thread; here they run on the GCS thread, the only one that touches the station).  It never blocks: no
lock, no socket, no wait.

Commands (only with the token printed at start; `watch` and `replay` have none):

    land   the formation's landing when a mission flies (as Ctrl-C), else every live vehicle's LAND mode
    hold   every live vehicle to its hold mode (ArduPilot LOITER, PX4 HOLD); a flying mission hands over
    rtl    every live vehicle to RTL; a flying mission hands over
"""
from __future__ import annotations

import math
import secrets
import sys
import time
from collections.abc import Callable

from gcs.profiles import profile_for
from gcs.tasks import ProcedureFailed, StepTimeout
from gcs.web.server import WebServer
from gcs.web.snapshot import Encoder, SnapshotBuilder

DEFAULT_RATE_HZ = 20.0
LARGE_FLEET = 100
LARGE_FLEET_RATE_HZ = 15.0  # above LARGE_FLEET vehicles: a snapshot costs ~1 ms to build and ~2 ms to send
MAX_ERRORS = 20


class Pacer:
    """One snapshot per period of wall time at most, from the first turn of the period a page wants one in.

    `turn(wall)` at every loop turn: True on the first turn of a new period (the periods are the wall clock's
    multiples of `period_s`, so the rate holds whatever the turns' rate or phase; after a stall the next turn
    starts one new period, not a burst of the ones missed).  `may_build()`: no snapshot built yet in this period;
    `built()` says one was."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self._next_s = -math.inf
        self._built = True

    def turn(self, wall_s: float) -> bool:
        if wall_s < self._next_s:
            return False
        self._next_s = (math.floor(wall_s / self.period_s) + 1.0) * self.period_s
        self._built = False
        return True

    def may_build(self) -> bool:
        return not self._built

    def built(self) -> None:
        self._built = True


class WebView:
    def __init__(self, station, *, host: str = "127.0.0.1", port: int = 0,
                 mission: Callable[[], object] | None = None, kind: str = "live", commands: bool = True,
                 rate_hz: float | None = None, token: str | None = None, wall_clock=None) -> None:
        self.st = station
        self._wall = wall_clock or station.wall  # what paces the snapshots (the station's wall clock)
        self._mission = mission or (lambda: None)
        self.builder = SnapshotBuilder(station, self._mission, kind=kind)
        self.token = (token or secrets.token_urlsafe(12)) if commands else None
        self.rate_hz = rate_hz  # None: DEFAULT_RATE_HZ, LARGE_FLEET_RATE_HZ above LARGE_FLEET vehicles
        self.server = WebServer(host, port, encode=Encoder(), token=self.token, rate_hz=rate_hz or DEFAULT_RATE_HZ)
        self.pacer = Pacer(1.0 / (rate_hz or DEFAULT_RATE_HZ))
        self._refused_seen = 0
        self._seq = 0
        self.snapshots = 0
        self.periods = 0  # periods the schedule ran in (a page that did not want a snapshot in one got none)
        self.errors = 0
        self.last_error = ""
        self.cpu_s = 0.0
        """The GCS thread's CPU seconds in sampling and building snapshots (its thread clock; bench_web)."""

    def start(self, out=None) -> "WebView":
        self.server.start()
        out = out or (lambda s: print(s, file=sys.stderr, flush=True))
        url = self.server.url
        if self.token is not None:
            out(f"swarm-gcs: web view {url} (read-only); with commands: {url}#token={self.token}")
        else:
            out(f"swarm-gcs: web view {url} (read-only)")
        return self

    def close(self) -> None:
        self.server.close()
        self.builder.close()

    # ---- the hook ----------------------------------------------------------------------------------
    def tick(self, *_args) -> None:
        """The hook at the end of each loop turn: the page's commands, then the schedule (`_when_due`).

        Never raises into the GCS loop: a failure of the view (a bug of ours) is counted, and after
        MAX_ERRORS the view stops building snapshots (the page then shows the last one); flying goes on."""
        if self.errors >= MAX_ERRORS:
            return
        try:
            self._tick()
        except Exception as exc:
            self.errors += 1
            self.last_error = f"{type(exc).__name__}: {exc}"
            if self.errors == MAX_ERRORS:
                print(f"swarm-gcs: web view stopped after {MAX_ERRORS} errors ({self.last_error})",
                      file=sys.stderr, flush=True)

    def _tick(self) -> None:
        srv = self.server
        while srv.commands:
            self._execute(srv.commands.popleft())
        refused = srv.counters["refused"]
        if refused != self._refused_seen:
            self.builder.event("refusal", f"web: {refused - self._refused_seen} command(s) refused (no token)")
            self._refused_seen = refused
        self._when_due()

    def _when_due(self) -> None:
        """The schedule: sample on the first turn of each period, build on the first turn of it a page wants a
        snapshot in (or none has been published yet, for a page still loading)."""
        srv = self.server
        pacer = self.pacer
        if self.rate_hz is None:
            large = len(self.st.fleet.by_slot) > LARGE_FLEET
            pacer.period_s = 1.0 / (LARGE_FLEET_RATE_HZ if large else DEFAULT_RATE_HZ)
        if pacer.turn(self._wall()):
            self.periods += 1
            c0 = time.thread_time()
            self.builder.sample()
            self.cpu_s += time.thread_time() - c0
        if pacer.may_build() and (srv.wants_snapshot() or srv.slot.get()[1] is None):
            pacer.built()
            c0 = time.thread_time()
            srv.publish(self.builder.build())
            self.cpu_s += time.thread_time() - c0
            self.snapshots += 1

    def busy(self) -> bool:
        """A command's procedure still runs (swarm-gcs run keeps polling for it after the mission ends)."""
        return any(self.st.tasks.running(("web", v.sysid)) for v in self.st.fleet.by_slot)

    # ---- commands (GCS thread) ---------------------------------------------------------------------
    def _execute(self, name: str) -> None:
        m = self._mission()
        running = m is not None and not m.finished
        if name == "land" and running:
            m.request_land()
            self.builder.event("command", "web: land: the mission lands (as Ctrl-C)")
            return
        if running and name in ("hold", "rtl"):
            m.hand_over(f"web: {name}: the vehicles are handed to their own {name.upper()} mode")
        self.builder.event("command", f"web: {name}: every live vehicle")
        for v in self.st.fleet.live():
            prof = profile_for(v, 1.0, 1.0)
            mode = {"land": prof.land_mode, "hold": prof.hold_mode, "rtl": "RTL"}[name]
            self._run(v, f"{name} ({mode})", prof.set_mode(self.st, v, mode))

    def _run(self, v, what: str, gen) -> None:
        def wrapped():
            try:
                yield from gen
            except (ProcedureFailed, StepTimeout) as exc:
                self.builder.event("refusal", f"vehicle {v.sysid}: {what} failed: {exc}")
                return
            self.builder.event("command", f"vehicle {v.sysid}: {what} ok")

        self.st.tasks.start(("web", v.sysid), wrapped(), self.st.fleet.t_s, self.st.wall())
