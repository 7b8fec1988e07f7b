"""The ground station's event loop: link + fleet + procedures + its own HEARTBEAT, for any number of vehicles.

`Station.poll()` is one turn of the loop: read the datagrams that have arrived (at most `TURN_MAX_DATAGRAMS`),
update the fleet, send the GCS HEARTBEAT when due (1 Hz of fleet time, and at least 1 Hz of wall time), declare
silent vehicles lost, and advance the per-vehicle procedures.  It returns the slots whose fresh position arrived, for the controller to
command at once.  `wait(timeout)` sleeps until a datagram arrives (selectors on the transports' descriptors).
"""
from __future__ import annotations

import math
import selectors
import time
from collections.abc import Callable

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs import quality
from gcs.fleet import Fleet, Vehicle
from gcs.link import GcsLink
from gcs.tasks import ProcedureFailed, TaskRunner, Wait
from link.impair import RateClock

TURN_MAX_DATAGRAMS = 256
"""The most datagrams one turn of the loop (`Station.poll`) reads: a turn is bounded in work, so at any fleet size
the control, the commands and the web view get their turn at a steady rate (at N = 250, draining up to 4,096
datagrams, the loop turned 1.5-1.9 times a second); the rest waits in the socket for the next turn, which comes
at once (`GcsLink.backlog`)."""

DRAIN_MAX_TURNS = 8
"""The most turns (`Station.poll`) `swarm-gcs run` reads before it commands: a ground station behind its socket
(a host that starves it, a burst) commands once from the latest samples of the backlog, not once per turn of
256 datagrams from samples already superseded in its socket (the commander's work per turn is much the same
for one vehicle-update per vehicle or ten: colocated-20 over UDP at load 7 ran 13-14 turns a second of 20
vehicles each, 0.1-0.27 s behind).  With nothing waiting a turn is read and commanded as before."""

REFUSAL_ECHOES = 3
"""PARAM_SETs answered by the old value before the set is taken for refused (`Station.param_set`): under 40 % loss
with 1 % duplication and 5 % reordering one old value (a duplicated, reordered or late answer) failed a set-up in
the harness ("refused GUID_OPTIONS=8 (echoed 0)"); a firmware that refuses echoes the old value to every set."""

RESULT_NAMES = {
    mavlink.MAV_RESULT_ACCEPTED: "ACCEPTED",
    mavlink.MAV_RESULT_TEMPORARILY_REJECTED: "TEMPORARILY_REJECTED",
    mavlink.MAV_RESULT_DENIED: "DENIED",
    mavlink.MAV_RESULT_UNSUPPORTED: "UNSUPPORTED",
    mavlink.MAV_RESULT_FAILED: "FAILED",
    mavlink.MAV_RESULT_IN_PROGRESS: "IN_PROGRESS",
}


class Station:
    def __init__(
        self,
        link: GcsLink,
        *,
        lost_timeout_s: float = 1.5,
        wall_timeout_s: float = 5.0,
        heartbeat_period_s: float | None = 1.0,  # None: send no HEARTBEAT (swarm-gcs watch)
        wall_clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.link = link
        self.mav = link.mav
        self._wall = wall_clock
        self.fleet = Fleet(gcs_sysid=link.sysid, lost_timeout_s=lost_timeout_s, wall_timeout_s=wall_timeout_s,
                           wall_clock=wall_clock)
        # an impaired link (--link-impair) delays in the vehicles' time, at whatever speedup they run
        link.impair_clock(RateClock(wall_clock, self.fleet.speedup))
        self.tasks = TaskRunner()
        self.heartbeat_period_s = heartbeat_period_s
        self._hb_t_s = -math.inf
        self._hb_wall_s = -math.inf
        self._confirmation: dict[tuple[int, int], int] = {}
        self._selector: selectors.BaseSelector | None = None
        self.on_message: list[Callable[[mavlink.MAVLink_message], None]] = []
        self.newly_lost: list[Vehicle] = []
        self.turn_max_datagrams = TURN_MAX_DATAGRAMS
        self.accepted = 0
        """Frames the fleet accepted: with `dropped()`, every frame the link decoded (`accounting`)."""
        self.uplink_loss: dict[int, quality.SeqLoss] = {}
        """Each vehicle's uplink loss from its sequence numbers (gcs.quality): the HEARTBEAT rate and the
        procedures' patience follow the worst live one."""
        self.round_trips: dict[int, quality.RoundTrip] = {}
        """Each vehicle's request -> answer round trip (gcs.quality.RoundTrip), from its procedures' exchanges."""

    # ---- the loop --------------------------------------------------------------------------------
    def link_loss(self) -> float:
        """The worst uplink loss rate among the live vehicles (0 on a perfect link)."""
        live = self.fleet.vehicles
        return max((q.loss for sid, q in self.uplink_loss.items() if sid in live and not live[sid].lost),
                   default=0.0)

    def wall(self) -> float:
        return self._wall()

    def poll(self) -> list[int]:
        fleet = self.fleet
        link = self.link
        for m, ch, addr in link.receive(self.turn_max_datagrams):
            if link.is_duplicate(m, ch, addr):
                continue
            v = fleet.handle(m, (ch.index, addr))
            if v is None:
                continue  # ignored, or dropped by the fleet's trust checks: nobody else sees it
            self.accepted += 1
            link.delivered(m, ch, addr)
            if m.get_srcComponent() == v.compid:
                q = self.uplink_loss.get(v.sysid)
                if q is None:
                    q = self.uplink_loss[v.sysid] = quality.SeqLoss()
                q.observe(m.get_seq())
            route = self.link.routes.get(v.sysid)
            if route is None or (route[0].index, route[1]) != v.source:
                self.link.bind(v.sysid, *v.source)
            for cb in self.on_message:
                cb(m)
        wall = self._wall()
        loss = self.link_loss()
        self.tasks.patience = quality.patience(loss)
        self.tasks.loss = loss
        hb = None if self.heartbeat_period_s is None else quality.heartbeat_period_s(self.heartbeat_period_s, loss)
        if hb is not None and (fleet.t_s - self._hb_t_s >= hb or wall - self._hb_wall_s >= hb):
            self.send_heartbeat()
            self._hb_t_s, self._hb_wall_s = fleet.t_s, wall
        if self.heartbeat_period_s is not None:  # (listen-only, swarm-gcs watch, sends no TIMESYNC either)
            for sysid, ts1 in fleet.timesync_requests():  # independent clocks: aligned by TIMESYNC (gcs.fleet)
                self.link.send(self.mav.timesync_encode(0, ts1), sysid)
        for sysid in self.link.take_lost():
            fleet.mark_lost(sysid, "its liveliness token went")
        self.newly_lost = fleet.check_lost()
        self.tasks.step(fleet.t_s, wall)
        return fleet.take_fresh()

    def drain(self, max_turns: int | None = None, between: Callable[[], None] | None = None) -> list[int]:
        """Turns of the loop (`poll`) until everything that had arrived is read (a turn reads at most
        `turn_max_datagrams`), or `max_turns` of them; the fresh slots of them all, each once (first come
        first), and `newly_lost` of them all.  `between()`, if given, runs between two turns (the web view's
        turn: a drain does not starve it).  For a ground station that has fallen behind its socket
        (`DRAIN_MAX_TURNS`), and for tests and benchmarks that deliver a burst."""
        fresh = self.poll()
        lost = self.newly_lost
        turns = 1
        while self.link.backlog and (max_turns is None or turns < max_turns):
            if between is not None:
                between()
            more = self.poll()
            turns += 1
            if more:
                fresh += more
            if self.newly_lost:
                lost = lost + self.newly_lost
        self.newly_lost = lost
        return list(dict.fromkeys(fresh)) if turns > 1 else fresh

    def dropped(self) -> dict[str, int]:
        """Drops by reason: duplicates and the decoders' faults (link: datagrams dropped whole, bad frames of a
        stream; `gcs.link.DATAGRAM_FAULTS`), and the fleet's trust and content checks (frames)."""
        c = self.link.counters
        return {"duplicate": 0} | c.refused.nonzero() | c.dropped.nonzero() | self.fleet.dropped

    def accounting(self) -> dict[str, int]:
        """Where every datagram and every frame went: `datagrams` = `clean_datagrams` + the link's faults (on
        datagram channels), `frames` (decoded from clean datagrams and streams) = `accepted` + `wrong_key` +
        `signing` refusals + `duplicate` + the fleet's own-sysid frames and drops."""
        c = self.link.counters
        return {"datagrams": c.rx_datagrams, "clean_datagrams": c.clean_datagrams, "datagram_faults": c.dropped.total,
                "frames": c.frames_received + c.refused.sum(("wrong_key", "signing")), "accepted": self.accepted,
                "frame_drops": c.refused.total + self.fleet.own_frames + sum(self.fleet.dropped.values())}

    def wait(self, timeout_s: float) -> None:
        """Sleep until a datagram arrives on any channel or timeout_s (wall) passes (at most the link's poll
        interval when a channel has no descriptor: a Zenoh channel)."""
        cap = self.link.poll_interval_s()
        if cap is not None:
            timeout_s = min(timeout_s, cap)
        fds = self.link.filenos()
        if not fds:
            if cap is not None:
                time.sleep(max(0.0, timeout_s))
            return
        if self._selector is None:
            self._selector = selectors.DefaultSelector()
            for fd in fds:
                self._selector.register(fd, selectors.EVENT_READ)
        self._selector.select(max(0.0, timeout_s))

    def close(self) -> None:
        if self._selector is not None:
            self._selector.close()
            self._selector = None
        self.link.close()

    # ---- sending ---------------------------------------------------------------------------------
    def send_heartbeat(self) -> None:
        self.link.send(self.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                                 mavlink.MAV_STATE_ACTIVE))

    def send_command_long(self, v: Vehicle, command: int, params: tuple[float, ...] = ()) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        key = (v.sysid, command)
        conf = self._confirmation.get(key, -1) + 1
        self._confirmation[key] = conf
        self.link.send(self.mav.command_long_encode(v.sysid, v.compid, command, min(conf, 255), *p[:7]), v.sysid)

    def send_message_interval(self, v: Vehicle, msg_id: int, rate_hz: float) -> None:
        interval_us = -1 if rate_hz < 0 else (0 if rate_hz == 0 else 1e6 / rate_hz)
        self.send_command_long(v, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, interval_us))

    # ---- procedures (generators of Waits; see gcs.tasks) --------------------------------------------
    def round_trip(self, v: Vehicle) -> quality.RoundTrip:
        rt = self.round_trips.get(v.sysid)
        if rt is None:
            rt = self.round_trips[v.sysid] = quality.RoundTrip()
        return rt

    def command(self, v: Vehicle, command: int, params: tuple[float, ...], what: str, *,
                timeout_s: float = 3.0, accept: tuple[int, ...] = (mavlink.MAV_RESULT_ACCEPTED,)):
        seq0 = self.fleet._ack_seq

        def done() -> bool:
            a = v.acks.get(command)
            return a is not None and a.seq > seq0 and a.result != mavlink.MAV_RESULT_IN_PROGRESS

        yield Wait(done, timeout_s, f"vehicle {v.sysid} to acknowledge {what}",
                   lambda: self.send_command_long(v, command, params), 0.5, self.round_trip(v))
        result = v.acks[command].result
        if result not in accept:
            raise ProcedureFailed(f"vehicle {v.sysid} refused {what}: {RESULT_NAMES.get(result, result)}")

    def param_read(self, v: Vehicle, name: str, *, timeout_s: float = 2.0):
        seq0 = self.fleet._ack_seq

        def done() -> bool:
            e = v.params.get(name)
            return e is not None and e.seq > seq0

        def ask() -> None:
            self.link.send(self.mav.param_request_read_encode(v.sysid, v.compid, name.encode(), -1), v.sysid)

        yield Wait(done, timeout_s, f"vehicle {v.sysid} parameter {name}", ask, 0.5, self.round_trip(v))

    def param_set(self, v: Vehicle, name: str, value: float, param_type: int, *, timeout_s: float = 3.0,
                  tol: float = 1e-6):
        """PARAM_SET, then check the PARAM_VALUE echo carries the new value (a refused set echoes the old).
        A PARAM_VALUE with the old value is not always the set's echo: a read answered late (sent more than once),
        a duplicated or a reordered datagram look the same.  So the set is refused only when the old value came
        back to REFUSAL_ECHOES of its sends (one counted per send: the resends go on meanwhile); the new value
        ends it at once."""
        seq0 = self.fleet._ack_seq
        rt = self.round_trip(v)
        sends = [0, 0, 0]  # sets sent; the send the last old value was counted for; old values counted

        def matches(got: float) -> bool:
            return abs(got - value) <= tol * max(1.0, abs(value))

        def send() -> None:
            sends[0] += 1
            self.link.send(self.mav.param_set_encode(v.sysid, v.compid, name.encode(), float(value), param_type),
                           v.sysid)

        def done() -> bool:
            nonlocal seq0
            e = v.params.get(name)
            if e is None or e.seq <= seq0:
                return False
            if matches(e.value):
                return True
            seq0 = e.seq  # an old value: wait for the next one
            if sends[0] > sends[1]:
                sends[1] = sends[0]
                sends[2] += 1
            return sends[2] >= REFUSAL_ECHOES

        yield Wait(done, timeout_s, f"vehicle {v.sysid} to echo {name}", send, 0.5, rt)
        got = v.params[name].value
        if not matches(got):
            raise ProcedureFailed(f"vehicle {v.sysid} refused {name}={value:g} (echoed {got:g})")

    def wait_for(self, done: Callable[[], bool], timeout_s: float, what: str,
                 resend: Callable[[], None] | None = None, every_s: float = 0.5):
        yield Wait(done, timeout_s, what, resend, every_s)
