"""Benchmarks: `make bench` (python -m bench) runs every bench_*.py module that is present."""

import json
from pathlib import Path


def write_json(path: Path, result) -> None:
    """Every bench's JSON output: the folder made if missing, the result indented, one line to say where."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {path}")
