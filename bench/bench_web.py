"""The web view's cost to the ground station, and whether the page keeps up.

    python -m bench.bench_web --out bench/results/web.json [--quick] [--sizes 3,50,250] [--client chromium|ws]

For each N the fleet load of bench_gcs (N fake vehicles over UDP on 127.0.0.1, the GCS's real code path, stepped
in turn, as fast as the machine goes) runs twice in the same process: without the web view, and with it and
one page open (a headless Chromium on the page, or with --client ws a WebSocket client in another process).
Timed is the GCS thread only (time.thread_time around poll + mission step + the view's hook, which builds the
snapshots); the server thread's CPU (JSON encoding, sending) is read from its own thread clock.  The snapshots
are paced by the wall clock at the view's 20 Hz.  Reported:

* GCS-thread CPU per vehicle-update with and without the page, and their ratio (the control loop's own cost);
* server-thread CPU per vehicle-update, and the ratio (GCS + server) / GCS without the page: the whole cost
  on a machine whose cores are shared (the GIL makes the two threads take turns);
* updates per second the page received (its own count over wall seconds), and the snapshots dropped for it.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

from bench import write_json
from bench.bench_gcs import fleet_load
from gcs.web.view import WebView

ROOT = Path(__file__).resolve().parents[1]
WS_CLIENT = r"""
import json, sys, time
from websockets.sync.client import connect
n = 0
with connect(sys.argv[1], open_timeout=10) as ws:
    t_end = None
    while True:
        try:
            msg = json.loads(ws.recv(timeout=float(sys.argv[2])))
        except TimeoutError:
            break
        if msg.get("type") == "snapshot":
            n += 1
            if n == 1:
                t0 = time.monotonic()
print(json.dumps({"snapshots": n, "seconds": time.monotonic() - t0 if n else 0.0}))
"""


class _Client:
    """One page on the view: Chromium (the real thing) or a WebSocket client process."""

    def __init__(self, kind: str, url: str) -> None:
        self.kind = kind
        if kind == "chromium":
            sys.path.insert(0, str(ROOT))
            from tests.web_browser import Page, chromium

            self._cm = chromium()
            ctx = self._cm.__enter__()
            self.page = Page(ctx, url)
            self.page.wait("() => window.quadswarm.snapshots > 0", timeout_s=30.0)
            self.n0, self.t0 = self.page.js("window.quadswarm.snapshots"), time.monotonic()
        else:
            self.proc = subprocess.Popen([sys.executable, "-c", WS_CLIENT, url.replace("http", "ws") + "ws", "2.0"],
                                         stdout=subprocess.PIPE, text=True)

    def before_close(self) -> None:
        """Chromium: read the page's own count of updates and close it (while the view still serves)."""
        if self.kind == "chromium":
            n = self.page.js("window.quadswarm.snapshots") - self.n0
            dt = time.monotonic() - self.t0
            errors = self.page.errors
            self.page.close()
            self._cm.__exit__(None, None, None)
            if errors:
                raise RuntimeError(f"page errors: {errors}")
            self.result = (n / dt, n)

    def after_close(self) -> None:
        """The WebSocket client ends when the view stops: its count."""
        if self.kind != "chromium":
            out, _ = self.proc.communicate(timeout=30)
            r = json.loads(out.strip().splitlines()[-1])
            self.result = ((r["snapshots"] / r["seconds"] if r["seconds"] > 0 else 0.0), r["snapshots"])


def with_web(n: int, rate_hz: float, ticks: int, client: str) -> dict:
    state: dict = {}

    def attach(st, m):
        view = WebView(st, mission=lambda: m, wall_clock=time.monotonic).start(out=lambda s: None)
        state["view"] = view
        view.tick()  # a first snapshot for the page to load
        state["client"] = _Client(client, view.server.url)
        thread = view.server._thread
        cid = time.pthread_getcpuclockid(thread.ident)
        state["srv_cpu0"] = time.clock_gettime(cid)
        state["cid"] = cid
        state["t0"] = time.monotonic()

        def detach():
            state["srv_cpu"] = time.clock_gettime(state["cid"]) - state["srv_cpu0"]
            state["wall_s"] = time.monotonic() - state["t0"]
            c = state["client"]
            c.before_close()
            state["counters"] = dict(view.server.counters)
            state["snapshots_built"] = view.snapshots
            view.close()
            c.after_close()
            state["rate"] = c.result

        def tick():
            c0 = time.thread_time()
            view.tick()
            state["tick_cpu"] = state.get("tick_cpu", 0.0) + time.thread_time() - c0

        return tick, detach

    r = fleet_load(n, rate_hz, ticks, attach=attach, cpu_clock=time.thread_time)
    if "error" in r:
        return r
    ups, got = state["rate"]
    r.update({"server_cpu_us_per_vehicle_update": 1e6 * state["srv_cpu"] / max(r["vehicle_updates"], 1),
              "view_hook_cpu_us_per_vehicle_update": 1e6 * state.get("tick_cpu", 0.0) / max(r["vehicle_updates"], 1),
              "view_hook_cpu_us_per_snapshot": 1e6 * state.get("tick_cpu", 0.0) / max(state["snapshots_built"], 1),
              "page_updates_per_s": ups, "page_updates": got, "snapshots_built": state["snapshots_built"],
              "snapshots_dropped": state["counters"]["dropped"], "loop_wall_s": state["wall_s"],
              # the page can get at most one update per loop turn: here the fake vehicles are stepped in the
              # same loop, so a turn takes far longer than the GCS's own (see real_time for the GCS alone)
              "loop_turns_per_s": r["ticks"] / state["wall_s"]})
    return r


def fake_swarm_process(n: int, gcs_port: int, rate_hz: float, seconds: float) -> None:
    """(a child process) N fake vehicles paced at wall time, sending to the GCS on 127.0.0.1:gcs_port."""
    from gcs.testing import FakeSwarm
    from link.transport import UdpTransport
    from scenarios.mission import build_plan

    spec = _fleet_spec(n)
    swarm = FakeSwarm([UdpTransport(("127.0.0.1", 0)) for _ in range(n)], ("127.0.0.1", gcs_port),
                      spawn_ned_m=build_plan(spec).spawn_ned_m)
    dt = 1.0 / rate_hz
    t0 = time.monotonic()
    k = 0
    while time.monotonic() - t0 < seconds:
        swarm.step(dt)
        k += 1
        delay = t0 + k * dt - time.monotonic()
        if delay > 0:
            time.sleep(delay)  # pacing at wall time (a benchmark's vehicles, not a test)
        elif delay < -0.1:
            k = int((time.monotonic() - t0) / dt)  # behind: never burst to catch up
    print(json.dumps({"steps": k, "seconds": time.monotonic() - t0, "sim_s": swarm.t_s}), flush=True)


def _fleet_spec(n: int):
    from scenarios.spec import load

    return load("paper-s1").replace(n_vehicles=n, shape="triangle" if n <= 3 else "circle", spacing_m=2.0,
                                    control_hz=200.0, physics_hz=400.0)


def real_time(n: int, rate_hz: float, seconds: float, page: str | None) -> dict:
    """The GCS loop as swarm-gcs run turns it (event-driven, real wall clock) against N fake vehicles in their own
    process paced at wall time, with or without a page: vehicle-updates handled per second, GCS-thread CPU per
    vehicle-update, the command lag in the vehicles' time, and the page's updates per second."""
    import numpy as np

    from gcs.link import GcsLink
    from gcs.mission import Mission, MissionConfig, Phase
    from gcs.station import Station

    link = GcsLink.open(["udpin:127.0.0.1:0"])
    port = link.channels[0].transport.local_address[1]
    st = Station(link, lost_timeout_s=5.0, wall_timeout_s=60.0)
    m = Mission(st, _fleet_spec(n), MissionConfig(control_hz=rate_hz, telemetry_hz=25.0, wait_timeout_s=60.0,
                                                  setup_timeout_s=60.0))
    child = subprocess.Popen([sys.executable, "-m", "bench.bench_web", "--fake-swarm", str(n), str(port),
                              str(rate_hz), str(seconds + 90.0)], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    view = client = None
    try:
        t_end = time.monotonic() + 90.0
        while not (m.phase == Phase.FLY and m.mission_time() > 0.5) and not m.finished and time.monotonic() < t_end:
            fresh = st.poll()
            m.step(fresh)
            if not fresh:
                st.wait(0.02)
        if m.phase != Phase.FLY:
            c = link.counters
            return {"n": n, "error": m.error or f"not flying ({m.phase.value})", "fleet_events": list(st.fleet.events)[-5:],
                    "frames_received": c.frames_received, "bad_frames": c.bad_frames}
        if page is not None:
            view = WebView(st, mission=lambda: m).start(out=lambda s: None)
            view.tick()
            client = _Client(page, view.server.url)
        lag0 = len(m.rec.latency_s)
        cpu = 0.0
        updates = 0
        t0 = time.monotonic()
        while time.monotonic() - t0 < seconds and not m.finished:
            c0 = time.thread_time()
            fresh = st.poll()
            m.step(fresh)
            if view is not None:
                view.tick()
            cpu += time.thread_time() - c0
            updates += len(fresh)
            if not fresh:
                st.wait(0.02)
        wall = time.monotonic() - t0
        lag = np.array(m.rec.latency_s[lag0:] or [np.nan])
        out = {"n": n, "page": page, "seconds": wall, "vehicle_updates_per_s": updates / wall,
               "cpu_us_per_vehicle_update": 1e6 * cpu / max(updates, 1), "gcs_thread_cpu_share": cpu / wall,
               "command_lag_p50_ms": 1e3 * float(np.percentile(lag, 50)),
               "command_lag_p99_ms": 1e3 * float(np.percentile(lag, 99)), "phase": m.phase_label()}
        if client is not None:
            client.before_close()
            out["snapshots_dropped"] = view.server.counters["dropped"]
            view.close()
            view = None
            client.after_close()
            out["page_updates_per_s"], out["page_updates"] = client.result
        return out
    finally:
        if view is not None:
            view.close()
        child.kill()
        child.wait(10)
        st.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench_web")
    p.add_argument("--out", type=Path, default=Path("bench/results/web.json"))
    p.add_argument("--quick", action="store_true", help="fewer ticks")
    p.add_argument("--sizes", default="3,50,250")
    p.add_argument("--rate", type=float, default=50.0)
    p.add_argument("--repeat", type=int, default=2, help="runs of each variant, alternated (the least is kept)")
    p.add_argument("--client", choices=("chromium", "ws"), default="chromium" if os.path.exists("/usr/bin/chromium")
                   else "ws")
    p.add_argument("--realtime-n", type=int, default=250, help="N of the real-time part (0: skip it)")
    p.add_argument("--realtime-s", type=float, default=10.0, help="wall seconds of each real-time run")
    p.add_argument("--fake-swarm", nargs=4, default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.fake_swarm:
        n, port, hz, secs = args.fake_swarm
        fake_swarm_process(int(n), int(port), float(hz), float(secs))
        return 0
    sizes = [int(x) for x in args.sizes.split(",") if x.strip()]
    rows = []
    for n in sizes:
        ticks = (100 if args.quick else 300) if n <= 50 else (60 if args.quick else 150)
        # alternated and repeated, the least of each kept: the machine is shared, and noise only adds
        runs = [(fleet_load(n, args.rate, ticks, cpu_clock=time.thread_time),
                 with_web(n, args.rate, ticks, args.client)) for _ in range(args.repeat)]
        base = min((b for b, _ in runs), key=lambda r: r.get("cpu_us_per_vehicle_update", float("inf")))
        web = min((w for _, w in runs), key=lambda r: r.get("cpu_us_per_vehicle_update", float("inf")))
        row = {"n": n, "rate_hz": args.rate, "ticks": ticks, "client": args.client, "without": base, "with": web}
        if "error" not in base and "error" not in web:
            b, w = base["cpu_us_per_vehicle_update"], web["cpu_us_per_vehicle_update"]
            row["gcs_thread_ratio"] = w / b
            row["total_ratio"] = (w + web["server_cpu_us_per_vehicle_update"]) / b
        rows.append(row)
        print(json.dumps(row), flush=True)
    print()
    print(f"{'N':>4} {'us/upd no page':>15} {'us/upd page':>12} {'ratio':>6} {'hook us/snap':>12} "
          f"{'server us/upd':>14} {'total ratio':>11} {'page upd/s':>10} {'turns/s':>8} {'dropped':>8}")
    for r in rows:
        if "gcs_thread_ratio" not in r:
            print(f"{r['n']:>4} error: {r['without'].get('error') or r['with'].get('error')}")
            continue
        w = r["with"]
        print(f"{r['n']:>4} {r['without']['cpu_us_per_vehicle_update']:>15.1f} {w['cpu_us_per_vehicle_update']:>12.1f} "
              f"{r['gcs_thread_ratio']:>6.2f} {w['view_hook_cpu_us_per_snapshot']:>12.0f} "
              f"{w['server_cpu_us_per_vehicle_update']:>14.1f} {r['total_ratio']:>11.2f} "
              f"{w['page_updates_per_s']:>10.1f} {w['loop_turns_per_s']:>8.1f} {w['snapshots_dropped']:>8}")
    rt = []
    if args.realtime_n:
        for page in (None, args.client, None, args.client):
            r = real_time(args.realtime_n, args.rate, args.realtime_s, page)
            rt.append(r)
            print(json.dumps(r), flush=True)
        print(f"\nreal time, N = {args.realtime_n} fake vehicles in another process at {args.rate:g} Hz, "
              f"{args.realtime_s:g} s each:")
        print(f"{'page':>9} {'veh-upd/s':>10} {'us/upd':>7} {'GCS CPU':>8} {'lag p50 ms':>10} {'p99 ms':>7} "
              f"{'page upd/s':>10}")
        for r in rt:
            if "error" in r:
                print(f"  error: {r['error']}")
                continue
            print(f"{r['page'] or 'none':>9} {r['vehicle_updates_per_s']:>10.0f} {r['cpu_us_per_vehicle_update']:>7.1f} "
                  f"{100 * r['gcs_thread_cpu_share']:>7.0f}% {r['command_lag_p50_ms']:>10.1f} "
                  f"{r['command_lag_p99_ms']:>7.1f} {r.get('page_updates_per_s', float('nan')):>10.1f}")
    result = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "load_avg": os.getloadavg()},
              "rows": rows, "real_time": rt}
    write_json(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
