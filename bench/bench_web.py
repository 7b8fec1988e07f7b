"""The web view's cost to the ground station, and whether the page keeps up.

    python -m bench.bench_web --out bench/results/web.json [--quick] [--sizes 3,50,250] [--client chromium|ws]

For each N the fleet load of bench_gcs (N fake vehicles over UDP on 127.0.0.1, the GCS's real code path, stepped
in turn, as fast as the machine goes) runs twice in the same process: without the web view, and with it and
one page open (a headless Chromium on the page, or with --client ws a WebSocket client in another process).
Timed is the GCS thread only (time.thread_time around poll + mission step + the view's hook, which samples and
builds the snapshots and times that itself: WebView.cpu_s); the server thread's CPU (encoding, sending) is read
from its own thread clock.  The snapshots are paced by the wall clock at the view's rate (20 Hz, 15 above 100
vehicles; --view-hz for the real-time part).  Reported:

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
import threading
import time
from pathlib import Path

from bench import write_json
from bench.bench_gcs import fleet_load
from gcs.web.view import WebView

ROOT = Path(__file__).resolve().parents[1]
WS_CLIENT = r"""
import json, sys, time
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect
n = 0
with connect(sys.argv[1], open_timeout=10) as ws:
    while True:
        try:
            msg = ws.recv(timeout=float(sys.argv[2]))
        except (TimeoutError, ConnectionClosed):
            break
        if isinstance(msg, bytes):  # a snapshot (text: hello, replies)
            ws.send('{"type": "ack"}')
            n += 1
            if n == 1:
                t0 = time.monotonic()
print(json.dumps({"snapshots": n, "seconds": time.monotonic() - t0 if n else 0.0}))
"""


def _chromium_cpu_s() -> float:
    """CPU seconds so far (user + system) of this process's descendants named chrom* (the browser's processes:
    browser, renderer, GPU/compositor, utility), from /proc; 0 where there is none."""
    tick = os.sysconf("SC_CLK_TCK")
    parent, cpu, name = {}, {}, {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                st = f.read()
        except OSError:
            continue
        head, rest = st.rsplit(")", 1)
        fields = rest.split()
        pid = int(d)
        name[pid] = head.split("(", 1)[1]
        parent[pid] = int(fields[1])
        cpu[pid] = (int(fields[11]) + int(fields[12])) / tick
    me = os.getpid()

    def ours(pid: int) -> bool:
        while pid > 1:
            pid = parent.get(pid, 0)
            if pid == me:
                return True
        return False

    return sum(c for pid, c in cpu.items() if name[pid].startswith("chrom") and ours(pid))


class _Client:
    """One page on the view: Chromium (the real thing) or a WebSocket client process."""

    def __init__(self, kind: str, url: str) -> None:
        self.kind = kind
        self.busy_ms = float("nan")  # the page's own main-thread time (handling and drawing), Chromium only
        if kind == "chromium":
            sys.path.insert(0, str(ROOT))
            from tests.web_browser import Page, chromium

            self._cm = chromium()
            ctx = self._cm.__enter__()
            self.page = Page(ctx, url)
            self.page.wait("() => window.quadswarm.snapshots > 0", timeout_s=30.0)
            self.n0, self.busy0 = self.page.js("[window.quadswarm.snapshots, window.quadswarm.busyMs]")
            self.t0 = time.monotonic()
        else:
            self.proc = subprocess.Popen([sys.executable, "-c", WS_CLIENT, url.replace("http", "ws") + "ws", "2.0"],
                                         stdout=subprocess.PIPE, text=True)

    def before_close(self) -> None:
        """Chromium: read the page's own count of updates and close it (while the view still serves)."""
        if self.kind == "chromium":
            n, busy = self.page.js("[window.quadswarm.snapshots, window.quadswarm.busyMs]")
            n -= self.n0
            self.busy_ms = busy - self.busy0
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
        state["srv_cpu0"] = _thread_cpu_s(view)
        state["t0"] = time.monotonic()

        def detach():
            state["srv_cpu"] = _thread_cpu_s(view) - state["srv_cpu0"]
            state["wall_s"] = time.monotonic() - state["t0"]
            c = state["client"]
            c.before_close()
            state["counters"] = dict(view.server.counters)
            state["snapshots_built"] = view.snapshots
            state["view_cpu_s"] = view.cpu_s
            view.close()
            c.after_close()
            state["rate"] = c.result

        def tick():  # (once per turn of the loop: fleet_load turns it until a tick's telemetry is read)
            c0 = time.thread_time()
            view.tick()
            state["tick_cpu"] = state.get("tick_cpu", 0.0) + time.thread_time() - c0
            state["turns"] = state.get("turns", 0) + 1

        return tick, detach

    r = fleet_load(n, rate_hz, ticks, attach=attach, cpu_clock=time.thread_time)
    if "error" in r:
        return r
    ups, got = state["rate"]
    r.update({"server_cpu_us_per_vehicle_update": 1e6 * state["srv_cpu"] / max(r["vehicle_updates"], 1),
              "view_hook_cpu_us_per_vehicle_update": 1e6 * state.get("tick_cpu", 0.0) / max(r["vehicle_updates"], 1),
              "view_hook_cpu_us_per_snapshot": 1e6 * state.get("tick_cpu", 0.0) / max(state["snapshots_built"], 1),
              # sampling and building (the view's own thread clock)
              "view_cpu_us_per_snapshot": 1e6 * state["view_cpu_s"] / max(state["snapshots_built"], 1),
              "page_updates_per_s": ups, "page_updates": got, "snapshots_built": state["snapshots_built"],
              "snapshots_dropped": state["counters"]["dropped"], "loop_wall_s": state["wall_s"],
              # the page can get at most one update per loop turn: here the fake vehicles are stepped in the
              # same loop, so the turns come far less often than the GCS's own (see real_time for the GCS alone)
              "loop_turns_per_s": state.get("turns", 0) / state["wall_s"],
              "ticks_per_s": r["ticks"] / state["wall_s"]})
    return r


def page_alone(n: int, rate_hz: float, seconds: float, client: str) -> dict:
    """The page's side alone: snapshots of N flying fake vehicles (taken from bench_gcs's fleet load in lockstep,
    20 per second of flight) are published at `rate_hz` of wall time from a thread, in a loop; reported are the
    updates per second the page takes (it acknowledges each once drawn) and its own main-thread ms per update."""
    snaps: list = []

    def attach(st, m):
        from gcs.web.snapshot import SnapshotBuilder

        b = SnapshotBuilder(st, lambda: m)

        def tick():
            if len(snaps) < 200 and st.fleet.t_s * 20 >= len(snaps):  # (fleet time 0 at the first frame)
                b.sample()
                snaps.append(b.build())
        return tick, b.close

    r = fleet_load(n, 50.0, 500, attach=attach)
    if "error" in r or not snaps:
        return {"n": n, "error": r.get("error", "no snapshot")}
    from gcs.web.server import WebServer
    from gcs.web.snapshot import Encoder

    srv = WebServer("127.0.0.1", 0, encode=Encoder(), rate_hz=rate_hz).start()
    stop = threading.Event()

    def feed():
        k = 0
        while not stop.wait(1.0 / rate_hz):  # a benchmark's pacing at wall time
            srv.publish(snaps[k % len(snaps)])
            k += 1

    th = threading.Thread(target=feed, daemon=True)
    th.start()
    try:
        c = _Client(client, srv.url)
        chrome0, t0 = _chromium_cpu_s(), time.monotonic()
        time.sleep(seconds)  # the page runs on its own meanwhile (a benchmark, not a test)
        chrome_s, wall_s = _chromium_cpu_s() - chrome0, time.monotonic() - t0
        c.before_close()
        cpu_s = _thread_cpu_s(srv)
    finally:
        stop.set()
        th.join(5)
        srv.close()
    c.after_close()
    return {"n": n, "published_hz": rate_hz, "snapshots": len(snaps), "page_updates_per_s": c.result[0],
            "page_updates": c.result[1], "page_ms_per_update": c.busy_ms / max(c.result[1], 1),
            "server_cpu_ms_per_update": 1e3 * cpu_s / max(srv.counters["sent"], 1),
            "chromium_cpu_share": chrome_s / wall_s,  # of one core, all its processes
            "chromium_cpu_ms_per_update": 1e3 * chrome_s / max(c.result[1], 1),
            "bytes_per_update": _steady_bytes(snaps[-1])}


def _steady_bytes(snap) -> int:
    """The size of a snapshot's message to a client that has everything but its columns (the usual update)."""
    from gcs.web.snapshot import Encoder

    enc = Encoder()
    client: dict = {}
    enc(snap, client)  # the first: everything
    enc._base = (None, "", "", b"")  # as if a new snapshot with the same history, path, events and columns
    return len(enc(snap, client))


def _thread_cpu_s(obj) -> float:
    """CPU seconds so far of the server thread of a view (or of a server)."""
    srv = getattr(obj, "server", obj)
    return time.clock_gettime(time.pthread_getcpuclockid(srv._thread.ident))


def _paced(swarm, dt: float, seconds: float, out_fd: int) -> None:
    """(the forked child) step the fake vehicles at wall time for `seconds`, then report on out_fd."""
    t0 = time.monotonic()
    k = behind = 0
    while time.monotonic() - t0 < seconds:
        swarm.step(dt)
        k += 1
        delay = t0 + k * dt - time.monotonic()
        if delay > 0:
            time.sleep(delay)  # pacing at wall time (a benchmark's vehicles, not a test)
        elif delay < -0.1:
            behind += 1
            k = int((time.monotonic() - t0) / dt)  # behind: never burst to catch up
    os.write(out_fd, json.dumps({"steps": k, "seconds": time.monotonic() - t0, "behind": behind}).encode())


def real_time(n: int, rate_hz: float, seconds: float, page: str | None, telemetry_hz: float = 25.0,
              lean: bool = True, view_hz: float | None = None) -> dict:
    """The GCS loop as swarm-gcs run turns it (event-driven, real wall clock) against N fake vehicles paced at
    wall time in their own process, with or without a page: vehicle-updates handled per second, GCS-thread CPU
    per vehicle-update, the command lag, and the page's updates per second.

    The set-up (discovery, parameters, arming, take-off) runs in lockstep in this process, as in fleet_load (at
    N = 250 over real time it overflows the GCS's socket and times out on a loaded machine); once the swarm
    flies, the process forks: the child steps the fake vehicles at wall time, the parent is the GCS."""
    r = fleet_load(n, rate_hz, 0, cpu_clock=time.thread_time, telemetry_hz=telemetry_hz, lean=lean,
                   handover=lambda st, m, swarm, clock: _real_time(st, m, swarm, clock, seconds, page, view_hz))
    r.setdefault("n", n)
    r["lean"] = lean
    return r


def _real_time(st, m, swarm, clock: list, seconds: float, page: str | None, view_hz: float | None = None) -> dict:
    import numpy as np

    rate_hz = m.cfg.control_hz
    offset = clock[0] - time.monotonic()  # the station's wall clock runs on from the set-up's simulated time
    r_fd, w_fd = os.pipe()
    pid = os.fork()
    if pid == 0:  # the vehicles
        os.close(r_fd)
        try:
            _paced(swarm, 1.0 / rate_hz, seconds + 60.0, w_fd)
        finally:
            os._exit(0)
    os.close(w_fd)
    for t in swarm.transports:
        t.close()  # the child's now
    view = client = None
    try:
        if page is not None:
            view = WebView(st, mission=lambda: m, rate_hz=view_hz).start(out=lambda s: None)
            view.tick()
            client = _Client(page, view.server.url)
            srv0 = _thread_cpu_s(view)
            chrome0 = _chromium_cpu_s()
        lag0 = len(m.rec.latency_s)
        cpu = hook = 0.0
        updates = turns = 0
        t0 = time.monotonic()
        while time.monotonic() - t0 < seconds and not m.finished:
            turns += 1
            clock[0] = time.monotonic() + offset
            c0 = time.thread_time()
            fresh = st.poll()
            m.step(fresh)
            if view is not None:
                c1 = time.thread_time()
                view.tick()
                hook += time.thread_time() - c1
            cpu += time.thread_time() - c0
            updates += len(fresh)
            if not fresh:
                st.wait(0.02)
        wall_s = time.monotonic() - t0
        if m.finished:
            return {"n": len(st.fleet), "page": page, "error": m.error or "the mission ended"}
        lag = np.array(m.rec.latency_s[lag0:] or [np.nan])
        out = {"n": len(st.fleet), "page": page, "seconds": wall_s, "vehicle_updates_per_s": updates / wall_s,
               "cpu_us_per_vehicle_update": 1e6 * cpu / max(updates, 1), "gcs_thread_cpu_share": cpu / wall_s,
               "command_lag_p50_ms": 1e3 * float(np.percentile(lag, 50)),
               "command_lag_p99_ms": 1e3 * float(np.percentile(lag, 99)), "phase": m.phase_label(),
               "loop_turns_per_s": turns / wall_s}
        if client is not None:
            out["view_hook_cpu_us_per_vehicle_update"] = 1e6 * hook / max(updates, 1)  # of the GCS thread's
            # sampling and building (view.cpu_s: its own thread clock)
            out["view_cpu_us_per_vehicle_update"] = 1e6 * view.cpu_s / max(updates, 1)
            out["view_cpu_ms_per_snapshot"] = 1e3 * view.cpu_s / max(view.snapshots, 1)
            out["server_cpu_us_per_vehicle_update"] = 1e6 * (_thread_cpu_s(view) - srv0) / max(updates, 1)
            out["chromium_cpu_share"] = (_chromium_cpu_s() - chrome0) / wall_s  # of one core, all its processes
            client.before_close()
            out["snapshots_built"] = view.snapshots
            out["view_periods"] = view.periods
            out["snapshots_dropped"] = view.server.counters["dropped"]
            view.close()
            view = None
            client.after_close()
            out["page_updates_per_s"], out["page_updates"] = client.result
            out["page_ms_per_update"] = client.busy_ms / max(client.result[1], 1)
            out["chromium_cpu_ms_per_update"] = 1e3 * out["chromium_cpu_share"] * wall_s / max(client.result[1], 1)
        return out
    finally:
        if view is not None:
            view.close()
        os.kill(pid, 9)
        os.waitpid(pid, 0)
        os.close(r_fd)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench_web")
    p.add_argument("--out", type=Path, default=Path("bench/results/web.json"))
    p.add_argument("--quick", action="store_true", help="fewer ticks")
    p.add_argument("--sizes", default="3,50,250")
    p.add_argument("--rate", type=float, default=50.0)
    p.add_argument("--repeat", type=int, default=2, help="runs of each variant, alternated (the least is kept)")
    p.add_argument("--client", choices=("chromium", "ws"), default="chromium" if os.path.exists("/usr/bin/chromium")
                   else "ws")
    p.add_argument("--page-n", type=int, default=250, help="N of the page-alone part (0: skip it)")
    p.add_argument("--page-hz", type=float, default=30.0, help="snapshots per second published in the page-alone part")
    p.add_argument("--realtime-n", type=int, default=250, help="N of the real-time part (0: skip it)")
    p.add_argument("--realtime-s", type=float, default=10.0, help="wall seconds of each real-time run")
    p.add_argument("--view-hz", type=float, default=None,
                   help="the view's snapshot rate in the real-time part (default: the view's own, by fleet size)")
    p.add_argument("--realtime-before", action="store_true",
                   help="also run the real-time part with the ground station as before its lean loop (bench_gcs)")
    p.add_argument("--realtime-telemetry-hz", type=float, default=25.0,
                   help="position and attitude stream rate the real-time part's mission asks for (swarm-gcs run: 25)")
    args = p.parse_args(argv)
    load0 = os.getloadavg()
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
    print(f"{'N':>4} {'us/upd no page':>15} {'us/upd page':>12} {'ratio':>6} {'view us/snap':>12} "
          f"{'server us/upd':>14} {'total ratio':>11} {'page upd/s':>10} {'turns/s':>8} {'dropped':>8}")
    for r in rows:
        if "gcs_thread_ratio" not in r:
            print(f"{r['n']:>4} error: {r['without'].get('error') or r['with'].get('error')}")
            continue
        w = r["with"]
        print(f"{r['n']:>4} {r['without']['cpu_us_per_vehicle_update']:>15.1f} {w['cpu_us_per_vehicle_update']:>12.1f} "
              f"{r['gcs_thread_ratio']:>6.2f} {w['view_cpu_us_per_snapshot']:>12.0f} "
              f"{w['server_cpu_us_per_vehicle_update']:>14.1f} {r['total_ratio']:>11.2f} "
              f"{w['page_updates_per_s']:>10.1f} {w['loop_turns_per_s']:>8.1f} {w['snapshots_dropped']:>8}")
    alone = None
    if args.page_n:
        alone = page_alone(args.page_n, args.page_hz, 8.0, args.client)
        print(json.dumps(alone), flush=True)
        if "error" not in alone:
            print(f"\npage alone, N = {alone['n']}, {args.page_hz:g} snapshots/s published: "
                  f"{alone['page_updates_per_s']:.1f} updates/s taken, {alone['page_ms_per_update']:.1f} ms of the "
                  f"page's main thread per update, server {alone['server_cpu_ms_per_update']:.2f} ms per update, "
                  f"{alone['bytes_per_update']} bytes per update")
    rt = []
    if args.realtime_n:
        variants = [(page, True) for page in (None, args.client, None, args.client)]
        if args.realtime_before:
            variants = [v for page in (None, args.client) for v in ((page, False), (page, True))]
        for page, lean in variants:
            r = real_time(args.realtime_n, args.rate, args.realtime_s, page, args.realtime_telemetry_hz, lean,
                          args.view_hz)
            rt.append(r)
            print(json.dumps(r), flush=True)
        print(f"\nreal time, N = {args.realtime_n} fake vehicles in another process at {args.rate:g} Hz "
              f"(telemetry {args.realtime_telemetry_hz:g} Hz), "
              f"{args.realtime_s:g} s each (ratio: GCS-thread CPU per vehicle-update / the mean without a page):")
        print(f"{'page':>18} {'veh-upd/s':>10} {'us/upd':>7} {'ratio':>6} {'view us/upd':>11} {'view ms/snap':>12} {'GCS CPU':>8} {'server us/upd':>13} "
              f"{'lag p50 ms':>10} {'p99 ms':>7} {'turns/s':>7} {'page upd/s':>10} {'page ms/upd':>11} {'chromium CPU':>12}")
        base = [r["cpu_us_per_vehicle_update"] for r in rt if r.get("page") is None and "error" not in r
                and r.get("lean", True)]
        base_us = sum(base) / len(base) if base else float("nan")
        nan = float("nan")
        for r in rt:
            if "error" in r:
                print(f"  error: {r['error']}")
                continue
            r["gcs_thread_ratio"] = r["cpu_us_per_vehicle_update"] / base_us
            print(f"{(r['page'] or 'none') + ('' if r.get('lean', True) else ' (before)'):>18} {r['vehicle_updates_per_s']:>10.0f} {r['cpu_us_per_vehicle_update']:>7.1f} "
                  f"{r['gcs_thread_ratio']:>6.2f} {r.get('view_cpu_us_per_vehicle_update', nan):>11.1f} "
                  f"{r.get('view_cpu_ms_per_snapshot', nan):>12.2f} "
                  f"{100 * r['gcs_thread_cpu_share']:>7.0f}% "
                  f"{r.get('server_cpu_us_per_vehicle_update', nan):>13.1f} {r['command_lag_p50_ms']:>10.1f} "
                  f"{r['command_lag_p99_ms']:>7.1f} {r['loop_turns_per_s']:>7.1f} {r.get('page_updates_per_s', nan):>10.1f} "
                  f"{r.get('page_ms_per_update', nan):>11.1f} {100 * r.get('chromium_cpu_share', nan):>11.0f}%")
    result = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "load_avg": os.getloadavg(),
                          "load_avg_at_start": load0},
              "rows": rows, "page_alone": alone, "real_time": rt}
    write_json(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
