"""paper-s1 through bad links: a sweep of loss 0-50 % and delay 0-300 ms (each way, jitter a fifth of the delay),
in the deterministic harness (tests/harness.py: the real firmware and ground station, every vehicle's link
impaired both ways by link.impair, seeded), with the ground station's latency compensation and gap bridging;
`--compare` flies every cell again with the compensation off.  The perfect link (0 %, 0 ms) is measured in the
same run, and every figure is also given as a ratio to it.

Per cell: the outcome (COMPLETE, or why not; "lost" when the GCS declared a vehicle lost), the formation RMS and
max and the leader's tracking RMS on the simulated truth (Harness.true_metrics), in cm.  Prints a table and
where it breaks (the first cell of each delay that is not COMPLETE, or whose formation RMS passes 3 cm), writes
the JSON and a heat map (PNG) of the formation RMS.

    python -m bench.bench_impair [--out bench/results/impair.json] [--seed 0] [--compare] [--quick]
    python -m bench.bench_impair --targets [--seeds 0-3]

`--targets` flies instead the issue's two impaired targets over several seeds (20 % loss + 50 ms + 10 ms jitter:
formation RMS <= 1 cm, max <= 3 cm, leader RMS <= 0.5 cm; 40 % + 100 ms + 20 ms with 1 % duplication and 5 %
reordering: formation RMS <= 3 cm; both COMPLETE with no vehicle lost) and prints each figure against its bound
(tests/test_link_impair_flight.py asserts them on seed 0).
"""
from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np

from bench import seeds_arg, write_json
from link.impair import parse_spec
from scenarios.spec import load

LOSSES = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5)
DELAYS_MS = (0, 50, 100, 200, 300)
BREAK_RMS_M = 0.03


TARGETS = (  # (spec, bounds on the truth in m: formation RMS, formation max, leader RMS; None: no bound)
    ("loss=0.2,delay=50ms,jitter=10ms", (0.010, 0.03, 0.005)),
    ("loss=0.4,delay=100ms,jitter=20ms,dup=0.01,reorder=0.05", (0.03, None, None)),
)
FIGURES = ("formation_rms_m", "formation_max_m", "leader_tracking_rms_m")


def fly(loss: float | None, delay_ms: int | None, seed: int, compensate: bool, spec_text: str | None = None) -> dict:
    from tests import harness

    spec_text = spec_text or f"loss={loss:g},delay={delay_ms}ms,jitter={delay_ms / 5:g}ms"
    imp = parse_spec(spec_text)
    h = harness.build(load("paper-s1"), link_impair=(imp, imp), impair_seed=seed)
    h.mission.commander.comp.enabled = compensate
    t0 = time.perf_counter()
    h.run(150.0, record_every=1)
    wall = time.perf_counter() - t0
    m = h.mission
    out = {"loss": loss, "delay_ms": delay_ms, "spec": spec_text, "compensation": compensate, "wall_s": wall,
           "lost": list(m.lost_ever), "outcome": None, "formation_rms_m": None, "formation_max_m": None,
           "leader_tracking_rms_m": None}
    if m.formation.plan is not None and m.formation.initial_order:
        truth = h.true_metrics()
        out.update({k: truth[k] for k in ("formation_rms_m", "formation_max_m", "leader_tracking_rms_m")})
        out["outcome"] = truth["outcome"]
    else:
        out["outcome"] = "FAILED: " + (m.error or "no flight")
    h.close()
    return out


def _cm(x) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{100 * x:.2f}"


def _ok(r: dict) -> bool:
    return r["outcome"] == "COMPLETE" and r["formation_rms_m"] is not None and r["formation_rms_m"] <= BREAK_RMS_M


def heat_map(rows: list[dict], losses, delays, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grid = np.full((len(losses), len(delays)), np.nan)
    for r in rows:
        i, j = losses.index(r["loss"]), delays.index(r["delay_ms"])
        if r["outcome"] == "COMPLETE" and r["formation_rms_m"] is not None:
            grid[i, j] = 100 * r["formation_rms_m"]
    fig, ax = plt.subplots(figsize=(6, 4.5))
    im = ax.imshow(np.log10(grid), origin="lower", cmap="viridis", aspect="auto")
    for r in rows:
        i, j = losses.index(r["loss"]), delays.index(r["delay_ms"])
        text = _cm(r["formation_rms_m"]) if r["outcome"] == "COMPLETE" else (r["outcome"] or "").split(":")[0]
        ax.text(j, i, text, ha="center", va="center", color="white" if _ok(r) else "red", fontsize=8)
    ax.set_xticks(range(len(delays)), [f"{d}" for d in delays])
    ax.set_yticks(range(len(losses)), [f"{100 * x:.0f}" for x in losses])
    ax.set_xlabel("delay each way, ms (jitter: a fifth of it)")
    ax.set_ylabel("loss each way, %")
    ax.set_title(title)
    fig.colorbar(im, ax=ax, label="log10 formation RMS, cm")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print(f"wrote {path}")


def targets(seeds: list[int], out: Path) -> int:
    """The issue's targets over `seeds` (module docstring); 1 when one is missed."""
    rows, missed = [], 0
    for spec_text, bounds in TARGETS:
        for seed in seeds:
            r = fly(None, None, seed, True, spec_text)
            ok = r["outcome"] == "COMPLETE" and not r["lost"] and all(
                b is None or (r[k] is not None and r[k] <= b) for k, b in zip(FIGURES, bounds))
            missed += not ok
            rows.append({**r, "seed": seed, "bounds_m": bounds, "met": ok})
            print(f"  {spec_text} seed {seed}: {r['outcome']}, lost {r['lost']}; formation RMS "
                  f"{_cm(r['formation_rms_m'])} / max {_cm(r['formation_max_m'])} cm, leader "
                  f"{_cm(r['leader_tracking_rms_m'])} cm (bounds " + " / ".join(
                      "-" if b is None else f"{100 * b:g}" for b in bounds) + f" cm): {'met' if ok else 'MISSED'}",
                  flush=True)
    write_json(out, {"seeds": seeds, "targets": rows})
    print(f"{len(rows) - missed} of {len(rows)} flights meet their target")
    return 1 if missed else 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.bench_impair")
    p.add_argument("--out", type=Path, default=Path("bench/results/impair.json"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--compare", action="store_true", help="every cell also without the compensation")
    p.add_argument("--quick", action="store_true", help="loss 0/20/40 %%, delay 0/100/300 ms only")
    p.add_argument("--targets", action="store_true", help="the issue's targets over --seeds instead of the sweep")
    p.add_argument("--seeds", type=seeds_arg, default=[0, 1, 2, 3], help="for --targets: a seed or a range, e.g. 0-3")
    args = p.parse_args(argv)
    if args.targets:
        return targets(args.seeds, args.out.with_name("impair_targets.json"))
    losses = (0.0, 0.2, 0.4) if args.quick else LOSSES
    delays = (0, 100, 300) if args.quick else DELAYS_MS
    modes = (True, False) if args.compare else (True,)
    rows = []
    for compensate in modes:
        for loss in losses:
            for d in delays:
                r = fly(loss, d, args.seed, compensate)
                rows.append(r)
                print(f"  {'on ' if compensate else 'off'} loss {100 * loss:3.0f} % delay {d:3d} ms: {r['outcome']:<10}"
                      f" formation {_cm(r['formation_rms_m'])}/{_cm(r['formation_max_m'])} cm, leader "
                      f"{_cm(r['leader_tracking_rms_m'])} cm ({r['wall_s']:.1f} s)", flush=True)
    perfect = next(r for r in rows if r["loss"] == 0.0 and r["delay_ms"] == 0 and r["compensation"])
    for r in rows:
        for k in ("formation_rms_m", "leader_tracking_rms_m"):
            base = perfect[k]
            r[k.replace("_m", "_x_perfect")] = (r[k] / base) if r[k] is not None and base else None
    print(f"\nperfect link (same run): formation RMS {_cm(perfect['formation_rms_m'])} cm, max "
          f"{_cm(perfect['formation_max_m'])} cm, leader RMS {_cm(perfect['leader_tracking_rms_m'])} cm")
    for compensate in modes:
        sub = [r for r in rows if r["compensation"] == compensate]
        print(f"\nformation RMS, cm (x perfect), compensation {'on' if compensate else 'off'}; "
              f"'!' = not COMPLETE or over {100 * BREAK_RMS_M:g} cm")
        print("loss \\ delay " + "".join(f"{d:>14d}" for d in delays))
        for loss in losses:
            cells = []
            for d in delays:
                r = next(x for x in sub if x["loss"] == loss and x["delay_ms"] == d)
                ratio = r.get("formation_rms_x_perfect")
                cell = (f"{_cm(r['formation_rms_m'])} ({ratio:.1f}x)" if ratio is not None
                        else (r["outcome"] or "-").split(":")[0])
                cells.append(("" if _ok(r) else "!") + cell)
            print(f"{100 * loss:9.0f} %  " + "".join(f"{c:>14}" for c in cells))
        for d in delays:
            broken = [r for r in sub if r["delay_ms"] == d and not _ok(r)]
            first = min((r["loss"] for r in broken), default=None)
            print(f"  delay {d:3d} ms: " + (f"holds to {100 * max(losses):.0f} % loss" if first is None
                                           else f"breaks from {100 * first:.0f} % loss"))
    result = {"seed": args.seed, "break_formation_rms_m": BREAK_RMS_M, "perfect": perfect, "cells": rows}
    write_json(args.out, result)
    for compensate in modes:
        heat_map([r for r in rows if r["compensation"] == compensate], losses, delays,
                 args.out.with_name(args.out.stem + ("" if compensate else "_uncompensated") + ".png"),
                 f"paper-s1 formation RMS, compensation {'on' if compensate else 'off'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
