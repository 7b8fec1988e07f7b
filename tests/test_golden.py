"""The golden regression: whole missions flown through the deterministic harness (the real firmware and the
real ground station on the in-memory link) must reproduce, bit for bit, the figures recorded in
tests/golden/harness.json: every metric, every event line, a digest of the vehicles' recorded positions and a
digest of the tlog (every frame both ways, with its receive stamp from the injected clock).

A refactor must leave this file untouched.  A change that means to change behaviour regenerates it with
`QS_UPDATE_GOLDEN=1 pytest tests/test_golden.py` and says in its commit why every changed figure changed.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from gcs import report
from scenarios.spec import load
from tests import harness

GOLDEN = Path(__file__).parent / "golden" / "harness.json"

# (case name, scenario, personalities)
CASES = [
    ("paper-s1-d1", "paper-s1-d1", None),
    ("paper-s1-mixed", "paper-s1", ["ardupilot", "px4", "ardupilot"]),
    ("paper-s2-px4", "paper-s2", ["px4"]),
    ("swap-4-filter", "swap-4", None),
]


def _plain(value):
    """metrics.json values made comparable: floats by their exact repr, NaN as a string."""
    if isinstance(value, float):
        return "nan" if math.isnan(value) else float.hex(value)
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items() if k not in ("wall_s",)}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def fly_case(scenario: str, personalities, tmp_path: Path) -> dict:
    spec = load(scenario)
    tmp_path.mkdir(parents=True, exist_ok=True)
    tlog_path = tmp_path / "flight.tlog"
    h = harness.build(spec, personalities=personalities, tlog_path=tlog_path)
    pos = h.run(90.0)
    metrics, _ = report.write_outputs(h.mission, tmp_path, plots=False)
    h.close()
    return {
        "metrics": _plain(metrics),
        "positions_sha256": hashlib.sha256(np.ascontiguousarray(pos, dtype=np.float64).tobytes()).hexdigest(),
        "tlog_sha256": hashlib.sha256(tlog_path.read_bytes()).hexdigest(),
    }


@pytest.mark.timeout(300)
def test_harness_missions_match_the_golden_record(tmp_path):
    got = {name: fly_case(scenario, pers, tmp_path / name) for name, scenario, pers in CASES}
    if os.environ.get("QS_UPDATE_GOLDEN") == "1":
        GOLDEN.parent.mkdir(exist_ok=True)
        GOLDEN.write_text(json.dumps(got, indent=1, sort_keys=True) + "\n")
    want = json.loads(GOLDEN.read_text())
    assert sorted(got) == sorted(want)
    for name in want:
        w, g = want[name], got[name]
        diff = sorted(k for k in set(w["metrics"]) | set(g["metrics"]) if w["metrics"].get(k) != g["metrics"].get(k))
        assert not diff, f"{name}: metrics differ: {diff}"
        assert g["positions_sha256"] == w["positions_sha256"], f"{name}: recorded positions differ"
        assert g["tlog_sha256"] == w["tlog_sha256"], f"{name}: the tlog (frames both ways) differs"
