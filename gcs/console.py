"""swarm-gcs console: an interactive ground station on the same event loop (stdin is one more descriptor).

Commands (TARGET is a sysid or `all`, default all):

    vehicles                      the fleet: sysid, autopilot, mode, armed, position, battery, telemetry age
    status                        link counters, fleet time, a running mission's progress
    arm [TARGET] / disarm [TARGET]
    mode MODE [TARGET]            ArduPilot or PX4 mode names (GUIDED, GUIDED_NOGPS, LOITER, LAND, OFFBOARD, ...)
    takeoff ALT [TARGET]          the vehicle's own take-off (ArduPilot: GUIDED, arm, NAV_TAKEOFF above home;
                                  PX4: arm, NAV_TAKEOFF with param7 AMSL = home + ALT)
    land [TARGET]                 LAND mode (or, during a formation flight, land in formation)
    goto N E D [TARGET]           SET_POSITION_TARGET_LOCAL_NED (fleet NED, m) to the vehicle's position hold
    formation SHAPE SPACING       change a flying formation (smooth, pairs kept apart), or set the next path's
    path FILE|NAME                fly a scenario (TOML or built-in) with the formation: take-off to landing
    param get NAME [TARGET] / param set NAME VALUE [TARGET]
    signing                       signing on or off, the key's id, frames accepted and refused by reason
    signing setup KEY [TARGET]    SETUP_SIGNING: give the vehicles the key (64 hex digits or a passphrase, as
                                  MAVProxy's `signing setup`), then sign with it; send it only over a trusted
                                  link (docs/signing.md): a vehicle that signs takes it only signed with its key
    signing off [TARGET]          SETUP_SIGNING with the all-zero key (signing off), then stop signing
    signing key KEY               sign with KEY from now on, without telling the vehicles
    quit                          leave (a formation flight is landed first)

Works against real vehicles: everything is MAVLink through the profiles.  `Console.handle(line)` is the
whole interpreter (tests drive it without a terminal); replies come back through `self.out`.
"""
from __future__ import annotations

import math
import selectors
import sys
import time
from collections.abc import Callable

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs.fleet import Vehicle, autopilot_name
from gcs.link import DEFAULT_CONNECTION, GcsLink, open_signing
from gcs.mission import Mission, MissionConfig, Phase
from gcs.profiles import ArduPilotProfile, Profile, profile_for
from gcs.station import Station
from gcs.tasks import ProcedureFailed, StepTimeout
from link import impair
from link.signing import OFF_KEY, Signing, SigningError, key_from_text, key_id
from model.airframe import Airframe

POSITION_ONLY_MASK = 0x0DF8  # SET_POSITION_TARGET_LOCAL_NED: use x, y, z only


class Console:
    def __init__(self, station: Station, *, control_hz: float = 50.0, out: Callable[[str], None] = print) -> None:
        self.st = station
        self.out = out
        self.control_hz = control_hz
        self.airframe = Airframe()
        self.mission: Mission | None = None
        self.shape: tuple[str, float] | None = None
        self.quit_requested = False
        self._seq = 0

    # ---- helpers ---------------------------------------------------------------------------------
    def profile(self, v: Vehicle) -> Profile:
        return profile_for(v, self.airframe.max_collective_thrust_n, self.airframe.mass_kg)

    def targets(self, arg: str | None) -> list[Vehicle]:
        fleet = self.st.fleet
        if arg is None or arg == "all":
            return fleet.live()
        try:
            sid = int(arg)
        except ValueError:
            raise ValueError(f"target must be a sysid or 'all', got {arg!r}") from None
        if sid not in fleet.vehicles:
            raise ValueError(f"no vehicle {sid} (known: {', '.join(map(str, fleet.vehicles)) or 'none'})")
        return [fleet.vehicles[sid]]

    def _run(self, v: Vehicle, what: str, gen) -> None:
        """Start a procedure for a vehicle; report its end."""
        self._seq += 1
        key = ("console", v.sysid, self._seq)

        def wrapped():
            try:
                yield from gen
            except (ProcedureFailed, StepTimeout) as exc:
                self.out(f"vehicle {v.sysid}: {what} failed: {exc}")
                return
            self.out(f"vehicle {v.sysid}: {what} ok")

        self.st.tasks.start(key, wrapped(), self.st.fleet.t_s, self.st.wall())

    # ---- the interpreter -------------------------------------------------------------------------
    def handle(self, line: str) -> None:
        words = line.split()
        if not words:
            return
        cmd, args = words[0].lower(), words[1:]
        try:
            fn = getattr(self, f"cmd_{cmd}", None)
            if fn is None:
                self.out(f"unknown command {cmd!r}; commands: vehicles, status, arm, disarm, mode, takeoff, land, "
                         "goto, formation, path, param, signing, quit")
                return
            fn(args)
        except (ValueError, IndexError) as exc:
            self.out(f"error: {exc}")

    def cmd_help(self, args) -> None:
        self.out(__doc__.split("\n\n")[1])

    def cmd_vehicles(self, args) -> None:
        fleet = self.st.fleet
        if not fleet.by_slot:
            self.out("no vehicles")
            return
        self.out(f"{'sysid':>5} {'autopilot':<10} {'mode':<13} {'armed':<5} {'north':>7} {'east':>7} {'down':>7} "
                 f"{'batt%':>5} {'age s':>6}")
        for v in fleet.by_slot:
            p = fleet.pos_ned_m[v.slot]
            age = fleet.t_s - fleet.pos_t_s[v.slot]
            self.out(f"{v.sysid:>5} {autopilot_name(v.autopilot):<10} {self.profile(v).mode_name(v):<13} "
                     f"{'yes' if v.armed else 'no':<5} {p[0]:7.2f} {p[1]:7.2f} {p[2]:7.2f} "
                     f"{v.battery_remaining_pct:5.0f} {age if math.isfinite(age) else float('nan'):6.2f}"
                     + ("  LOST" if v.lost else ""))

    def cmd_status(self, args) -> None:
        c = self.st.link.counters
        self.out(f"fleet time {self.st.fleet.t_s:.2f} s, {len(self.st.fleet.live())}/{len(self.st.fleet)} live; "
                 f"frames rx {c.frames_received} tx {c.frames_sent} bad {c.dropped.total}")
        dropped = {k: n for k, n in self.st.dropped().items() if n}
        if dropped:
            self.out("dropped (untrusted): " + ", ".join(f"{k} {n}" for k, n in sorted(dropped.items())))
        if self.st.link.signing_status():
            self.out("signing: " + self.st.link.signing_status())
        for text in self.st.fleet.warnings[-5:]:
            self.out("  " + text)
        if self.mission is not None:
            self.out("mission: " + self.mission.status_line())
        for text in list(self.st.fleet.events)[-5:]:
            self.out("  " + text)

    def cmd_arm(self, args, arm: bool = True) -> None:
        for v in self.targets(args[0] if args else None):
            self._run(v, "arm" if arm else "disarm", self.profile(v).arm(self.st, v, arm=arm))

    def cmd_disarm(self, args) -> None:
        self.cmd_arm(args, arm=False)

    def cmd_mode(self, args) -> None:
        if not args:
            raise ValueError("usage: mode MODE [TARGET]")
        for v in self.targets(args[1] if len(args) > 1 else None):
            self._run(v, f"mode {args[0].upper()}", self.profile(v).set_mode(self.st, v, args[0]))

    def cmd_takeoff(self, args) -> None:
        if not args:
            raise ValueError("usage: takeoff ALT [TARGET]")
        alt = float(args[0])
        if not 0 < alt < 100:
            raise ValueError("altitude must be within 0..100 m")
        for v in self.targets(args[1] if len(args) > 1 else None):
            prof = self.profile(v)

            def proc(v=v, prof=prof):
                if isinstance(prof, ArduPilotProfile):
                    yield from prof.set_mode(self.st, v, "GUIDED")
                    param7 = alt  # ArduPilot: above home
                else:
                    if v.home_lla is None:
                        yield from prof.read_home(self.st, v)
                    param7 = v.home_lla[2] + alt  # PX4: AMSL
                if not v.armed:
                    yield from prof.arm(self.st, v)
                yield from self.st.command(v, mavlink.MAV_CMD_NAV_TAKEOFF,
                                           (0, 0, 0, math.nan, math.nan, math.nan, param7), f"take-off to {alt:g} m")

            self._run(v, f"take-off to {alt:g} m", proc())

    def cmd_land(self, args) -> None:
        if self.mission is not None and self.mission.phase == Phase.FLY and not args:
            self.mission.request_land()
            self.out("landing the formation")
            return
        for v in self.targets(args[0] if args else None):
            prof = self.profile(v)
            self._run(v, "land", prof.set_mode(self.st, v, prof.land_mode))

    def cmd_goto(self, args) -> None:
        if len(args) < 3:
            raise ValueError("usage: goto NORTH EAST DOWN [TARGET]  (fleet NED, m)")
        target = [float(a) for a in args[:3]]
        fleet = self.st.fleet
        for v in self.targets(args[3] if len(args) > 3 else None):
            o = fleet.origin_ned_m[v.slot]
            local = [target[k] - o[k] for k in range(3)]
            self.st.link.send(self.st.mav.set_position_target_local_ned_encode(
                0, v.sysid, v.compid, mavlink.MAV_FRAME_LOCAL_NED, POSITION_ONLY_MASK, *local,
                0, 0, 0, 0, 0, 0, 0, 0), v.sysid)
            self.out(f"vehicle {v.sysid}: position target {target}")

    def cmd_formation(self, args) -> None:
        if len(args) != 2:
            raise ValueError("usage: formation SHAPE SPACING")
        from flight.shapes import SHAPES

        shape, spacing = args[0].lower(), float(args[1])
        if shape not in SHAPES:
            raise ValueError(f"unknown shape {shape!r}; shapes: {', '.join(SHAPES)}")
        if not 0.5 <= spacing <= 100:
            raise ValueError("spacing must be within 0.5..100 m")
        if self.mission is not None and self.mission.phase == Phase.FLY:
            self.mission.set_formation(shape, spacing)
            self.out(f"formation -> {shape} {spacing:g} m")
        else:
            self.shape = (shape, spacing)
            self.out(f"the next path flies a {shape} at {spacing:g} m")

    def cmd_path(self, args) -> None:
        if not args:
            raise ValueError("usage: path FILE.toml|SCENARIO")
        from scenarios.spec import ScenarioError, load

        if self.mission is not None and not self.mission.finished:
            raise ValueError("a path is being flown; land first")
        try:
            spec = load(args[0])
        except ScenarioError as exc:
            raise ValueError(str(exc)) from None
        if self.shape is not None:
            spec = spec.replace(shape=self.shape[0], spacing_m=self.shape[1])
        n = len(self.st.fleet.live())
        if n < spec.n_vehicles:
            raise ValueError(f"{spec.name} needs {spec.n_vehicles} vehicles, {n} live")
        if self.mission is not None:
            self.mission.close()
        self.mission = Mission(self.st, spec, MissionConfig(control_hz=self.control_hz, wait_timeout_s=5.0))
        self.out(f"flying {spec.name} with {spec.n_vehicles} vehicles")

    def cmd_param(self, args) -> None:
        if len(args) < 2 or args[0] not in ("get", "set"):
            raise ValueError("usage: param get NAME [TARGET] | param set NAME VALUE [TARGET]")
        name = args[1].upper()
        if args[0] == "get":
            for v in self.targets(args[2] if len(args) > 2 else None):
                def proc(v=v):
                    yield from self.st.param_read(v, name, timeout_s=2.0)
                    self.out(f"vehicle {v.sysid}: {name} = {v.params[name].value:g}")
                self._run(v, f"param get {name}", proc())
        else:
            if len(args) < 3:
                raise ValueError("usage: param set NAME VALUE [TARGET]")
            value = float(args[2])
            for v in self.targets(args[3] if len(args) > 3 else None):
                ptype = v.params[name].param_type if name in v.params else mavlink.MAV_PARAM_TYPE_REAL32
                self._run(v, f"param set {name}={value:g}", self.st.param_set(v, name, value, ptype))

    def cmd_signing(self, args) -> None:
        link = self.st.link
        sub = args[0].lower() if args else ""
        if not sub:
            s = link.signing
            if s is None or not s.active:
                self.out("signing off")
            else:
                self.out(f"signing on (key {key_id(s.key)}, timestamp {s.timestamp}); accepted "
                         f"{s.counters['accepted']}, unsigned allowed {s.counters['unsigned_ok']}, refused "
                         f"{s.counters.rejected} ({s.counters.summary()})")
            return
        if sub not in ("setup", "off", "key"):
            raise ValueError("usage: signing | signing setup KEY [TARGET] | signing off [TARGET] | signing key KEY")
        if sub in ("setup", "key") and len(args) < 2:
            raise ValueError(f"usage: signing {sub} KEY" + (" [TARGET]" if sub == "setup" else ""))
        try:
            key = OFF_KEY if sub == "off" else key_from_text(args[1])
        except SigningError as exc:
            raise ValueError(str(exc)) from None
        if link.signing is None:
            link.signing = Signing(OFF_KEY, clock=time.time)
        if sub != "key":
            target = args[2] if sub == "setup" and len(args) > 2 else (args[1] if sub == "off" and len(args) > 1
                                                                        else None)
            vehicles = self.targets(target)
            if not vehicles:
                self.out("no vehicle to send SETUP_SIGNING to")
                return
            ts = link.signing.timestamp
            for v in vehicles:  # signed with the current key (a vehicle that signs takes nothing else)
                link.send(link.mav.setup_signing_encode(v.sysid, v.compid, key, ts), v.sysid)
            self.out(f"SETUP_SIGNING sent to {', '.join(str(v.sysid) for v in vehicles)} "
                     f"({'signing off' if key == OFF_KEY else 'key ' + key_id(key)}); not written to the tlog")
        link.signing.set_key(key, link.signing.timestamp)
        self.out("this ground station now signs with key " + key_id(key) if key != OFF_KEY
                 else "this ground station no longer signs")

    def cmd_quit(self, args) -> None:
        if self.mission is not None and self.mission.phase == Phase.FLY:
            self.mission.request_land()
            self.out("landing the formation before leaving")
        self.quit_requested = True

    cmd_exit = cmd_quit

    # ---- loop ------------------------------------------------------------------------------------
    def step(self) -> None:
        fresh = self.st.poll()
        for v in self.st.newly_lost:
            self.out(f"vehicle {v.sysid} LOST")
        if self.mission is not None and not self.mission.finished:
            self.mission.step(fresh)
            if self.mission.finished:
                self.out(f"path {self.mission.spec.name}: {self.mission.phase.value}"
                         + (f" ({self.mission.error})" if self.mission.error else ""))

    def done(self) -> bool:
        return self.quit_requested and (self.mission is None or self.mission.finished)


def console_command(args) -> int:
    link = GcsLink.open(args.connect or [DEFAULT_CONNECTION], sysid=args.sysid, zenoh_config=args.zenoh_config,
                        zenoh_open_timeout_s=args.zenoh_open_timeout,
                        signing=open_signing(args.signing_key, allow_unsigned=args.allow_unsigned),
                        impair=impair.from_args(args))
    st = Station(link, lost_timeout_s=args.lost_timeout)
    con = Console(st, control_hz=args.rate)
    web = None
    if getattr(args, "web", None) is not None:
        from gcs.web.commands import start_view

        try:
            web = start_view(st, args.web, mission=lambda: con.mission)
        except Exception:
            st.close()
            raise
    sel = selectors.DefaultSelector()
    interactive = sys.stdin.isatty()
    sel.register(sys.stdin, selectors.EVENT_READ)
    for fd in link.filenos():
        sel.register(fd, selectors.EVENT_READ)
    print(f"swarm-gcs console on {', '.join(str(c.spec) for c in link.channels)}; 'help' for commands")
    if interactive:
        print("> ", end="", flush=True)
    try:
        while not con.done():
            for key, _ in sel.select(0.02):
                if key.fileobj is sys.stdin:
                    line = sys.stdin.readline()
                    if line == "":  # end of input: leave
                        con.cmd_quit([])
                        sel.unregister(sys.stdin)
                        break
                    con.handle(line)
                    if interactive:
                        print("> ", end="", flush=True)
            con.step()
            if web is not None:
                web.tick()
    except KeyboardInterrupt:
        if con.mission is not None and con.mission.phase == Phase.FLY:
            con.mission.request_land()
            print("\nlanding the formation; Ctrl-C again to leave at once")
            try:
                while not con.mission.finished:
                    con.step()
                    st.wait(0.02)
            except KeyboardInterrupt:
                pass
    finally:
        if web is not None:
            web.close()
        sel.close()
        st.close()
    return 0
