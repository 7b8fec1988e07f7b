"""Scenarios flown by the real firmware and the real ground station through the real MAVLink encoding, on
the in-memory link (tests/harness.py): deterministic, no sockets, no wall clock."""
from __future__ import annotations

import pytest

from gcs import report
from scenarios.metrics import pair_distances
from scenarios.spec import load
from tests import harness


def fly(name: str, tmp_path, personalities=None, **build):
    spec = load(name)
    h = harness.build(spec, personalities=personalities, **build)
    pos = h.run(90.0)
    assert h.mission.finished and h.mission.succeeded, (h.mission.error, h.mission.events[-3:])
    metrics, _ = report.write_outputs(h.mission, tmp_path, plots=False)
    h.close()
    return spec, metrics, pos


@pytest.mark.timeout(240)
def test_paper_s1_d1_through_the_real_firmware_meets_thresholds(harness_flights):
    """The session's paper-s1-d1 harness flight (shared with test_golden, which proves it bit for bit
    reproducible: a fresh flight matches the record, so two runs agree)."""
    f = harness_flights.fly("paper-s1-d1")
    spec, m1, pos = f["spec"], f["metrics"], f["positions"]
    assert f["mission"].finished and f["mission"].succeeded, (f["mission"].error, f["mission"].events[-3:])
    assert m1["outcome"] == "COMPLETE"
    # issue 4: the core thresholds with at most 2x slack on the error figures
    assert m1["leader_tracking_rms_m"] < 0.02 and m1["leader_tracking_max_m"] < 0.06
    assert m1["formation_settle_s"] < 5.0 * 2
    assert m1["formation_rms_m"] < 0.02 and m1["formation_max_m"] < 0.10
    assert m1["min_pair_distance_after_settle_m"] > spec.spacing_m - 0.3
    assert pair_distances(pos).min() > 0.5  # the co-located start included


@pytest.mark.timeout(240)
def test_paper_s2_noise_through_the_real_firmware(tmp_path):
    """paper-s2's pitch noise acts on the SITL's vehicles; thresholds of the core issue with 2x slack."""
    spec, m, pos = fly("paper-s2", tmp_path)
    assert m["outcome"] == "COMPLETE"
    assert m["leader_tracking_rms_m"] < 0.04 and m["leader_tracking_max_m"] < 0.10
    assert m["formation_rms_m"] < 0.06 and m["formation_max_m"] < 0.20
    assert pair_distances(pos).min() > 0.5


@pytest.mark.timeout(240)
def test_px4_offboard_temporarily_rejected_is_asked_again(tmp_path, monkeypatch):
    """With PX4's documented rule (QS_OF_STRICT 1: more than 1 s of setpoints) and too short a setpoint stream
    before the switch (0.6 s), the real PX4 firmware answers TEMPORARILY_REJECTED; the ground station keeps
    streaming and asks again, and the mission flies.  With a single attempt allowed the same mission fails: the
    retry is what saves it.  (With the default rule, PX4's code, the other PX4 scenarios here fly.)"""
    from gcs.profiles import Px4Profile

    strict = {"QS_OF_STRICT": 1}
    monkeypatch.setattr(Px4Profile, "stream_before_engage_s", 0.6)
    spec, m, _ = fly("paper-s1-d1", tmp_path / "retry", personalities=["px4"], param_overrides=strict)
    assert m["outcome"] == "COMPLETE"
    monkeypatch.setattr(Px4Profile, "engage_attempts", 1)
    h = harness.build(load("paper-s1-d1"), personalities=["px4"], param_overrides=strict)
    h.run(30.0)
    assert h.mission.finished and not h.mission.succeeded
    assert "TEMPORARILY_REJECTED" in (h.mission.error or "")
    h.close()
