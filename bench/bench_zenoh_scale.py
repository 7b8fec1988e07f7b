"""The largest swarm flown in real time with the ground station in the loop over Zenoh (issue 10, section 7), at
50 Hz telemetry, against the same flight over UDP measured in the same run.

For each N: examples/hex-100.toml's lattice (2 m) at N vehicles, one swarm-sitl process (`--zenoh`, group
`scale`) and `swarm-gcs run` (`--connect zenoh:scale@...`, `--telemetry-rate 50`: LOCAL_POSITION_NED, the
attitude and the servo outputs all at 50 Hz) through a swarm-router on 127.0.0.1; then the same N over UDP on
127.0.0.1 (swarm-sitl `--gcs`, the GCS `udpin:`).  A flight is held when it completes and meets the core issue's
paper-s1 thresholds with the acceptance's 2x slack (tests/test_gcs_e2e.py `paper_s1_checks`); the table has the
figures, the GCS's command lag p99 (how far the fleet clock had run past a sample when its command left) and
the ratio Zenoh / UDP of each.  The largest N held over Zenoh is what the JSON's `largest_held_zenoh` says; what
bounds it: each process's CPU over the flight, in cores (`cpu_cores`: the GCS, swarm-sitl, swarm-router), on a
2-core machine.

A bench entry, not a test: each flight is about 40 s of wall time on both cores.

    python -m bench.bench_zenoh_scale --out bench/results/zenoh_scale.json [--sizes 50,100] [--links zenoh,udp]
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench import write_json

ROOT = Path(__file__).resolve().parents[1]
FIGURES = ("leader_tracking_rms_m", "leader_tracking_max_m", "formation_settle_s", "formation_rms_m",
           "formation_max_m", "pwm_saturated_fraction", "gcs_command_lag_p50_s", "gcs_command_lag_p99_s",
           "min_pair_distance_m")


def _scenario(tmp: Path, n: int) -> Path:
    path = tmp / f"hex-{n}.toml"
    path.write_text(f'description = "{n} UAVs in a hexagonal lattice at 2 m, the paper\'s rectangle"\n'
                    f'base = "paper-s1"\nn_vehicles = {n}\nshape = "hex"\nspacing_m = 2.0\n')
    return path


def fly(tmp: Path, n: int, link: str) -> dict:
    from link.transport import free_tcp_port, free_udp_port, free_udp_port_block
    from scenarios.mission import build_plan
    from scenarios.spec import load
    from tests.processes import stop

    scenario = _scenario(tmp, n)
    pads = tmp / f"pads-{n}.json"
    pads.write_text(json.dumps(build_plan(load(scenario)).spawn_ned_m.tolist()))
    out = tmp / f"{link}-{n}"
    procs: list[subprocess.Popen] = []
    sitl = [sys.executable, "-m", "agents.cli", "-n", str(n), "--layout", str(pads), "--quiet", "--duration", "400"]
    gcs = [sys.executable, "-m", "gcs.cli", "run", str(scenario), "--out", str(out), "--no-plots",
           "--telemetry-rate", "50", "--wait-timeout", "60"]
    load0 = os.getloadavg()[0]
    cpu0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu: dict[str, float] = {}
    t0 = time.monotonic()
    try:
        if link == "zenoh":
            ep = f"tcp/127.0.0.1:{free_tcp_port()}"
            router = subprocess.Popen([sys.executable, "-m", "link.zenoh_router", "--listen", ep], cwd=ROOT,
                                      stdout=subprocess.PIPE, text=True)
            procs.append(router)
            if not router.stdout.readline().startswith("swarm-router: listening"):
                return {"n": n, "link": link, "error": "swarm-router did not start"}
            sitl += ["--zenoh", ep, "--group", "scale"]
            gcs += ["--connect", f"zenoh:scale@{ep}"]
        else:
            port = free_udp_port()
            sitl += ["--gcs", f"127.0.0.1:{port}", "--bind", "127.0.0.1", "--base-port", str(free_udp_port_block(n))]
            gcs += ["--connect", f"udpin:127.0.0.1:{port}"]
        procs.append(subprocess.Popen(sitl, cwd=ROOT, stdout=open(tmp / f"sitl-{link}-{n}.log", "w"),
                                      stderr=subprocess.STDOUT))
        g = subprocess.Popen(gcs, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        procs.append(g)
        _out, err = g.communicate(timeout=240)
        cpu = {name: _cpu_s(p.pid) for name, p in zip(("router", "sitl") if link == "zenoh" else ("sitl",), procs)}
    finally:
        for p in reversed(procs):
            stop(p)
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    total = children.ru_utime + children.ru_stime - (cpu0.ru_utime + cpu0.ru_stime)
    metrics_path = out / "metrics.json"
    m = json.loads(metrics_path.read_text()) if metrics_path.exists() else {}
    r = {"n": n, "link": link, "wall_s": time.monotonic() - t0, "gcs_exit": g.returncode, "loadavg_start": load0,
         "loadavg_end": os.getloadavg()[0], "outcome": m.get("outcome"), "lost": m.get("lost"),
         "gcs_wall_s": m.get("wall_s")}
    r.update({k: m.get(k) for k in FIGURES})
    wall = r["wall_s"]
    cpu["gcs"] = max(total - sum(cpu.values()), 0.0)  # (every child's CPU once reaped, less the others' sampled)
    r["cpu_cores"] = {k: v / wall for k, v in cpu.items()}  # each process's CPU over the flight, in cores
    r["gcs_error"] = m.get("error")
    r["warnings"] = [e for e in m.get("events") or [] if "warning" in e][:5]
    if m.get("outcome"):
        from tests.test_gcs_e2e import paper_s1_checks

        try:
            r["checks_failed"] = [k for k, ok in paper_s1_checks(m).items() if not ok]
        except TypeError:  # a figure missing (None): the flight did not get that far
            r["checks_failed"] = ["figures missing"]
        r["held"] = r["outcome"] == "COMPLETE" and not r["checks_failed"]
    else:
        r["held"] = False
        r["error"] = err.strip().splitlines()[-1] if err.strip() else "no metrics"
    return r


def _cpu_s(pid: int) -> float:
    """A live child's CPU time so far (user + system, /proc), s; 0 once it has gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _ratio(a, b):
    return None if a is None or b is None or b == 0 else a / b


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench_zenoh_scale")
    p.add_argument("--out", type=Path, default=Path("bench/results/zenoh_scale.json"))
    p.add_argument("--sizes", default="50,100", help="vehicle counts, comma-separated")
    p.add_argument("--links", default="zenoh,udp")
    args = p.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",") if s]
    links = [s for s in args.links.split(",") if s]
    bad = [n for n in sizes if not 1 <= n <= 250] + [k for k in links if k not in ("zenoh", "udp")]
    if bad:
        print(f"bench_zenoh_scale: {bad[0]!r} is not a size 1-250 (one MAVLink network) or a link zenoh/udp",
              file=sys.stderr)
        return 2
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in sizes:
            for link in links:
                r = fly(Path(tmp), n, link)
                rows.append(r)
                print(json.dumps(r), flush=True)
    by = {(r["n"], r["link"]): r for r in rows}
    print("\nhex lattice at N, one swarm-sitl and swarm-gcs run in real time, 50 Hz telemetry, on 127.0.0.1:")
    print(f"  {'N':>4} {'link':6} {'outcome':9} {'held':5} {'leader RMS/max cm':>18} {'formation RMS/max cm':>21} "
          f"{'lag p99 ms':>10} {'x UDP':>6} {'load':>9}  cores: gcs / sitl / router")
    for r in rows:
        cm = lambda k: "-" if r.get(k) is None else f"{100 * r[k]:.2f}"  # noqa: E731
        base = by.get((r["n"], "udp"))
        ratio = _ratio(r.get("gcs_command_lag_p99_s"), base.get("gcs_command_lag_p99_s")) if base else None
        lag = r.get("gcs_command_lag_p99_s")
        print(f"  {r['n']:>4} {r['link']:6} {str(r.get('outcome')):9} {str(r['held']):5} "
              f"{cm('leader_tracking_rms_m'):>8} / {cm('leader_tracking_max_m'):<7} "
              f"{cm('formation_rms_m'):>9} / {cm('formation_max_m'):<9} "
              f"{'-' if lag is None else f'{1e3 * lag:.1f}':>10} {'-' if ratio is None else f'{ratio:.2f}':>6} "
              f"{r['loadavg_start']:.1f}-{r['loadavg_end']:.1f}  "
              + " / ".join(f"{r['cpu_cores'].get(k, 0.0):.2f}" for k in ("gcs", "sitl", "router")))
    held = [r["n"] for r in rows if r["link"] == "zenoh" and r["held"]]
    largest = max(held) if held else None
    print(f"  largest N held over Zenoh: {largest} (of {sizes})")
    write_json(args.out, {"sizes": sizes, "links": links, "flights": rows, "largest_held_zenoh": largest})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
