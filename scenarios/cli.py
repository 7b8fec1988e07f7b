"""swarm-sim: fly a scenario offline (no sockets, deterministic) and write metrics.json, a log and plots.

    swarm-sim run paper-s1 --out out/paper-s1
    swarm-sim run my.toml --out out/mine --no-plots
    swarm-sim list
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from model.airframe import AirframeError
from scenarios.metrics import RunOutcome
from scenarios.outputs import summary_rows
from scenarios.spec import ScenarioError, add_safety_arguments, builtin_names, get_builtin, load, with_safety_arguments

def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="swarm-sim", description="Fly a QuadSwarm scenario offline.")
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="fly a scenario and write metrics.json, log.npz and plots")
    r.add_argument("scenario", help=f"a built-in name ({', '.join(builtin_names())}) or a .toml file")
    r.add_argument("--out", required=True, type=Path, help="output directory")
    r.add_argument("--no-plots", action="store_true", help="skip the figures")
    r.add_argument("--quiet", action="store_true", help="no progress line")
    add_safety_arguments(r)
    sub.add_parser("list", help="list the built-in scenarios")
    return p


def run(scenario: str, out: Path, *, plots: bool = True, quiet: bool = False, args=None) -> dict:
    """The same as `swarm-sim run`, from Python: returns the metrics (`args`: --no-safety, --r-safe)."""
    from scenarios.offline import run_scenario, write_outputs

    spec = with_safety_arguments(load(scenario), args)

    tty = sys.stderr.isatty()

    def progress(t: float, t_end: float) -> None:
        if quiet:
            return
        if tty:
            print(f"\r  {spec.name}: t = {t:5.1f} / {t_end:.1f} s", end="", file=sys.stderr, flush=True)
        elif round(t) % 10 == 0:
            print(f"  {spec.name}: t = {t:5.1f} / {t_end:.1f} s", file=sys.stderr, flush=True)

    result = run_scenario(spec, progress=progress)
    if not quiet and tty:
        print(file=sys.stderr)
    try:
        write_outputs(result, out, plots=plots)
    except MemoryError:  # metrics.json and log.npz are written first
        print(f"swarm-sim: out of memory while drawing the plots: metrics.json and log.npz are in {out}",
              file=sys.stderr)
    return result.metrics


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.cmd == "list":
        for name in builtin_names():
            print(f"{name:16s} {get_builtin(name).description}")
        return 0
    try:
        metrics = run(args.scenario, args.out, plots=not args.no_plots, quiet=args.quiet, args=args)
    except (ScenarioError, AirframeError) as exc:
        print(f"swarm-sim: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"swarm-sim: error: cannot write to {args.out}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # outside the flight loop (the loop itself keeps what it flew: outcome ABORTED)
        print("\nswarm-sim: interrupted", file=sys.stderr)
        return 130
    if metrics["outcome"] == RunOutcome.ABORTED:
        why = "out of memory" if metrics.get("aborted_by") == "out of memory" else "interrupted"
        print(f"\nswarm-sim: {why} at t = {metrics['sim_duration_s']:.2f} s: the run so far is in {args.out}",
              file=sys.stderr)
    print(f"scenario {args.scenario}: {metrics['outcome']}")
    print("\n".join(summary_rows(metrics)))
    print(f"metrics: {args.out / 'metrics.json'}")
    if metrics["outcome"] == RunOutcome.ABORTED:
        return 130
    return 0 if metrics["outcome"] == RunOutcome.COMPLETE else 1


if __name__ == "__main__":
    sys.exit(main())
