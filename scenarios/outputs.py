"""What a run leaves in its output folder, the same for the offline runner (scenarios/offline.py) and the ground
station (gcs/report.py): metrics.json (non-finite floats as null, numpy scalars as numbers, the outcome as its
name) and log.npz (every field of a log dataclass), and the summary printed after a run."""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np

SUMMARY_ROWS = (  # (metrics key, label, unit, scale from the key's SI unit)
    ("leader_tracking_rms_m", "leader tracking RMS", "cm", 100.0),
    ("leader_tracking_max_m", "leader tracking max", "cm", 100.0),
    ("formation_settle_s", "formation settles", "s", 1.0),
    ("formation_rms_m", "formation RMS", "cm", 100.0),
    ("formation_max_m", "formation max", "cm", 100.0),
    ("formation_rms_fresh_m", "formation RMS at fresh samples", "cm", 100.0),  # the ground station's (gcs.report)
    ("formation_max_fresh_m", "formation max at fresh samples", "cm", 100.0),
    ("recovery_s", "recovery", "s", 1.0),
    ("min_pair_distance_m", "min pair distance", "m", 1.0),
    ("min_pair_distance_after_settle_m", "min pair distance after settling", "m", 1.0),
    ("pwm_min_us", "PWM min", "us", 1.0),
    ("pwm_max_us", "PWM max", "us", 1.0),
    ("pwm_hover_us", "PWM hover", "us", 1.0),
    ("pwm_saturated_fraction", "PWM saturated", "%", 100.0),
    ("energy_ratio", "energy ratio", "", 1.0),
    ("gcs_command_lag_p99_s", "GCS lag behind the vehicles, p99", "ms", 1000.0),
    ("outcome", "outcome", "", 1.0),
)


def summary_rows(metrics: dict) -> list[str]:
    """One line per SUMMARY_ROWS key the metrics have: label, value in its unit."""
    rows = []
    for key, label, unit, scale in SUMMARY_ROWS:
        if key not in metrics:
            continue
        v = metrics[key]
        if v is None:
            text = "-"
        elif isinstance(v, str):
            text = v
        else:
            text = f"{v * scale:.3f}" if abs(v * scale) < 100 else f"{v * scale:.1f}"
        rows.append(f"  {label:<34} {text:>12} {unit}")
    return rows


def json_clean(v):
    """A metrics value as JSON takes it: non-finite floats None, numpy scalars Python numbers, containers walked."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: json_clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [json_clean(x) for x in v]
    if isinstance(v, np.generic):
        return json_clean(v.item())
    return v


def write_metrics_json(out_dir: Path, metrics: dict) -> Path:
    p = out_dir / "metrics.json"
    p.write_text(json.dumps(json_clean(metrics), indent=2) + "\n")
    return p


def write_log_npz(out_dir: Path, log, *, compressed: bool) -> Path:
    """Every field of the log dataclass as an array of log.npz (`compressed`: floats from telemetry compress,
    a simulation's hardly do)."""
    p = out_dir / "log.npz"
    save = np.savez_compressed if compressed else np.savez
    save(p, **{f.name: np.asarray(getattr(log, f.name)) for f in dataclasses.fields(log)})
    return p
