"""The swarm across hosts at scale (issue 10, section 6): a 100-vehicle compact formation (examples/hex-100.toml,
the hexagonal lattice at 2 m) flown over Zenoh by two SITL hosts of 50 vehicles each and a ground-station host,
three network namespaces joined by veth pairs (tests/test_zenoh_netns.py's `Hosts`: the namespaces' own
addresses only, removed at the end), through swarm-router in the ground station's namespace, in real time.

Two flights:
1. **whole**: every vehicle flies the mission; the run's figures against the single-host UDP thresholds
   (tests/test_gcs_e2e.py `paper_s1_checks`), zero losses;
2. **kill**: host A (vehicles 1-50, the leader among them) is SIGKILLed at mission time `--kill-at`: the wall
   time from the kill to the ground station's "lost" line of the last of host A's vehicles (their liveliness
   tokens), the promotion of one of host B's, and the formation of the 50 left, from the metrics.

A bench entry, not a test: each flight takes about a minute of wall time and both cores.  Needs root (network
namespaces): without it, or where the kernel refuses them, it says so in one line and measures nothing.

    python -m bench.bench_netns --out bench/results/netns.json [--kill-at 14] [--flights whole,kill] [--keep DIR]
"""
from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from bench import write_json

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = "examples/hex-100.toml"
LOST_LINE = re.compile(r"vehicle (\d+) lost")


def _copy_lines(stream, path: Path) -> None:
    """Every line of `stream` into `path` as it comes, flushed (a thread: the watcher's stdout)."""
    with open(path, "w") as f:
        for line in stream:
            f.write(line)
            f.flush()


def fly(tmp: Path, kill_at_s: float | None, split: int = 50) -> dict:
    from scenarios.mission import build_plan
    from scenarios.spec import load
    from tests.processes import stop
    from tests.test_zenoh_netns import Hosts

    spec = load(ROOT / SCENARIO)
    n = spec.n_vehicles
    pads = tmp / "pads.json"
    pads.write_text(json.dumps(build_plan(spec).spawn_ned_m.tolist()))
    procs: list[subprocess.Popen] = []
    out = tmp / ("kill" if kill_at_s is not None else "whole")
    killed = None
    lost_at: dict[int, float] = {}
    load0 = os.getloadavg()[0]
    t0 = time.monotonic()
    with Hosts() as hosts:
        try:
            router, eps = hosts.router()
            procs.append(router)
            if not router.stdout.readline().startswith("swarm-router: listening on"):
                return {"error": "swarm-router did not start"}
            for host, first, count, ep in (("a", 0, split, eps[0]), ("b", split, n - split, eps[1])):
                procs.append(hosts.popen(host, [
                    "-m", "agents.cli", "-n", str(count), "--sysid-base", str(first + 1), "--index-offset", str(first),
                    "--layout", str(pads), "--quiet", "--duration", "400", "--zenoh", ep, "--group", "hosts"],
                    stdout=open(tmp / f"{out.name}-{host}.log", "w"), stderr=subprocess.STDOUT))
            watch_log = tmp / f"{out.name}-tokens.log"
            if kill_at_s is not None:  # a second client of the router beside the GCS: when Zenoh says a token went
                watcher = hosts.popen("g", ["-m", "bench.liveliness_watch", eps[0], "hosts"], stdout=subprocess.PIPE,
                                      text=True)
                procs.append(watcher)
                if not watcher.stdout.readline().startswith("watching"):
                    return {"error": "the liveliness watcher did not start"}
                threading.Thread(target=_copy_lines, args=(watcher.stdout, watch_log), daemon=True).start()
            gcs = hosts.popen("g", ["-m", "gcs.cli", "run", str(ROOT / SCENARIO), "--out", str(out), "--no-plots",
                                    "--connect", f"zenoh:hosts@{eps[0]}", "--wait-timeout", "60"],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            procs.append(gcs)
            for line in gcs.stdout:  # progress lines once a second, events at once (bounded by the timeout)
                now = time.monotonic()
                if kill_at_s is not None and killed is None and " t=" in line and "leader" in line:
                    try:
                        t_mission = float(line.split("t=")[1].split("s")[0])
                    except ValueError:
                        continue
                    if t_mission > kill_at_s:
                        procs[1].send_signal(signal.SIGKILL)
                        killed = time.monotonic()
                for sysid in map(int, LOST_LINE.findall(line)):
                    lost_at.setdefault(sysid, now)
            _rest, err = gcs.communicate(timeout=120)
        finally:
            for p in reversed(procs):
                stop(p)
    wall = time.monotonic() - t0
    m = json.loads((out / "metrics.json").read_text()) if (out / "metrics.json").exists() else {}
    victims = set(range(1, split + 1)) if killed is not None else set()
    r = {"flight": out.name, "n": n, "wall_s": wall, "gcs_exit": gcs.returncode, "loadavg_start": load0,
         "loadavg_end": os.getloadavg()[0], "traceback": "Traceback" in err, "outcome": m.get("outcome"),
         "lost": m.get("lost"), "promotions": m.get("promotions"),
         "phase_done": any("phase done" in e for e in m.get("events", []))}
    for k in ("leader_tracking_rms_m", "leader_tracking_max_m", "formation_settle_s", "formation_rms_m",
              "formation_max_m", "formation_rms_fresh_m", "formation_max_fresh_m", "min_pair_distance_m",
              "min_pair_distance_after_settle_m", "pwm_saturated_fraction", "recovery_s"):
        r[k] = m.get(k)
    if killed is not None:
        late = [lost_at[s] - killed for s in victims if s in lost_at]
        r["killed_reported"] = len(late)
        r["kill_to_last_lost_ms"] = 1e3 * max(late) if len(late) == len(victims) else None
        r["kill_to_first_lost_ms"] = 1e3 * min(late) if late else None
        r["false_losses"] = sorted(set(m.get("lost") or []) - victims)
        seen = {}  # sysid -> when the watcher saw its token go (monotonic, as `killed`)
        for line in (watch_log.read_text().splitlines() if watch_log.exists() else []):
            t, _, key = line.partition(" ")
            tail = key.rsplit("/", 1)[-1]
            if tail.isdigit() and int(tail) in victims:
                seen.setdefault(int(tail), float(t))
        if len(seen) == len(victims):
            r["kill_to_last_token_gone_ms"] = 1e3 * (max(seen.values()) - killed)
            r["kill_to_first_token_gone_ms"] = 1e3 * (min(seen.values()) - killed)
            if len(late) == len(victims):  # the ground station's part: the last token gone to its last "lost"
                r["token_gone_to_last_lost_ms"] = 1e3 * (max(lost_at[s] for s in victims) - max(seen.values()))
    else:
        r["false_losses"] = sorted(m.get("lost") or [])
    if not m:
        r["error"] = err.strip().splitlines()[-1] if err.strip() else "no metrics"
    return r


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench_netns")
    p.add_argument("--out", type=Path, default=Path("bench/results/netns.json"))
    p.add_argument("--kill-at", type=float, default=14.0, help="mission time host A is killed at, s")
    p.add_argument("--flights", default="whole,kill")
    p.add_argument("--keep", type=Path, default=None, metavar="DIR",
                   help="keep each flight's outputs (metrics.json, log.npz, tlog) under DIR/<flight>-<k>")
    args = p.parse_args(argv)
    if os.geteuid() != 0:
        print("bench_netns: skipped: network namespaces need root; nothing measured", file=sys.stderr)
        return 0
    import pytest

    from tests.test_gcs_e2e import paper_s1_checks

    rows = []
    for k, flight in enumerate(args.flights.split(",")):
        with tempfile.TemporaryDirectory() as tmp:
            where = Path(tmp) if args.keep is None else args.keep / f"{flight}-{k}"
            where.mkdir(parents=True, exist_ok=True)
            try:
                r = fly(where, args.kill_at if flight == "kill" else None)
            except pytest.skip.Exception as exc:  # (tests' Hosts: the kernel refused the namespaces)
                print(f"bench_netns: skipped: {exc}; nothing measured", file=sys.stderr)
                return 0
        if flight == "whole" and r.get("outcome"):
            r["checks_failed"] = [k for k, ok in paper_s1_checks(r).items() if not ok]
        rows.append(r)
        print(json.dumps(r), flush=True)
    print(f"\n{SCENARIO} over Zenoh across three namespaces (two SITL hosts of 50, the GCS and swarm-router on a "
          "third):")
    for r in rows:
        cm = lambda k: "-" if r.get(k) is None else f"{100 * r[k]:.2f}"  # noqa: E731
        extra = (f"; host A killed: {r.get('killed_reported')}/50 reported lost, kill -> last lost "
                 f"{r.get('kill_to_last_lost_ms') or float('nan'):.1f} ms (Zenoh's part: the last token gone "
                 f"{r.get('kill_to_last_token_gone_ms') or float('nan'):.1f} ms), promoted {r.get('promotions')}"
                 if r["flight"] == "kill" else f"; thresholds missed: {r.get('checks_failed')}")
        print(f"  {r['flight']:5s} {r.get('outcome')} (exit {r['gcs_exit']}), load {r['loadavg_start']:.1f} -> "
              f"{r['loadavg_end']:.1f}, leader {cm('leader_tracking_rms_m')} / {cm('leader_tracking_max_m')} cm, "
              f"formation {cm('formation_rms_m')} / {cm('formation_max_m')} cm, min pair "
              f"{r.get('min_pair_distance_m')} m, false losses {r.get('false_losses')}{extra}")
    write_json(args.out, {"scenario": SCENARIO, "flights": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
