"""The offline scenario runner against the issue's acceptance thresholds (each built-in scenario flown once per
session), determinism, metrics.json, and the swarm-sim CLI (outputs, and clean errors on bad input)."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from model.airframe import Airframe
from scenarios import cli
from scenarios.offline import run_scenario
from scenarios.spec import load

METRIC_KEYS = ("leader_tracking_rms_m", "leader_tracking_max_m", "formation_settle_s", "formation_rms_m",
               "formation_max_m", "recovery_s", "min_pair_distance_m", "min_pair_distance_after_settle_m",
               "pwm_min_us", "pwm_max_us", "pwm_hover_us", "pwm_saturated_fraction", "energy_ratio", "outcome")
PNGS = ("trajectory_xyz.png", "quaternions.png", "pwm.png", "top_view.png")


def interrupt_at(t_stop_s: float):
    """A progress callback that presses Ctrl-C once the run reaches t_stop_s."""
    def progress(t, t_end):
        if t >= t_stop_s:
            raise KeyboardInterrupt

    return progress


@pytest.fixture(scope="module")
def runs():
    """name -> RunResult, each scenario flown at most once in the module."""
    cache: dict = {}

    def get(name: str):
        if name not in cache:
            cache[name] = run_scenario(load(name))
        return cache[name]

    return get


def _check_paper_s1_family(result, spacing_m: float, settle_within_s: float) -> None:
    m = result.metrics
    assert result.spec.spacing_m == spacing_m
    assert m["outcome"] == "COMPLETE"
    assert m["leader_tracking_rms_m"] < 0.01
    assert m["leader_tracking_max_m"] < 0.03
    assert m["formation_settle_s"] is not None and m["formation_settle_s"] < settle_within_s
    assert m["formation_rms_m"] < 0.01
    assert m["formation_max_m"] < 0.05
    assert m["min_pair_distance_after_settle_m"] > spacing_m - 0.15
    assert abs(m["pwm_hover_us"] - Airframe().hover_pwm_us) < 20.0
    assert m["pwm_saturated_fraction"] < 0.005
    assert m["energy_ratio"] < 1.01
    assert m["min_pair_distance_m"] > 0.5  # the co-located start never ends in a collision
    assert m["recovery_s"] is None


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_paper_s1_thresholds(runs):
    r = runs("paper-s1")
    assert r.spec.spawn == "co-located" and r.spec.n_vehicles == 3 and r.spec.shape == "triangle"
    _check_paper_s1_family(r, 10.0, 15.0)


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_paper_s1_d1_thresholds(runs):
    _check_paper_s1_family(runs("paper-s1-d1"), 1.0, 5.0)


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_paper_s2_thresholds(runs):
    r = runs("paper-s2")
    m = r.metrics
    assert r.spec.noise, "paper-s2 must carry its documented default noise"
    assert m["outcome"] == "COMPLETE"
    assert m["leader_tracking_rms_m"] < 0.02
    assert m["leader_tracking_max_m"] < 0.05
    assert m["formation_rms_m"] < 0.03
    assert m["formation_max_m"] < 0.10
    assert m["min_pair_distance_m"] > 0.5
    # the noise really acted: the formation is rougher than without it
    assert m["formation_max_m"] > 2.0 * runs("paper-s1").metrics["formation_max_m"]


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_paper_s2_burst_recovers_within_5_s(runs):
    r = runs("paper-s2-burst")
    m = r.metrics
    assert r.spec.burst
    assert m["outcome"] == "COMPLETE"
    assert m["recovery_s"] is not None
    assert 0.0 <= m["recovery_s"] < 5.0
    assert m["min_pair_distance_m"] > 0.5


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_runs_are_deterministic(runs):
    a = runs("paper-s1-d1")
    b = run_scenario(load("paper-s1-d1"))
    assert a.metrics == b.metrics
    np.testing.assert_array_equal(a.log.pos_ned_m, b.log.pos_ned_m)
    np.testing.assert_array_equal(a.log.pwm_us, b.log.pwm_us)


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_cli_run_writes_metrics_and_figures(runs, tmp_path, capsys):
    rc = cli.main(["run", "paper-s1-d1", "--out", str(tmp_path), "--quiet"])
    assert rc == 0
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    for key in METRIC_KEYS:
        assert key in metrics, key
    assert metrics["outcome"] == "COMPLETE"
    assert metrics["hover_pwm_predicted_us"] == pytest.approx(Airframe().hover_pwm_us)
    # the CLI flies the same run as the Python entry point, to the last bit
    ref = runs("paper-s1-d1").metrics
    for key in METRIC_KEYS:
        assert metrics[key] == ref[key], key
    for png in PNGS:
        data = (tmp_path / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 1000, png
    out = capsys.readouterr()
    assert "COMPLETE" in out.out


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_every_metric_key_is_present_in_every_run(runs):
    for name in ("paper-s1", "paper-s1-d1", "paper-s2", "paper-s2-burst"):
        m = runs(name).metrics
        assert set(METRIC_KEYS) <= set(m), name
        for key in METRIC_KEYS:
            v = m[key]
            assert v is None or isinstance(v, (int, float, str)), (name, key)
        json.dumps(m)  # serialisable


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_streamed_metrics_equal_the_whole_array_oracle(runs):
    """The runner's metrics, fed period by period, are bit for bit the whole-array figures of its full-rate log."""
    from model import quaternion as quat
    from tests.metrics_oracle import batch_metrics

    for name in ("paper-s1", "paper-s1-d1", "paper-s2", "paper-s2-burst"):
        r = runs(name)
        spec, plan, log = r.spec, r.plan, r.log
        assert log.t_s.size == int(round(r.metrics["sim_duration_s"] * spec.control_hz))  # every period logged
        burst = min(nz.t_start_s for nz in spec.noise) if spec.burst else None
        expected = batch_metrics(
            t=log.t_s, pos_ned_m=log.pos_ned_m, leader_ref_ned_m=log.leader_ref_ned_m,
            leader_yaw_rad=quat.yaw_of(log.q_wxyz[:, 0]), slots_frd_m=plan.slot_final_frd_m, pwm_us=log.pwm_us,
            armed=log.armed, rotor_thrust_n=log.rotor_thrust_n, hover_rotor_thrust_n=Airframe().hover_rotor_thrust_n,
            t_takeoff_end_s=plan.t_takeoff_end_s, t_land_start_s=plan.t_land_start_s, t_land_end_s=plan.t_land_end_s,
            t_hover_window_s=(plan.t_path_end_s + 0.5, plan.t_land_start_s), burst_onset_s=burst)
        assert {k: r.metrics[k] for k in expected} == expected, name
        assert r.metrics["sim_duration_s"] == pytest.approx(plan.t_end_s, abs=1.0 / spec.control_hz)


@pytest.mark.timeout(60)
def test_a_long_log_is_decimated_and_the_metrics_are_not(tmp_path):
    """Past the log's budget the log keeps every d-th period; the metrics still see every period."""
    from scenarios.offline import run_scenario, write_outputs

    full = run_scenario(load("paper-s1-d1"), progress=interrupt_at(3.0))
    thin = run_scenario(load("paper-s1-d1"), progress=interrupt_at(3.0), log_max_vehicle_samples=3000)
    every = math.ceil(math.ceil(full.plan.t_end_s * 200 - 1e-9) * 3 / 3000)
    assert every > 1 and thin.metrics == full.metrics
    np.testing.assert_array_equal(thin.log.t_s, full.log.t_s[::every])
    np.testing.assert_array_equal(thin.log.pos_ned_m, full.log.pos_ned_m[::every])
    np.testing.assert_array_equal(thin.log.leader_ref_ned_m, full.log.leader_ref_ned_m[::every])
    write_outputs(thin, tmp_path, plots=False)
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["sim_duration_s"] == pytest.approx(3.0, abs=0.02) and saved["wall_s"] > 0.0
    assert saved["aborted_by"] == "interrupt"


# ---- bad input ---------------------------------------------------------------------------------------------
def _expect_clean_error(capsys, argv) -> str:
    rc = cli.main(argv)
    out = capsys.readouterr()
    assert rc == 2
    err = out.err.strip()
    assert err, "an error message is expected on stderr"
    assert "\n" not in err, err
    assert "Traceback" not in out.err
    assert err.startswith("swarm-sim: error:")
    return err


@pytest.mark.timeout(30)
def test_cli_unknown_scenario(tmp_path, capsys):
    err = _expect_clean_error(capsys, ["run", "no-such-scenario", "--out", str(tmp_path / "o"), "--quiet"])
    assert "no-such-scenario" in err
    assert not (tmp_path / "o").exists()


@pytest.mark.timeout(30)
@pytest.mark.parametrize("text, hint", [
    ("a = [\n", "TOML"),
    ('shape = "hexagon"\n', "hexagon"),
    ('path_ned_m = [[0.0, "a", -1.0]]\n', "path_ned_m"),
    ('path_ned_m = [[0.0, 0.0]]\n', "waypoint"),
    ('spacing_m = "ten"\n', "spacing_m"),
    ('unknown_key = 1\n', "unknown_key"),
], ids=["malformed-toml", "unknown-shape", "non-numeric-waypoint", "short-waypoint", "non-numeric-spacing",
        "unknown-key"])
def test_cli_bad_toml(tmp_path, capsys, text, hint):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    err = _expect_clean_error(capsys, ["run", str(f), "--out", str(tmp_path / "o"), "--quiet", "--no-plots"])
    assert hint in err


@pytest.mark.timeout(30)
def test_cli_missing_toml_file(tmp_path, capsys):
    _expect_clean_error(capsys, ["run", str(tmp_path / "absent.toml"), "--out", str(tmp_path / "o"), "--quiet"])


@pytest.mark.timeout(30)
def test_cli_noise_not_a_table(tmp_path, capsys):
    f = tmp_path / "bad.toml"
    f.write_text("noise = 5\n")
    _expect_clean_error(capsys, ["run", str(f), "--out", str(tmp_path / "o"), "--quiet", "--no-plots"])


@pytest.mark.timeout(30)
def test_spec_rejects_boolean_waypoint(tmp_path):
    from scenarios.spec import ScenarioError

    f = tmp_path / "bad.toml"
    f.write_text("path_ned_m = [[0.0, true, -1.0]]\n")
    with pytest.raises(ScenarioError):
        load(str(f))


@pytest.mark.timeout(60)
def test_ctrl_c_keeps_the_run_so_far(tmp_path):
    """Ctrl-C in the middle of an offline run ends it with outcome ABORTED and keeps every sample flown."""
    from scenarios.offline import run_scenario, write_outputs

    r = run_scenario(load("paper-s1-d1"), progress=interrupt_at(5.0))
    assert r.outcome.value == "ABORTED" and r.metrics["outcome"] == "ABORTED"
    n = r.log.t_s.size
    assert 5.0 <= r.log.t_s[-1] < 5.1
    np.testing.assert_allclose(r.log.t_s, np.arange(1, n + 1) / 200.0)  # every control period, none padded
    assert r.log.pos_ned_m[-1, 0, 2] == pytest.approx(-1.0, abs=0.02)  # it was flying
    write_outputs(r, tmp_path, plots=False)
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["outcome"] == "ABORTED"

    def interrupt_at_once(t, t_end):
        raise KeyboardInterrupt

    early = run_scenario(load("paper-s1-d1"), progress=interrupt_at_once)
    assert early.outcome.value == "ABORTED" and early.log.t_s.size == 1
