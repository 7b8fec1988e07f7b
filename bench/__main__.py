"""Run every benchmark: each `bench/bench_*.py` exposes main(argv) and writes its JSON under --out."""
from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench")
    p.add_argument("--out", type=Path, default=Path("bench/results"))
    p.add_argument("--only", default=None, help="run only this benchmark module (e.g. bench_core)")
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    pkg = Path(__file__).parent
    names = sorted(m.name for m in pkgutil.iter_modules([str(pkg)]) if m.name.startswith("bench_"))
    if args.only:
        names = [n for n in names if n == args.only]
    rc = 0
    for name in names:
        print(f"== {name}", flush=True)
        mod = importlib.import_module(f"bench.{name}")
        rc |= int(mod.main(["--out", str(args.out / f"{name.removeprefix('bench_')}.json")]) or 0)
    return rc


if __name__ == "__main__":
    sys.exit(main())
