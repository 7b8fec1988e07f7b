"""swarm-gcs: `run SCENARIO --out DIR` flies a scenario; `console` is an interactive ground station.

Every failure the user can cause (unknown scenario, malformed TOML, a bad or busy address, no vehicle, too few
vehicles, a vehicle refusing a step) ends with one line on stderr and a non-zero exit code, never a
traceback.  Exit codes: 0 the mission succeeded; 1 it failed or was interrupted; 2 bad usage or input.
"""
from __future__ import annotations

import argparse
import math
import signal
import sys
import time
from pathlib import Path

from gcs.events import NOTABLE, EventKind
from gcs.link import DEFAULT_CONNECTION, GcsLink, LinkError, TlogWriter, open_signing
from gcs.mission import Mission, MissionConfig, MissionError, Phase
from gcs.station import DRAIN_MAX_TURNS, Station
from gcs.web import WebError
from gcs.web import commands as web_commands
from gcs.web.sidecar import ViewRecorder
from link import impair
from link.transport import RealtimeGc
from scenarios.metrics import RunOutcome
from scenarios.spec import ScenarioError, add_safety_arguments


class UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2
        raise UsageError(message)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="swarm-gcs", description="Centralized leader-follower ground station over MAVLink")
    sub = p.add_subparsers(dest="command", parser_class=_Parser)

    def common(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--connect", action="append", metavar="CONN",
                        help=f"udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT, "
                             f"serial:DEVICE[:BAUD] (or /dev/DEVICE[,BAUD]), each optionally ?budget=BYTES_PER_S, "
                             f"or zenoh:[GROUP@]ENDPOINT[,ENDPOINT] (repeatable; default {DEFAULT_CONNECTION})")
        sp.add_argument("--zenoh-config", default=None, metavar="FILE",
                        help="a Zenoh JSON5 config for the zenoh: connections (TLS, access control)")
        sp.add_argument("--zenoh-open-timeout", type=float, default=5.0, metavar="S",
                        help="zenoh: give up connecting after this many seconds (default 5)")
        sp.add_argument("--sysid", type=int, default=255, help="the GCS's own MAVLink sysid (default 255)")
        sp.add_argument("--lost-timeout", type=float, default=1.5, metavar="S",
                        help="a vehicle silent this long (its own time) is lost (default 1.5)")

    def signing(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--signing-key", default=None, metavar="FILE",
                        help="sign every frame and accept only correctly signed ones (MAVLink 2 signing): FILE "
                             "holds 64 hex digits or a passphrase (as MAVProxy's `signing setup`); docs/signing.md")
        sp.add_argument("--allow-unsigned", action="store_true",
                        help="with --signing-key: also accept vehicles that do not sign (a mixed swarm; a vehicle "
                             "once heard signed is never accepted unsigned), shown in the status and the summary")

    r = sub.add_parser("run", help="fly a scenario")
    r.add_argument("scenario", help="built-in name (paper-s1, paper-s1-d1, paper-s2, paper-s2-burst) or a .toml")
    r.add_argument("--out", required=True, type=Path, help="output directory (tlog, metrics.json, plots)")
    common(r)
    signing(r)
    impair.add_arguments(r)
    r.add_argument("--rate", type=float, default=50.0, help="control rate, Hz (default 50, up to 200)")
    r.add_argument("--telemetry-rate", type=float, default=25.0, help="SERVO_OUTPUT_RAW rate, Hz")
    r.add_argument("--wait-timeout", type=float, default=30.0, metavar="S", help="wall seconds to find vehicles")
    r.add_argument("--stale", type=float, default=0.1, metavar="S", help="telemetry staleness bound, s")
    r.add_argument("--max-thrust-n", type=float, default=None, help="vehicles' max collective thrust, N")
    r.add_argument("--leader", type=int, default=None, metavar="SYSID", help="leader sysid (default lowest)")
    r.add_argument("--vehicles", default=None, metavar="IDS", help="comma-separated sysids to fly")
    r.add_argument("--keep-failsafes", action="store_true",
                   help="leave the vehicles' GCS-loss failsafe as it is (default: set it to land during setup)")
    r.add_argument("--no-plots", action="store_true", help="skip the plots")
    r.add_argument("--quiet", action="store_true", help="no progress line")
    web_commands.add_web_option(r)
    add_safety_arguments(r)
    r.add_argument("--safety-link-delay", default="0", metavar="S",
                   help="the safety filter's allowance for the link, vehicle seconds, or 'measured' (the latency the "
                        "ground station measures from each vehicle's ATTITUDE_TARGET echoes); default 0, 0.1 for "
                        "conflict flights over a network (docs/safety.md)")

    c = sub.add_parser("console", help="interactive console (vehicles, arm, mode, formation, param, ...)")
    common(c)
    signing(c)
    impair.add_arguments(c)
    c.add_argument("--rate", type=float, default=50.0, help="control rate, Hz")
    web_commands.add_web_option(c)
    web_commands.add_subcommands(sub, common, signing)
    return p


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except UsageError as exc:
        print(f"swarm-gcs: error: {exc}", file=sys.stderr)
        return 2
    except SystemExit as exc:  # --help
        return int(exc.code or 0)
    if args.command is None:
        print("swarm-gcs: error: a command is required: run SCENARIO --out DIR, console, watch or replay",
              file=sys.stderr)
        return 2
    try:
        if args.command == "run":
            return run_command(args)
        if args.command == "watch":
            return web_commands.watch_command(args)
        if args.command == "replay":
            return web_commands.replay_command(args)
        from gcs.console import console_command

        return console_command(args)
    except (ScenarioError, LinkError, MissionError, UsageError, WebError) as exc:
        print(f"swarm-gcs: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"swarm-gcs: error: {exc.strerror or exc}{': ' + str(exc.filename) if exc.filename else ''}",
              file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("swarm-gcs: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # never a traceback; SWARM_GCS_DEBUG=1 shows it
        import os

        if os.environ.get("SWARM_GCS_DEBUG"):
            raise
        print(f"swarm-gcs: internal error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1


class _Interrupts:
    """SIGINT/SIGTERM set a counter instead of raising (the loop lands the swarm, then exits)."""

    def __init__(self) -> None:
        self.count = 0
        self._old = {}

    def __enter__(self):
        import threading

        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handler)
        return self

    def _handler(self, signum, frame) -> None:
        self.count += 1

    def __exit__(self, *exc) -> None:
        for sig, h in self._old.items():
            signal.signal(sig, h)


def run_command(args) -> int:
    from gcs import report
    from scenarios.spec import load, with_safety_arguments

    spec = with_safety_arguments(load(args.scenario), args)
    if not 1.0 <= args.rate <= 200.0:
        raise UsageError(f"--rate must be within 1..200 Hz, got {args.rate:g}")
    link_delay = None
    if args.safety_link_delay != "measured":
        try:
            link_delay = float(args.safety_link_delay)
        except ValueError:
            link_delay = math.nan
        if not 0.0 <= link_delay <= 2.0:  # also refuses nan
            raise UsageError(f"--safety-link-delay must be 'measured' or within 0..2 s, got {args.safety_link_delay}")
    sysids = None
    if args.vehicles:
        try:
            sysids = tuple(int(x) for x in args.vehicles.split(","))
        except ValueError:
            raise UsageError(f"--vehicles must be comma-separated sysids, got {args.vehicles!r}") from None
    cfg = MissionConfig(control_hz=args.rate, telemetry_hz=args.telemetry_rate, stale_s=args.stale,
                        wait_timeout_s=args.wait_timeout, max_thrust_n=args.max_thrust_n,
                        leader_sysid=args.leader, sysids=sysids, set_gcs_loss_failsafe=not args.keep_failsafes,
                        safety_link_delay_s=link_delay)
    out: Path = args.out
    # outputs are opened only once the link is up, and the tlog (kept in memory until then) only once the
    # mission has its vehicles: a start that fails never touches an earlier flight's files in `out`
    signing = open_signing(args.signing_key, allow_unsigned=args.allow_unsigned)
    wall0 = time.perf_counter()
    link = GcsLink.open(args.connect or [DEFAULT_CONNECTION], sysid=args.sysid, zenoh_config=args.zenoh_config,
                        zenoh_open_timeout_s=args.zenoh_open_timeout, signing=signing,
                        impair=impair.from_args(args))
    tlog_path = out / "flight.tlog"
    station = Station(link, lost_timeout_s=args.lost_timeout)
    metrics: dict = {}
    web = None
    try:
        out.mkdir(parents=True, exist_ok=True)
        tlog = link.tlog = TlogWriter(tlog_path, deferred=True)
        mission = Mission(station, spec, cfg)
        if args.web is not None:
            web = web_commands.start_view(station, args.web, mission=lambda: mission)

        view_record = ViewRecorder(station, lambda: mission)  # the replay's phase, slots, errors

        def commit_outputs(m: Mission) -> None:
            if tlog.deferred and m.participants:
                tlog.commit()
            view_record.tick()
            if web is not None:
                web.tick()

        code = fly(station, mission, quiet=args.quiet, on_step=commit_outputs)
        if web is not None:
            web_commands.finish_view(station, web)
        c = link.counters
        if not tlog.deferred:
            metrics, written = report.write_outputs(mission, out, plots=not args.no_plots, extra={
                "frames_sent": c.frames_sent, "frames_received": c.frames_received, "bad_frames": c.dropped.total,
                "tlog_frames": tlog.frames, "links": link.link_report(), "signing": link.signing_report(),
                # as swarm-sim's: the simulated time flown (fleet time since the first stamp), the wall time run
                "sim_duration_s": station.fleet.t_s, "wall_s": time.perf_counter() - wall0})
            view_record.save_beside(tlog_path)
    finally:
        if web is not None:
            web.close()
        station.close()
    if mission.error:
        print(f"swarm-gcs: error: {mission.error}{signing_hint(link)}", file=sys.stderr)
    if mission.plan is not None:
        print(f"\n{spec.name}: {metrics.get('outcome')}  (vehicles {', '.join(map(str, metrics['vehicles']))}"
              + (f"; lost {', '.join(map(str, mission.lost_ever))}" if mission.lost_ever else "")
              + (f"; rejoined {', '.join(map(str, mission.rejoined))}" if mission.rejoined else "")
            + (f"; taken out by interference {', '.join(map(str, mission.taken_out))}" if mission.taken_out else "")
            + ")")
        print(report.summary_table(metrics))
        if signing is not None:
            print(f"  signing: {signing_summary(link)}")
        if (impaired := impair.summary([ch.transport for ch in link.channels], vehicle_side=False)) is not None:
            print(f"  {impaired}")
        print(f"  log {tlog_path}  metrics {out / 'metrics.json'}"
              + (f"  plots {out}/*.png" if any(p.suffix == '.png' for p in written) else ""))
    ok = code == 0 and mission.succeeded and metrics.get("outcome") == RunOutcome.COMPLETE
    return 0 if ok else 1


def signing_summary(link: GcsLink) -> str:
    """One line: on/off, key id, the vehicles accepted signed and unsigned, what was refused by reason."""
    r = link.signing_report()
    if not r["active"]:
        return "off (all-zero key)"
    c = link.signing.counters
    out = (f"on (key {r['key_id']}), {r['accepted']} frames accepted signed from vehicles "
           f"{', '.join(map(str, r['signed_vehicles'])) or 'none'}")
    if r["allow_unsigned"]:
        out += f"; UNSIGNED accepted from {', '.join(map(str, r['unsigned_vehicles'])) or 'none'}"
    return out + f"; refused {r['rejected']} ({c.summary()})"


def signing_hint(link: GcsLink) -> str:
    """Why vehicles may be missing: what signing refused (empty when it refused nothing)."""
    s = link.signing
    if s is None or not s.active or not s.counters.rejected:
        return ""
    c = s.counters
    why = ("a wrong key?" if c["bad_signature"] else "vehicles without signing? (--allow-unsigned accepts them)"
           if c["unsigned"] else "replayed or stale frames")
    return f"; signing refused {c.rejected} frames ({c.summary()}): {why}"


def fly(station: Station, mission: Mission, *, quiet: bool = False, max_wall_s: float | None = None,
        on_step=None) -> int:
    """The event loop: poll, step the mission, show progress.  Whatever ends the mission early (a failure, an
    internal error, `max_wall_s`) lands every vehicle first (Mission's LAND phase); Ctrl-C lands the formation,
    a second Ctrl-C switches every vehicle to LAND and leaves once each shows it, a third leaves at once."""
    tty = sys.stdout.isatty()
    last_print = 0.0
    t_start = time.monotonic()
    n_events = 0
    errors = 0
    with _Interrupts() as intr, RealtimeGc():
        handled = 0
        while not mission.finished:
            try:
                # behind its socket: the backlog's latest samples (the outputs' and the view's turns between)
                fresh = station.drain(DRAIN_MAX_TURNS, None if on_step is None else lambda: on_step(mission))
                mission.step(fresh)
                if on_step is not None:
                    on_step(mission)
                errors = 0
            except Exception as exc:  # a bug of ours: never leave the swarm unattended, land it first
                errors += 1
                if errors > 100:  # the landing loop itself keeps failing: nothing more this process can do
                    mission.error = (mission.error or "") + f"; gave up landing: {type(exc).__name__}: {exc}"
                    break
                if mission.phase != Phase.LAND:
                    mission.fail(f"internal error ({type(exc).__name__}: {exc}); landing every vehicle")
                fresh = []
            if intr.count > handled:
                handled = intr.count
                if handled == 1:
                    print("\nswarm-gcs: interrupted: landing the swarm (Ctrl-C again: LAND mode and exit)",
                          file=sys.stderr)
                    mission.request_land()
                elif handled == 2:
                    print("\nswarm-gcs: interrupted twice: LAND mode for every vehicle, exit once each shows it "
                          "(Ctrl-C again: exit now)", file=sys.stderr)
                    mission.land_now("interrupted twice: vehicles switched to LAND")
                else:
                    mission.error = (mission.error or "interrupted") + "; left at once (third Ctrl-C)"
                    break
            while n_events < len(mission.events):
                ev = mission.events[n_events]
                n_events += 1
                if ev.kind is EventKind.FAILSAFE or not quiet and ev.kind in NOTABLE:  # a changed failsafe: even when quiet
                    print(("\r" if tty else "") + f"swarm-gcs: t={ev.t_s:.1f}s {ev.text}".ljust(150 if tty else 0),
                          flush=True)
            now = time.monotonic()
            if not quiet and now - last_print >= (0.25 if tty else 1.0):
                last_print = now
                line = mission.status_line()
                sig = station.link.signing_status()
                if sig:
                    line = f"{line}  {sig}"
                print(("\r" + line[:150].ljust(150)) if tty else line, end="" if tty else "\n", flush=True)
            if max_wall_s is not None and now - t_start > max_wall_s and mission.phase != Phase.LAND:
                mission.fail(f"did not finish within {max_wall_s:g} wall seconds")
            if not fresh:
                station.wait(0.02)
    if tty and not quiet:
        print()
    return 0 if mission.succeeded else 1


if __name__ == "__main__":
    sys.exit(main())
