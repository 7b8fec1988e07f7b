"""The web view of a running ground station: a snapshot builder, the server, and the page's commands.

`WebView.tick()` is the one hook in the GCS's event loop (swarm-gcs run, console, watch): `rate_hz` times a
second of wall time (20; 12 above 100 vehicles, where each snapshot costs more) it samples the event log and
the error history and, when a page waits for one (none open, or all still busy drawing the last: none built),
builds a snapshot and puts it in the server's latest-value slot, and it runs the commands the page sent (they were queued by the server thread; here they run on the GCS thread, the only one
that touches the station).  It never blocks: no lock, no socket, no wait.

Commands (only with the token printed at start; `watch` and `replay` have none):

    land   the formation's landing when a mission flies (as Ctrl-C), else every live vehicle's LAND mode
    hold   every live vehicle to its hold mode (ArduPilot LOITER, PX4 HOLD); a flying mission hands over
    rtl    every live vehicle to RTL; a flying mission hands over
"""
from __future__ import annotations

import secrets
import sys
from collections.abc import Callable

from gcs.profiles import profile_for
from gcs.tasks import ProcedureFailed, StepTimeout
from gcs.web.server import WebServer
from gcs.web.snapshot import Encoder, SnapshotBuilder

DEFAULT_RATE_HZ = 20.0
LARGE_FLEET = 100
LARGE_FLEET_RATE_HZ = 12.0  # above LARGE_FLEET vehicles: a snapshot costs ~1 ms to build and ~4 ms to send
MAX_ERRORS = 20


class WebView:
    def __init__(self, station, *, host: str = "127.0.0.1", port: int = 0,
                 mission: Callable[[], object] | None = None, kind: str = "live", commands: bool = True,
                 rate_hz: float = DEFAULT_RATE_HZ, token: str | None = None, wall_clock=None) -> None:
        self.st = station
        self._wall = wall_clock or station.wall  # what paces the snapshots (the station's wall clock)
        self._mission = mission or (lambda: None)
        self.builder = SnapshotBuilder(station, self._mission, kind=kind)
        self.token = (token or secrets.token_urlsafe(12)) if commands else None
        self.server = WebServer(host, port, encode=Encoder(), token=self.token, rate_hz=rate_hz)
        self.period_s = 1.0 / rate_hz
        self._next_wall = -1e18
        self._refused_seen = 0
        self._seq = 0
        self.snapshots = 0
        self.errors = 0
        self.last_error = ""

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
        """Never raises into the GCS loop: a failure of the view (a bug of ours) is counted, and after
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
        wall = self._wall()
        if wall >= self._next_wall:
            # in phase (20 Hz on average whatever the loop's turn rate), never bursting after a stall
            period = self.period_s if len(self.st.fleet.by_slot) <= LARGE_FLEET else max(
                self.period_s, 1.0 / LARGE_FLEET_RATE_HZ)
            due = self._next_wall + period
            self._next_wall = due if due > wall else wall + period
            self.builder.sample()
            if srv.wants_snapshot() or srv.slot.get()[1] is None:  # (the first: for a page still loading)
                srv.publish(self.builder.build())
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
