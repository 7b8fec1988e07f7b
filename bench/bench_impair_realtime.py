"""paper-s1 at 1x through an impaired link between real processes: swarm-sitl (`--link-impair SPEC`, both ways
at the vehicles) and `swarm-gcs run`, over UDP and over Zenoh through swarm-router, with the perfect link over
each measured in the same run.  A real flight has only the ground station's telemetry figures, in which a lost
sample, held, counts its motion as error; so the same SPEC is also flown in the deterministic harness
(tests/harness.py), where both the telemetry figures and those of the simulated truth are known: the real
flights' telemetry figures are to be read against the harness's telemetry figures, and the harness's truth
against issue 11's targets (formation RMS <= 1 cm, max <= 3 cm, leader RMS <= 0.5 cm).  Both kinds of flight also
print the ground station's formation figures at fresh samples only (gcs.report.fresh_formation_figures: the
instants at which the leader's and the follower's position samples are both at most 1.5 periods old), which a
held sample does not inflate.

    python -m bench.bench_impair_realtime [--out bench/results/impair_realtime.json] [--spec SPEC]
                                          [--seeds 1-2] [--links udp,zenoh]

Every address is 127.0.0.1; Zenoh with multicast scouting off (link.zenoh_transport's defaults); every process
started here is stopped here.  About a minute of wall time per flight.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench import seeds_arg, write_json

ROOT = Path(__file__).resolve().parents[1]
SPEC = "loss=0.2,delay=50ms,jitter=10ms"
FIGURES = ("formation_rms_m", "formation_max_m", "leader_tracking_rms_m")
FRESH = ("formation_rms_fresh_m", "formation_max_fresh_m")  # the formation at fresh samples only (gcs.report)


def _stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.send_signal(signal.SIGINT)
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=10)


def _router(log: Path) -> tuple[subprocess.Popen, str]:
    from link.transport import free_tcp_port

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    p = subprocess.Popen([sys.executable, "-m", "link.zenoh_router", "--listen", endpoint], cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    line = p.stdout.readline()
    if not line.startswith("swarm-router: listening on"):
        _stop(p)
        raise RuntimeError(f"swarm-router did not start: {line.strip()}")
    log.write_text(line)
    return p, endpoint


def fly_real(link: str, spec: str | None, seed: int, work: Path) -> dict:
    """One paper-s1 flight at 1x over `link` ('udp' or 'zenoh'); the GCS's metrics (telemetry figures)."""
    from gcs.cli import main as gcs_main
    from link.transport import free_udp_port, free_udp_port_block
    from scenarios.mission import build_plan
    from scenarios.spec import load

    work.mkdir(parents=True, exist_ok=True)
    pads = work / "pads.json"
    pads.write_text(json.dumps(build_plan(load("paper-s1")).spawn_ned_m.tolist()))
    procs: list[subprocess.Popen] = []
    try:
        if link == "zenoh":
            router, ep = _router(work / "router.log")
            procs.append(router)
            sitl_link, connect = ["--zenoh", ep, "--group", "bench"], f"zenoh:bench@{ep}"
        else:
            port = free_udp_port()
            sitl_link = ["--gcs", f"127.0.0.1:{port}", "--bind", "127.0.0.1", "--base-port",
                         str(free_udp_port_block(3))]
            connect = f"udpin:127.0.0.1:{port}"
        cmd = [sys.executable, "-m", "agents.cli", "-n", "3", "--layout", str(pads), "--speedup", "1",
               "--personality", "ardupilot,px4", "--quiet", "--duration", "400", *sitl_link]
        if spec:
            cmd += ["--link-impair", f"{spec},seed={seed}"]
        procs.append(subprocess.Popen(cmd, cwd=ROOT, stdout=open(work / "sitl.log", "w"), stderr=subprocess.STDOUT))
        t0 = time.monotonic()
        with open(work / "gcs.log", "w") as out, contextlib.redirect_stdout(out):  # (its summary: in the log)
            code = gcs_main(["run", "paper-s1", "--connect", connect, "--out", str(work / "run"), "--quiet",
                             "--no-plots", "--wait-timeout", "30"])
        wall = time.monotonic() - t0
    finally:
        for p in reversed(procs):
            _stop(p)
    f = work / "run" / "metrics.json"
    m = json.loads(f.read_text()) if f.exists() else {}
    return {"link": link, "spec": spec, "seed": seed, "exit": code, "outcome": m.get("outcome"),
            "lost": m.get("lost"), "wall_s": wall, **{k: m.get(k) for k in FIGURES + FRESH}}


def fly_harness(spec: str, seed: int) -> dict:
    """The same SPEC in the deterministic harness: the GCS's telemetry figures and the truth's."""
    from gcs import report
    from link.impair import parse_spec
    from scenarios.spec import load
    from tests import harness

    imp = parse_spec(spec)
    h = harness.build(load("paper-s1"), link_impair=(imp, imp), impair_seed=seed)
    try:
        h.run(120.0, record_every=1)
        tel = report.compute(h.mission, report.build_log(h.mission))
        truth = h.true_metrics()
    finally:
        h.close()
    return {"spec": spec, "seed": seed, "outcome": tel.get("outcome"),
            "telemetry": {k: tel.get(k) for k in FIGURES + FRESH}, "truth": {k: truth.get(k) for k in FIGURES}}


def _cm(x) -> str:
    return "-" if x is None else f"{100 * x:.2f}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.bench_impair_realtime")
    p.add_argument("--out", type=Path, default=Path("bench/results/impair_realtime.json"))
    p.add_argument("--spec", default=SPEC, help=f"the impairment (link.impair syntax; default {SPEC})")
    p.add_argument("--seeds", type=seeds_arg, default=[1], help="a seed or a range, e.g. 1-2 (default 1)")
    p.add_argument("--links", default="udp,zenoh", help="udp, zenoh or both (default udp,zenoh)")
    args = p.parse_args(argv)
    links = [x for x in args.links.split(",") if x]
    if not links or any(x not in ("udp", "zenoh") for x in links):
        print(f"bench_impair_realtime: error: --links takes udp and/or zenoh, got {args.links!r}", file=sys.stderr)
        return 2
    rows = []
    with tempfile.TemporaryDirectory(prefix="qs-impair-rt-") as tmp:
        for link in links:
            for spec, seed in [(None, 0)] + [(args.spec, s) for s in args.seeds]:
                r = fly_real(link, spec, seed, Path(tmp) / f"{link}-{seed}-{'imp' if spec else 'perfect'}")
                rows.append(r)
                print(f"  {link:<5} {spec or 'perfect link':<34} seed {seed}: {r['outcome']}, lost {r['lost']}; "
                      f"telemetry formation RMS {_cm(r['formation_rms_m'])} / max {_cm(r['formation_max_m'])} cm, "
                      f"leader RMS {_cm(r['leader_tracking_rms_m'])} cm; at fresh samples "
                      f"{_cm(r['formation_rms_fresh_m'])} / {_cm(r['formation_max_fresh_m'])} cm ({r['wall_s']:.0f} s)",
                      flush=True)
    for r in rows:  # each impaired flight as a ratio to the perfect link over the same link, in this run
        base = next(x for x in rows if x["link"] == r["link"] and x["spec"] is None)
        r["x_perfect"] = {k: (r[k] / base[k]) if r[k] and base[k] else None for k in FIGURES}
    ref = [fly_harness(args.spec, s) for s in args.seeds]
    for h in ref:
        print(f"  harness {args.spec} seed {h['seed']}: {h['outcome']}; telemetry "
              + " / ".join(_cm(h["telemetry"][k]) for k in FIGURES) + " cm (at fresh samples "
              + " / ".join(_cm(h["telemetry"][k]) for k in FRESH) + " cm); truth "
              + " / ".join(_cm(h["truth"][k]) for k in FIGURES) + " cm (formation RMS / max / leader RMS)")
    write_json(args.out, {"spec": args.spec, "seeds": args.seeds, "real": rows, "harness": ref})
    bad = [r for r in rows if r["exit"] != 0 or r["outcome"] != "COMPLETE" or r["lost"]]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
