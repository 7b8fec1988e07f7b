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

from bench.bench_gcs import fleet_load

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
    from gcs.web.view import WebView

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
              "snapshots_dropped": state["counters"]["dropped"], "loop_wall_s": state["wall_s"]})
    return r


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench_web")
    p.add_argument("--out", type=Path, default=Path("bench/results/web.json"))
    p.add_argument("--quick", action="store_true", help="fewer ticks")
    p.add_argument("--sizes", default="3,50,250")
    p.add_argument("--rate", type=float, default=50.0)
    p.add_argument("--repeat", type=int, default=2, help="runs of each variant, alternated (the least is kept)")
    p.add_argument("--client", choices=("chromium", "ws"), default="chromium" if os.path.exists("/usr/bin/chromium")
                   else "ws")
    args = p.parse_args(argv)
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
          f"{'server us/upd':>14} {'total ratio':>11} {'page upd/s':>10} {'dropped':>8}")
    for r in rows:
        if "gcs_thread_ratio" not in r:
            print(f"{r['n']:>4} error: {r['without'].get('error') or r['with'].get('error')}")
            continue
        w = r["with"]
        print(f"{r['n']:>4} {r['without']['cpu_us_per_vehicle_update']:>15.1f} {w['cpu_us_per_vehicle_update']:>12.1f} "
              f"{r['gcs_thread_ratio']:>6.2f} {w['view_hook_cpu_us_per_snapshot']:>12.0f} "
              f"{w['server_cpu_us_per_vehicle_update']:>14.1f} {r['total_ratio']:>11.2f} "
              f"{w['page_updates_per_s']:>10.1f} {w['snapshots_dropped']:>8}")
    result = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "load_avg": os.getloadavg()},
              "rows": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"written {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
