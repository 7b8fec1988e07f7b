"""``swarm-sitl``: start N simulated MAVLink quadrotors on UDP (see docs/agents.md).

`main(argv)` parses options, builds everything (`build_swarm`) and runs the pacing loop (`run`), the only code
that reads a clock; the clock and the sleep are injected so a test can drive it.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from typing import Callable

import numpy as np

from agents import personality as P
from agents.boot import BootResponder
from link import impair
from link.stream import SerialTransport, TcpServerTransport, parse_serial_device
from link.transport import RealtimeGc, TransportError, UdpTransport, parse_host_port
from model.airframe import Airframe, AirframeError

# agents.swarm (and through it flight/, python-control, scipy.signal, matplotlib) takes about 1.5 s to import:
# it is imported after the vehicles have announced themselves (see `announce_boot`).


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, non-zero exit
        self.exit(2, f"swarm-sitl: error: {message}\n")


def _number(kind, ok, rule: str, expected: str = "a number"):
    """An argparse type: `kind(text)`, finite and `ok(value)`, else one line: 'expected {expected}' or
    '{rule}'."""
    def conv(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
        if not (math.isfinite(v) and ok(v)):
            raise argparse.ArgumentTypeError(f"{rule}, got {text!r}")
        return v
    return conv


def _positive(kind):
    return _number(kind, lambda v: v > 0, "must be > 0")


_nonneg_float = _number(float, lambda v: v >= 0, "must be >= 0")
_epoch = _number(float, lambda v: v > 0, "must be a positive number of seconds since 1970",
                 expected="seconds since 1970")


def _triple(text: str) -> tuple[float, float, float]:
    try:
        vals = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected three comma-separated numbers, got {text!r}") from None
    if len(vals) != 3 or not all(math.isfinite(v) for v in vals):
        raise argparse.ArgumentTypeError(f"expected three comma-separated numbers, got {text!r}")
    return vals  # type: ignore[return-value]


def _param(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    try:
        return name.strip(), float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}") from None


def _noise(text: str) -> dict:
    """CHANNEL:AXIS:POWER:TS:START[:END] -> band-limited white noise settings (sim.disturbances).

    POWER is in SI (rad^2 s, N^2 m^2 s or N^2 s) or, with the suffix deg2s, in deg^2 s (angle channel);
    e.g. the paper's scenario 2: angle:pitch:0.1deg2s:0.1:12 (1 degree RMS from t = 12 s).
    """
    parts = text.split(":")
    if len(parts) not in (5, 6):
        raise argparse.ArgumentTypeError(f"expected CHANNEL:AXIS:POWER:TS:START[:END], got {text!r}")
    channel, axis, power = parts[0], parts[1], parts[2]
    scale = 1.0
    if power.endswith("deg2s"):
        power, scale = power[:-5], (math.pi / 180.0) ** 2
    try:
        vals = [float(power) * scale] + [float(x) for x in parts[3:]]
    except ValueError:
        raise argparse.ArgumentTypeError(f"noise POWER, TS, START and END must be numbers in {text!r}") from None
    if not all(math.isfinite(v) for v in vals) or vals[0] < 0 or vals[1] <= 0:
        raise argparse.ArgumentTypeError(f"noise power must be >= 0 and TS > 0 in {text!r}")
    from sim.disturbances import CHANNELS
    if channel not in CHANNELS:
        raise argparse.ArgumentTypeError(f"noise channel must be one of {', '.join(CHANNELS)}, got {channel!r}")
    return {"channel": channel, "axis": axis, "power": vals[0], "sample_time_s": vals[1], "t_start_s": vals[2],
            "t_end_s": vals[3] if len(vals) > 3 else None}


def make_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="swarm-sitl", description="A swarm of simulated quadrotors, each a MAVLink vehicle on UDP.")
    p.add_argument("-n", "--count", type=_positive(int), default=1, help="number of vehicles (default 1)")
    p.add_argument("--personality", default="ardupilot",
                   help="ardupilot | px4, or a comma list cycled over the vehicles (mixed swarm)")
    p.add_argument("--sysid-base", type=int, default=1, help="vehicle i gets sysid BASE + i (default 1)")
    p.add_argument("--gcs", default=None,
                   help="HOST:PORT every vehicle sends to over UDP (default 127.0.0.1:14550; 'none' for no fixed GCS)")
    p.add_argument("--bind", default="0.0.0.0", help="address the vehicles' sockets bind (default 0.0.0.0)")
    p.add_argument("--base-port", type=int, default=18570, help="vehicle i listens on BASE + i (default 18570)")
    p.add_argument("--tcp", action="store_true",
                   help="TCP instead of UDP: vehicle i listens on TCP TCP_BASE + 10 i (as ArduPilot's SITL) and "
                        "talks to every client that connects")
    p.add_argument("--tcp-base-port", type=int, default=5760, help="TCP port of vehicle 0 (default 5760)")
    p.add_argument("--serial", default=None, metavar="DEVICE[:BAUD]",
                   help="one vehicle on a serial device or pty (default 57600 baud) instead of UDP")
    p.add_argument("--layout", default="line",
                   help="colocated | line | grid | FILE (JSON list of [north, east, down] per vehicle)")
    p.add_argument("--spacing", type=_positive(float), default=2.0, help="metres between vehicles (default 2)")
    p.add_argument("--control-hz", type=_positive(float), default=200.0, help="control rate (default 200)")
    p.add_argument("--physics-hz", type=_positive(float), default=400.0, help="physics rate (default 400)")
    p.add_argument("--speedup", type=_nonneg_float, default=1.0,
                   help="simulated seconds per wall second (1 = real time; 0 = as fast as possible)")
    p.add_argument("--duration", type=_nonneg_float, default=0.0, help="stop after this simulated time, s (0 = run)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random disturbances")
    p.add_argument("--wind", type=_triple, default=None, metavar="N,E,D", help="steady wind, m/s NED")
    p.add_argument("--gusts", type=_nonneg_float, default=0.0, help="Dryden gust intensity, m/s (0 = none)")
    p.add_argument("--noise", type=_noise, action="append", default=[], metavar="CH:AXIS:P:TS:START[:END]",
                   help="band-limited white noise, e.g. angle:pitch:0.1deg2s:0.1:12 (repeatable)")
    p.add_argument("--airframe", default=None, help="JSON file of model.airframe.Airframe fields")
    p.add_argument("--home", type=_triple, default=(47.397742, 8.545594, 488.0), metavar="LAT,LON,ALT",
                   help="geodetic position of the world origin")
    p.add_argument("--param", type=_param, action="append", default=[], metavar="NAME=VALUE",
                   help="initial parameter value (repeatable)")
    p.add_argument("--peer-timeout", type=_positive(float), default=30.0,
                   help="simulated seconds a silent client keeps receiving telemetry (default 30)")
    p.add_argument("--processes", type=_positive(int), default=1,
                   help="shard the swarm over K processes (they share one world clock: --world-epoch)")
    p.add_argument("--world-epoch", type=_epoch, default=None, metavar="UNIX_S",
                   help="keep the simulated time of a world that started at this CLOCK_REALTIME instant "
                        "(seconds since 1970, e.g. $(date +%%s.%%N)): simulated time = (now - epoch) x speedup, "
                        "the same in every process given the same epoch, on hosts whose clocks are synchronised "
                        "(NTP, PTP); --processes K picks one for its shards when not given")
    p.add_argument("--status-interval", type=_nonneg_float, default=1.0, help="wall s between status lines")
    p.add_argument("--quiet", action="store_true", help="no table and no status line")
    g = p.add_argument_group("MAVLink 2 signing (docs/signing.md)")
    g.add_argument("--signing-key", default=None, metavar="FILE",
                   help="every vehicle signs and accepts only correctly signed frames: FILE holds 64 hex digits or "
                        "a passphrase (as MAVProxy's `signing setup`); without it signing is off until a "
                        "SETUP_SIGNING sets a key")
    g.add_argument("--signing-state", default=None, metavar="FILE",
                   help="where each vehicle's signing timestamp (and a key set by SETUP_SIGNING) persists, saved "
                        "every 30 s and at exit, reloaded + 60 s (default: KEYFILE.state.json next to the key)")
    p.add_argument("--index-offset", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--boot-delay", type=_nonneg_float, default=0.0, help=argparse.SUPPRESS)  # tests: a slow boot
    z = p.add_argument_group("Zenoh (instead of UDP; docs/architecture.md)")
    z.add_argument("--zenoh", action="append", default=[], metavar="ENDPOINT",
                   help="connect the vehicles over Zenoh to a router or peer, e.g. tcp/127.0.0.1:7447 (repeatable)")
    z.add_argument("--zenoh-listen", action="append", default=[], metavar="ENDPOINT",
                   help="listen for ground stations (peer mode), e.g. tcp/127.0.0.1:7447 (repeatable)")
    z.add_argument("--group", default=None, help="the vehicles' Zenoh group (default swarm)")
    z.add_argument("--zenoh-config", default=None, metavar="FILE", help="a Zenoh JSON5 config (TLS, ACL, ...)")
    z.add_argument("--zenoh-mode", default=None, choices=("peer", "client"),
                   help="default: client when only connecting, peer when listening")
    z.add_argument("--zenoh-lease", type=_positive(float), default=1.0, metavar="S",
                   help="lease the vehicles announce: a hung process is declared lost within it (default 1)")
    z.add_argument("--zenoh-open-timeout", type=_positive(float), default=5.0, metavar="S",
                   help="give up connecting after this many seconds (default 5)")
    impair.add_arguments(p)
    return p


def zenoh_link(args):
    """The process's Zenoh link when --zenoh/--zenoh-listen/--zenoh-config is given, else None."""
    if not (args.zenoh or args.zenoh_listen or args.zenoh_config):
        if args.group is not None:
            raise ValueError("--group needs --zenoh, --zenoh-listen or --zenoh-config")
        return None
    from link.zenoh_transport import DEFAULT_GROUP, ZenohOptions, ZenohVehicleLink, parse_endpoints

    def eps(texts):
        return tuple(e for t in texts for e in parse_endpoints(t))

    opts = ZenohOptions(connect=eps(args.zenoh), listen=eps(args.zenoh_listen), mode=args.zenoh_mode,
                        config_file=args.zenoh_config, open_timeout_s=args.zenoh_open_timeout,
                        lease_s=args.zenoh_lease)
    return ZenohVehicleLink(opts, args.group or DEFAULT_GROUP)


COLOCATED_PAD_M = 0.8


def spawn_layout(kind: str, n: int, spacing_m: float, offset: int = 0) -> np.ndarray:
    """(n, 3) NED positions on the ground for vehicles offset .. offset + n - 1."""
    idx = np.arange(offset, offset + n)
    if kind == "colocated":
        # "co-located" as in the paper's scenario 1: two vehicles cannot share a point, so they stand on pads
        # 0.8 m apart around the origin (a grid of that pitch, as scenarios.mission's pads).
        kind, spacing_m = "grid", COLOCATED_PAD_M
    if kind == "line":
        return np.stack((np.zeros(n), idx * spacing_m, np.zeros(n)), axis=1)
    if kind == "grid":
        total = max(offset + n, 1)
        side = int(math.ceil(math.sqrt(total)))
        return np.stack(((idx // side) * spacing_m, (idx % side) * spacing_m, np.zeros(n)), axis=1)
    try:
        with open(kind) as f:
            pts = np.asarray(json.load(f), dtype=float)
    except (OSError, ValueError) as exc:
        raise ValueError(f"layout must be colocated, line, grid or a JSON file: {kind}: {exc}") from None
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < offset + n or not np.all(np.isfinite(pts)):
        raise ValueError(f"layout file {kind} must list at least {offset + n} [north, east, down] points")
    return pts[offset:offset + n]


class SigningPersistence:
    """Each vehicle's signing state in the state file (link.signing.save_state): its timestamp, and its key when
    SETUP_SIGNING made it differ from the key file's (all zero: turned off).  Saved every `every_s` of wall time,
    at once when a SETUP_SIGNING changed a key, and at exit (`save`)."""

    def __init__(self, path, swarm, file_key: bytes, *, clock: Callable[[], float] = time.monotonic,
                 every_s: float = 30.0) -> None:
        self.path = path
        self.swarm = swarm
        self.file_key = file_key
        self.clock = clock
        self.every_s = every_s
        self._saved = clock()
        self.saves = 0

    def poll(self) -> None:
        eps = [v.endpoint for v in self.swarm.vehicles]
        if any(ep.signing_changed for ep in eps) or self.clock() - self._saved >= self.every_s:
            self.save()

    def save(self, clean: bool = False) -> None:
        """`clean`: at exit, after the last frame was signed (the next start resumes from it + 1, not + 60 s)."""
        from link.signing import save_state

        entries = {}
        for v in self.swarm.vehicles:
            s = v.endpoint.signing
            v.endpoint.signing_changed = False
            entries[v.sysid] = {"timestamp": s.timestamp, "clean": clean,
                                **({"key": s.key} if s.key != self.file_key else {})}
        save_state(self.path, entries)
        self._saved = self.clock()
        self.saves += 1


def vehicle_signings(args, sysids: list[int], clock: Callable[[], float] = time.time):
    """(each vehicle's link.signing.Signing, the state file or None, the key file's key): the key from
    --signing-key, or the one a SETUP_SIGNING left in the state file; the timestamp reloaded + 60 s (+ 1 after a
    clean exit), or the wall clock if it is later."""
    from link.signing import OFF_KEY, Signing, SigningError, default_state_path, key_file_warning, load_key, \
        load_state, resume_timestamp

    try:
        file_key = load_key(args.signing_key) if args.signing_key else OFF_KEY
        warning = key_file_warning(args.signing_key) if args.signing_key else None
        if warning:
            print(f"swarm-sitl: warning: {warning}", file=sys.stderr)
        path = args.signing_state or (default_state_path(args.signing_key) if args.signing_key else None)
        state = load_state(path) if path else {}
    except SigningError as exc:
        raise ValueError(str(exc)) from None
    out = []
    for sysid in sysids:
        e = state.get(sysid, {})
        out.append(Signing(e.get("key", file_key), clock=clock,
                           timestamp=resume_timestamp(e["timestamp"], e["clean"]) if "timestamp" in e else 0))
    return out, path, file_key


def announce_boot(transports, personalities, sysids, gcs, signings=None) -> BootResponder:
    """HEARTBEATs (MAV_STATE_BOOT) at 1 Hz and TEMPORARILY_REJECTED for every command while the firmware
    initialises, as a real autopilot does (agents.boot); the caller stops it when the swarm is built."""
    return BootResponder(transports, [p.autopilot for p in personalities],
                         [p.custom_mode(p.boot_mode) for p in personalities], sysids, gcs,
                         signings=signings).start()


def open_transports(args, n: int) -> list:
    """Vehicle i's transport: UDP on BASE + i, TCP (a server) on TCP_BASE + 10 i, or the one serial device."""
    if args.serial is not None:
        device, baud = parse_serial_device(args.serial)
        return [SerialTransport(device, baud)]
    out = []
    try:
        for i in range(n):
            if args.tcp:
                out.append(TcpServerTransport((args.bind, args.tcp_base_port + 10 * i if args.tcp_base_port else 0)))
            else:
                out.append(UdpTransport((args.bind, args.base_port + i if args.base_port else 0)))
    except BaseException:
        for t in out:
            t.close()
        raise
    return out


def build_swarm(args, world=None):
    """The swarm of `args`; with `world` (an agents.world_clock.WorldClock) it begins at the world's current
    time, not 0 (a process joining a world that is already running)."""
    names = [s.strip().lower() for s in args.personality.split(",") if s.strip()]
    bad = [s for s in names if s not in P.PERSONALITIES]
    if not names or bad:
        raise ValueError(f"unknown personality {','.join(bad) or args.personality!r}; use ardupilot or px4")
    personalities = [P.PERSONALITIES[s] for s in names]
    off = args.index_offset
    n = args.count
    personalities = [personalities[(off + i) % len(personalities)] for i in range(n)]
    if not 1 <= args.sysid_base or args.sysid_base + n - 1 > 250:
        raise ValueError(f"sysids {args.sysid_base}..{args.sysid_base + n - 1} must lie in 1..250")
    if not 0 <= args.base_port or args.base_port + n - 1 > 65535 or (args.base_port == 0 and n > 1):
        raise ValueError("ports out of range (use --base-port 0 only with one vehicle)")
    if args.tcp and args.serial is not None:
        raise ValueError("--tcp and --serial are exclusive")
    if (args.tcp or args.serial is not None) and (args.zenoh or args.zenoh_listen or args.zenoh_config):
        raise ValueError("--tcp and --serial exclude the Zenoh options")
    if args.serial is not None and n != 1:
        raise ValueError("--serial carries one vehicle (use -n 1)")
    if args.serial is not None:
        try:
            parse_serial_device(args.serial)
        except TransportError as exc:
            raise ValueError(f"--serial: {exc}") from None
    if args.tcp and (not 0 <= args.tcp_base_port or args.tcp_base_port + 10 * (n - 1) > 65535
                     or (args.tcp_base_port == 0 and n > 1)):
        raise ValueError("TCP ports out of range (use --tcp-base-port 0 only with one vehicle)")
    if (args.tcp or args.serial is not None) and args.gcs is not None:
        raise ValueError("--gcs is for UDP: over TCP or a serial port the vehicles talk to whoever is connected")
    gcs_arg = "127.0.0.1:14550" if args.gcs is None else args.gcs
    try:
        gcs = (None if gcs_arg.lower() == "none" or args.tcp or args.serial is not None
               else parse_host_port(gcs_arg))
    except TransportError as exc:
        raise ValueError(f"--gcs: {exc} (or 'none')") from None
    if gcs is not None:
        try:
            gcs = (socket.gethostbyname(gcs[0]), gcs[1])
        except OSError:
            raise ValueError(f"cannot resolve the ground station host {gcs[0]!r}") from None
    airframe = Airframe()
    if args.airframe:
        try:
            with open(args.airframe) as f:
                fields = json.load(f)
            if not isinstance(fields, dict):
                raise ValueError("expected a JSON object of Airframe fields")
            airframe = Airframe(**{k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()})
        except (OSError, ValueError, TypeError, AirframeError) as exc:
            raise ValueError(f"airframe file {args.airframe}: {exc}") from None
    if args.physics_hz / args.control_hz != round(args.physics_hz / args.control_hz):
        raise ValueError("--physics-hz must be an integer multiple of --control-hz")
    pos0 = spawn_layout(args.layout, n, args.spacing, off)
    disturbances = []
    if args.wind is not None or args.gusts > 0:
        from sim.disturbances import DrydenGusts, WindDrag
        gusts = DrydenGusts(n, sigma_m_s=(args.gusts,) * 3, seed=args.seed) if args.gusts > 0 else None
        disturbances.append(WindDrag(n, args.wind or (0.0, 0.0, 0.0), gusts=gusts))
    for k, nz in enumerate(args.noise):
        from sim.disturbances import BandLimitedWhiteNoise
        try:
            disturbances.append(BandLimitedWhiteNoise(n, seed=args.seed + 1000 * k + 100003 * args.index_offset,
                                                      **nz))
        except ValueError as exc:
            raise ValueError(f"--noise: {exc}") from None
    signings, state_path, file_key = vehicle_signings(args, [args.sysid_base + i for i in range(n)])
    transports = []
    zlink = zenoh_link(args)
    if zlink is not None:
        gcs = zlink.gcs_address
    try:
        if zlink is not None:
            transports += [zlink.transport(args.sysid_base + i) for i in range(n)]
        else:
            transports += open_transports(args, n)
        up, down = impair.from_args(args)
        built: list = []  # the link's clock is the swarm's simulated time (0 while it boots)
        transports = [impair.impaired(t, up, down, vehicle_side=True, clock=lambda: built[0].t_s if built else 0.0,
                                      stream=args.sysid_base + i) for i, t in enumerate(transports)]
        boot = announce_boot(transports, personalities, [args.sysid_base + i for i in range(n)], gcs, signings)
        try:
            if args.boot_delay:
                time.sleep(args.boot_delay)
            from agents.swarm import SwarmConfig, SwarmSitl, build_specs
            specs = [dataclasses.replace(s, signing=signings[i]) for i, s in
                     enumerate(build_specs(n, personalities, args.sysid_base, lambda i: transports[i]))]
            config = SwarmConfig(control_hz=args.control_hz, physics_hz=args.physics_hz,
                                 home_lat_lon_alt=tuple(args.home), gcs_address=gcs,
                                 peer_timeout_s=args.peer_timeout, param_overrides=dict(args.param))
            swarm = SwarmSitl(specs, airframe=airframe, config=config, pos0_ned_m=pos0, disturbances=disturbances)
            built.append(swarm)
        finally:
            boot.stop()
        if world is not None:
            swarm.warm_up()
            swarm.start_at(world.ticks_due() * swarm.fleet.dt_s)
        swarm.take_over_boot(boot.peers, boot.held)
        swarm.signing_persistence = (SigningPersistence(state_path, swarm, file_key) if state_path is not None
                                     else None)
        return swarm
    except BaseException:
        for t in transports:
            t.close()
        if zlink is not None:
            zlink.close()
        raise


def vehicle_table(swarm) -> str:
    lines = [f"{'sysid':>5}  {'personality':<11}  {'listens on':<21}  {'sends to':<21}  {'spawn NED (m)':<18}"]
    for v in swarm.vehicles:
        t = v.endpoint.transport
        host, port = t.local_address
        gcs = v.endpoint.gcs_address
        h = swarm.home_ned_m[v.index]
        where = ("tcp " if isinstance(t, TcpServerTransport) else "") + host + ":" + str(port)
        lines.append(f"{v.sysid:>5}  {v.personality.name:<11}  {where:<21}  "
                     f"{(gcs[0] + ':' + str(gcs[1])) if gcs else '(clients only)':<21}  "
                     f"{h[0]:6.1f} {h[1]:6.1f} {h[2]:5.1f}")
    signed = [v for v in swarm.vehicles if v.endpoint.signing.active]
    if signed:
        from link.signing import key_id

        keys = sorted({key_id(v.endpoint.signing.key) for v in signed})
        lines.append(f"signing on for {len(signed)}/{swarm.n} vehicles (key {', '.join(keys)})"
                     + (f"; state {swarm.signing_persistence.path}" if swarm.signing_persistence else ""))
    return "\n".join(lines)


def status_line(swarm, rtf: float, world=None) -> str:
    t = swarm.link_totals()
    armed, flying = sum(v.armed for v in swarm.vehicles), sum(v.flying for v in swarm.vehicles)
    return (f"t={swarm.t_s:9.2f} s  x{rtf:5.2f}  armed {armed}/{swarm.n}  flying {flying}  "
            f"rx {t.rx_messages}  tx {t.tx_messages}  rejected {t.rejected} "
            f"(crc {t.bad['crc']}, trunc {t.bad['truncated']}, id {t.bad['unknown_id']}, "
            f"refused {t.refused.total}, signing {t.signing_rejected}, not-for-us {t.not_for_us})"
            + (f"  handler errors {swarm.handler_errors}: {swarm.last_handler_error}" if swarm.handler_errors else "")
            + (f"  {world.summary()}" if world is not None else ""))


def run(swarm, *, speedup: float, duration_s: float = 0.0, should_stop: Callable[[], bool] = lambda: False,
        clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep,
        status: Callable[[str], None] | None = None, status_interval_s: float = 1.0,
        after_step: Callable[[], None] | None = None, world=None) -> float:
    """Step the swarm, paced at `speedup` simulated seconds per wall second (0 = unpaced), until `should_stop()`
    or `duration_s` of simulated time (0 = forever); `after_step()` after each step (the signing state's saver).
    With `world` (an `agents.world_clock.WorldClock`, whose clock replaces `clock`) the swarm keeps the world's
    time: it joins it at the first step and catches up by stepping when behind.  Returns the achieved real-time
    factor."""
    with RealtimeGc():
        return _run_paced(swarm, speedup=speedup, duration_s=duration_s, should_stop=should_stop, clock=clock,
                          sleep=sleep, status=status, status_interval_s=status_interval_s, after_step=after_step,
                          world=world)


def _run_paced(swarm, *, speedup, duration_s, should_stop, clock, sleep, status, status_interval_s,
               after_step=None, world=None) -> float:
    dt = swarm.fleet.dt_s
    if world is not None:
        clock = world.clock
    max_lag_s = max(0.02, 4.0 * dt / speedup) if speedup > 0 else 0.0
    w0, s0 = clock(), swarm.t_s
    last_status = w0
    st0_w, st0_s = w0, s0
    rtf = 0.0
    while not should_stop():
        if duration_s and swarm.t_s >= duration_s - 1e-9:
            break
        if world is not None:
            # the world's time: tick k at its wall instant or, when behind (late start, stalled host), at once,
            # back to back until caught up; never before (agents/world_clock.py)
            k = round(swarm.t_s / dt) + 1
            now = clock()
            due = world.wall_of_tick(k)
            if now < due:
                sleep(min(due - now, 0.05))
                continue
            world.note_step(k, now)
        elif speedup > 0:
            target = w0 + (swarm.t_s + dt - s0) / speedup
            now = clock()
            if now < target:
                sleep(min(target - now, 0.05))
                continue
            if now - target > max_lag_s:
                # Behind (the host stalled, or the speedup is more than the CPU holds): never burst to catch
                # up, since a burst runs the vehicles without their ground station's commands.  Simulated time
                # simply pauses with the host, which no client can tell from its timestamps.
                w0, s0 = now, swarm.t_s
        swarm.step()
        if after_step is not None:
            after_step()
        if status is not None:
            now = clock()
            if now - last_status >= status_interval_s:
                rtf = (swarm.t_s - st0_s) / max(now - st0_w, 1e-9)
                status(status_line(swarm, rtf, world))
                last_status, st0_w, st0_s = now, now, swarm.t_s
    now = clock()
    return (swarm.t_s - s0) / max(now - w0, 1e-9)


def _run_sharded(args, argv) -> int:
    """--processes K: K child processes, each a contiguous block of vehicles (its own sysids and ports)."""
    k = min(args.processes, args.count)
    sizes = [args.count // k + (1 if j < args.count % k else 0) for j in range(k)]
    children = []
    off = 0
    base = [a for a in argv if a]
    # one world clock for every shard (agents/world_clock.py): the epoch is picked once, here
    epoch = args.world_epoch if args.world_epoch is not None else time.time()
    world = ["--world-epoch", repr(epoch)] if args.speedup > 0 else []
    for j, size in enumerate(sizes):
        cmd = [sys.executable, "-m", "agents.cli", *base, *world, "--processes", "1", "--count", str(size),
               "--sysid-base", str(args.sysid_base + off), "--base-port", str(args.base_port + off),
               "--index-offset", str(args.index_offset + off)]
        if args.tcp:
            cmd += ["--tcp-base-port", str(args.tcp_base_port + 10 * off)]
        children.append(subprocess.Popen(cmd))
        off += size
    stop = {"flag": False}

    def on_signal(signum, frame):
        stop["flag"] = True
        for c in children:
            if c.poll() is None:
                c.send_signal(signal.SIGTERM)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        codes = [c.wait() for c in children]
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    return 0 if all(c == 0 for c in codes) or stop["flag"] else max(codes)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = make_parser().parse_args(argv)
    if args.processes > 1 and args.count > 1:
        if args.zenoh_listen:
            print("swarm-sitl: error: --zenoh-listen needs --processes 1 (shards cannot share a listener; "
                  "connect them to a swarm-router instead)", file=sys.stderr)
            return 2
        return _run_sharded(args, argv)
    stop = {"flag": False}

    def on_signal(signum, frame):
        stop["flag"] = True

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}  # also during the build
    try:
        world = None
        if args.world_epoch is not None:
            if args.speedup <= 0:
                raise ValueError("--world-epoch needs a paced run (--speedup > 0)")
            from agents.world_clock import WorldClock
            world = WorldClock(args.world_epoch, args.speedup, 1.0 / args.control_hz)
        swarm = build_swarm(args, world)
    except (ValueError, TransportError) as exc:
        # a bad argument value (ValueError) exits 2, as argparse does; a setup error (a port in use) exits 1
        print(f"swarm-sitl: error: {exc}", file=sys.stderr)
        for s, h in old.items():
            signal.signal(s, h)
        return 1 if isinstance(exc, TransportError) else 2
    tty = sys.stdout.isatty()
    out = sys.stdout

    def status(line: str) -> None:
        if tty:
            out.write("\r" + line[: os.get_terminal_size().columns - 1] + "\033[K")
        else:
            out.write(line + "\n")
        out.flush()

    try:
        if not args.quiet:
            out.write(vehicle_table(swarm) + "\n")
            out.flush()
        persist = swarm.signing_persistence
        rtf = run(swarm, speedup=args.speedup, duration_s=args.duration, should_stop=lambda: stop["flag"],
                  status=None if args.quiet else status, status_interval_s=args.status_interval or 1.0,
                  after_step=persist.poll if persist is not None else None, world=world)
        if not args.quiet:
            out.write(("\n" if tty else "") + status_line(swarm, rtf, world) + "\n")
            refused = swarm.link_totals().refused.nonzero()
            if refused:
                out.write("swarm-sitl: refused by reason: " + ", ".join(f"{k} {n}" for k, n in refused.items()) + "\n")
        impaired = impair.summary([v.endpoint.transport for v in swarm.vehicles], vehicle_side=True)
        if impaired is not None:  # what --link-impair did, even with --quiet: the proof it reached the links
            out.write(f"swarm-sitl: {impaired}\n")
        out.flush()
    finally:
        try:
            if swarm.signing_persistence is not None:
                swarm.signing_persistence.save(clean=True)
        except OSError as exc:
            print(f"swarm-sitl: error: cannot save the signing state: {exc}", file=sys.stderr)
        swarm.close()
        for s, h in old.items():
            signal.signal(s, h)
    return 0


if __name__ == "__main__":
    sys.exit(main())
