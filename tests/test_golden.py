"""The golden regression: whole missions flown through the deterministic harness (the real firmware and the
real ground station on the in-memory link) must reproduce, bit for bit, the figures recorded in
tests/golden/harness.json: every metric, every event line, a digest of the vehicles' recorded positions and a
digest of the tlog (every frame both ways, with its receive stamp from the injected clock).

A refactor must leave this file untouched.  A change that means to change behaviour regenerates it with
`QS_UPDATE_GOLDEN=1 pytest tests/test_golden.py` and says in its commit why every changed figure changed.

Bit for bit holds only in the numeric environment the record was made in: another numpy, scipy, numba or
llvmlite may round one operation differently (the first fresh install of a new week's packages changed the
swap-4 flight's last bits while every metric stayed identical).  So the record names its environment
(`_environment`: the Python and library versions and the machine).  Where this one is the same, every check is
bit for bit.  Where it differs, the test says so (a warning naming both) and compares to tolerances instead:
every number of metrics.json within 1e-9 (relative, or 1e-12 absolute), every non-number and every event line
equal, the vehicles' positions sampled every 0.5 s (`positions_sampled`) within 1e-9 m; the tlog's digest, which
no tolerance can read, is then not compared.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import platform
import warnings
from pathlib import Path

import numpy as np
import pytest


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


# positions are recorded every 4th control step (harness.run's default): every 25th record is 0.5 s at 200 Hz
SAMPLE_EVERY = 25
NUMBERS_RTOL = 1e-9
NUMBERS_ATOL = 1e-12
POSITIONS_ATOL_M = 1e-9


def environment() -> dict:
    """What decides the last bits of the flights' arithmetic."""
    import llvmlite
    import numba
    import scipy

    return {"python": platform.python_version(), "machine": platform.machine(), "numpy": np.__version__,
            "scipy": scipy.__version__, "numba": numba.__version__, "llvmlite": llvmlite.__version__}


def fly_case(scenario: str, personalities, flights) -> dict:
    f = flights.fly(scenario, personalities)
    pos = f["positions"][::4]  # the record's positions: every 4th control period (the harness's default)
    return {
        "metrics": _plain(f["metrics"]),
        "positions_sha256": hashlib.sha256(np.ascontiguousarray(pos, dtype=np.float64).tobytes()).hexdigest(),
        "positions_sampled": np.asarray(pos, dtype=np.float64)[::SAMPLE_EVERY].round(12).tolist(),
        "tlog_sha256": hashlib.sha256(f["tlog"].read_bytes()).hexdigest(),
    }


def _numbers_close(want, got, where: str) -> list[str]:
    """Where two _plain()ed metrics trees differ beyond the tolerances (floats arrive as hex strings)."""
    def as_float(v):
        try:
            return float.fromhex(v) if isinstance(v, str) and v.startswith(("0x", "-0x")) else None
        except ValueError:
            return None

    if isinstance(want, dict) and isinstance(got, dict):
        out = [f"{where}.{k}: only one side" for k in set(want) ^ set(got)]
        for k in sorted(set(want) & set(got)):
            out += _numbers_close(want[k], got[k], f"{where}.{k}")
        return out
    if isinstance(want, list) and isinstance(got, list):
        if len(want) != len(got):
            return [f"{where}: {len(want)} items, got {len(got)}"]
        return [d for i, (w, g) in enumerate(zip(want, got)) for d in _numbers_close(w, g, f"{where}[{i}]")]
    wf, gf = as_float(want), as_float(got)
    if wf is not None and gf is not None:
        ok = (math.isinf(wf) and wf == gf) or math.isclose(wf, gf, rel_tol=NUMBERS_RTOL, abs_tol=NUMBERS_ATOL)
        return [] if ok else [f"{where}: {wf!r} -> {gf!r}"]
    return [] if want == got else [f"{where}: {want!r} -> {got!r}"]


def test_the_tolerant_comparison_sees_a_change_beyond_its_tolerance_and_none_below():
    base = _plain({"rms": 0.0035, "events": ["t=1.0 lost 2"], "n": 3, "nan": float("nan")})
    near = _plain({"rms": 0.0035 * (1 + 1e-12), "events": ["t=1.0 lost 2"], "n": 3, "nan": float("nan")})
    far = _plain({"rms": 0.0035 * (1 + 1e-6), "events": ["t=1.0 lost 2"], "n": 3, "nan": float("nan")})
    assert _numbers_close(base, near, "m") == []
    assert _numbers_close(base, far, "m") == ["m.rms: 0.0035 -> 0.0035000035"]
    assert _numbers_close(base, _plain({**{"rms": 0.0035, "n": 4}, "events": ["t=1.0 lost 2"],
                                        "nan": float("nan")}), "m") == ["m.n: 3 -> 4"]


@pytest.mark.timeout(300)
def test_harness_missions_match_the_golden_record(harness_flights):
    got = {name: fly_case(scenario, pers, harness_flights) for name, scenario, pers in CASES}
    env = environment()
    if os.environ.get("QS_UPDATE_GOLDEN") == "1":
        GOLDEN.parent.mkdir(exist_ok=True)
        GOLDEN.write_text(json.dumps({"_environment": env, **got}, indent=1, sort_keys=True) + "\n")
    want = json.loads(GOLDEN.read_text())
    recorded_env = want.pop("_environment", None)
    assert sorted(got) == sorted(want)
    exact = recorded_env == env
    if not exact:
        warnings.warn(f"golden record made in {recorded_env}, this is {env}: compared to 1e-9, not bit for bit")
    for name in want:
        w, g = want[name], got[name]
        if exact:
            diff = sorted(k for k in set(w["metrics"]) | set(g["metrics"])
                          if w["metrics"].get(k) != g["metrics"].get(k))
            assert not diff, f"{name}: metrics differ: {diff}"
            assert g["positions_sha256"] == w["positions_sha256"], f"{name}: recorded positions differ"
            assert g["tlog_sha256"] == w["tlog_sha256"], f"{name}: the tlog (frames both ways) differs"
        else:
            diff = _numbers_close(w["metrics"], g["metrics"], "metrics")
            assert not diff, f"{name}: metrics differ beyond 1e-9: {diff[:10]}"
            wp, gp = np.asarray(w["positions_sampled"]), np.asarray(g["positions_sampled"])
            assert wp.shape == gp.shape, f"{name}: {wp.shape} position samples recorded, {gp.shape} flown"
            worst = float(np.max(np.abs(wp - gp))) if wp.size else 0.0
            assert worst <= POSITIONS_ATOL_M, f"{name}: positions differ by up to {worst:.3g} m"
