"""Benchmarks: `make bench` (python -m bench) runs every bench_*.py module that is present."""

import json
from pathlib import Path


def write_json(path: Path, result) -> None:
    """Every bench's JSON output: the folder made if missing, the result indented, one line to say where."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {path}")


def seeds_arg(text: str) -> list[int]:
    """A --seeds value: one seed ('3') or an inclusive range ('0-3')."""
    a, _, b = text.partition("-")
    return list(range(int(a), int(b or a) + 1))
