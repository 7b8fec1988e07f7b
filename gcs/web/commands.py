"""swarm-gcs's web subcommands and options: `watch` (listen-only), `replay`, and `--web` on run and console."""
from __future__ import annotations

import math
import threading
import time
from pathlib import Path

from gcs.web import WebError
from gcs.web.server import parse_web_address

WEB_HELP = "serve the live web view on [HOST:]PORT (default host 127.0.0.1; port 0: any free port)"


def add_web_option(sp, required: bool = False) -> None:
    sp.add_argument("--web", metavar="[HOST:]PORT", required=required, default=None, help=WEB_HELP)


def start_view(station, address: str, *, mission=None, kind: str = "live", commands: bool = True):
    """A started WebView on `address`, or WebError (one line)."""
    from gcs.web.view import WebView

    host, port = parse_web_address(address)
    return WebView(station, host=host, port=port, mission=mission, kind=kind, commands=commands).start()


def add_subcommands(sub, common, signing=None) -> None:
    w = sub.add_parser("watch", help="serve the web view of any MAVLink swarm, sending nothing (listen-only)")
    common(w)
    if signing is not None:
        signing(w)  # a signed swarm is watched through its key: forged and unsigned telemetry is never shown
    add_web_option(w, required=True)
    w.add_argument("--request-streams", type=float, default=0.0, metavar="HZ",
                   help="ask each vehicle once for LOCAL_POSITION_NED and ATTITUDE_QUATERNION at HZ, SYS_STATUS "
                        "at 2 Hz and its HOME_POSITION (default 0: send nothing at all)")
    w.add_argument("--heartbeat", action="store_true",
                   help="send a 1 Hz GCS HEARTBEAT (off by default: it would hide the real GCS's loss from the "
                        "vehicles' GCS failsafe)")
    w.add_argument("--duration", type=float, default=0.0, metavar="S", help="stop after S wall seconds (0: Ctrl-C)")
    r = sub.add_parser("replay", help="replay a recorded flight (flight.tlog) in the web view")
    r.add_argument("tlog", type=Path, help="a .tlog (swarm-gcs run writes DIR/flight.tlog)")
    add_web_option(r, required=True)
    r.add_argument("--speed", type=float, default=1.0, help="initial speed (default 1)")
    r.add_argument("--play", action="store_true", help="start playing at once")
    r.add_argument("--duration", type=float, default=0.0, metavar="S", help="stop after S wall seconds (0: Ctrl-C)")


class _Stop:
    def __init__(self, duration_s: float) -> None:
        self.t_end = time.monotonic() + duration_s if duration_s > 0 else math.inf
        self.event = threading.Event()

    def __call__(self) -> bool:
        return self.event.is_set() or time.monotonic() >= self.t_end


def watch_command(args, stop=None) -> int:
    """Listen-only: discover, decode and show; send only what --request-streams / --heartbeat ask for."""
    from gcs.link import DEFAULT_CONNECTION, GcsLink, open_signing
    from gcs.station import Station

    if args.request_streams < 0 or args.request_streams > 400:
        raise WebError(f"--request-streams must be within 0..400 Hz, got {args.request_streams:g}")
    signing = open_signing(getattr(args, "signing_key", None), allow_unsigned=getattr(args, "allow_unsigned", False))
    link = GcsLink.open(args.connect or [DEFAULT_CONNECTION], sysid=args.sysid, signing=signing)
    st = Station(link, lost_timeout_s=args.lost_timeout, heartbeat_period_s=1.0 if args.heartbeat else None)
    stop = stop or _Stop(args.duration)
    try:
        view = start_view(st, args.web, kind="watch", commands=False)
    except WebError:
        st.close()
        raise
    print(f"swarm-gcs watch on {', '.join(str(c.spec) for c in link.channels)}: listen-only"
          + (f", stream requests at {args.request_streams:g} Hz" if args.request_streams else ", sending nothing"),
          flush=True)
    asked: set[int] = set()
    try:
        while not stop():
            st.poll()
            if args.request_streams:
                for v in st.fleet.by_slot:
                    if v.sysid not in asked:
                        asked.add(v.sysid)
                        request_streams(st, v, args.request_streams)
            view.tick()
            st.wait(0.02)
    except KeyboardInterrupt:
        pass
    finally:
        view.close()
        st.close()
    c = link.counters
    print(f"swarm-gcs watch: {len(st.fleet)} vehicles heard, {c.frames_received} frames received, "
          f"{c.frames_sent} sent", flush=True)
    if signing is not None:
        from gcs.cli import signing_summary

        print(f"  signing: {signing_summary(link)}", flush=True)
    return 0


def request_streams(st, v, hz: float) -> None:
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    st.send_message_interval(v, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, hz)
    st.send_message_interval(v, mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, hz)
    st.send_message_interval(v, mavlink.MAVLINK_MSG_ID_SYS_STATUS, 2.0)
    # and once its home, which places it in the fleet's common NED frame (else it shows in its own local frame)
    st.send_command_long(v, mavlink.MAV_CMD_REQUEST_MESSAGE, (float(mavlink.MAVLINK_MSG_ID_HOME_POSITION),))


def replay_command(args, stop=None, on_ready=None) -> int:
    from gcs.web.replay import Player, load, make_server

    if not (math.isfinite(args.speed) and 0.01 <= args.speed <= 1000):
        raise WebError(f"--speed must be within 0.01..1000, got {args.speed:g}")
    host, port = parse_web_address(args.web)
    rec = load(args.tlog)
    server = make_server(host, port).start()
    print(f"swarm-gcs replay {args.tlog}: {rec.end_s:.1f} s, {len(rec.frames[-1].sysid)} vehicles, "
          f"{rec.decoded} messages ({rec.bad} bad bytes skipped); web view {server.url} (read-only)", flush=True)
    player = Player(rec, server, speed=args.speed, playing=args.play)
    stop = stop or _Stop(args.duration)
    if on_ready is not None:
        on_ready(server, player)
    try:
        while not stop():
            player.tick()
            time.sleep(0.02)  # the replay's pacing (wall clock): nothing else runs here
    except KeyboardInterrupt:
        pass
    finally:
        server.close()
    return 0


def finish_view(station, view, max_wall_s: float = 5.0) -> None:
    """After a mission ends: keep the loop turning while a command from the page (hold, RTL) is confirmed."""
    t_end = time.monotonic() + max_wall_s
    while view.busy() and time.monotonic() < t_end:
        station.poll()
        view.tick()
        station.wait(0.02)
    view.tick()
