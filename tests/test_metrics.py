"""scenarios.metrics: the streamed figures equal the whole-array oracle (tests/metrics_oracle.py) bit for bit,
however the samples are chunked; the closest-pair search over a spatial index equals all pairs; memory grows
as O(N) per sample, not O(N^2)."""
from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from scenarios import metrics
from scenarios.metrics import PairMinimum, compute_metrics
from tests.metrics_oracle import all_pair_distances, batch_metrics


def _synthetic(k: int, n: int, seed: int = 1) -> dict:
    """A noisy take-off, hold and landing of n vehicles near their slots, sampled at 200 Hz."""
    rng = np.random.default_rng(seed)
    t = np.arange(1, k + 1) / 200.0
    slots = np.column_stack((np.arange(1, n), np.zeros(n - 1), np.zeros(n - 1))) * 1.5
    yaw = 0.3 * np.sin(0.2 * t)
    ref = np.column_stack((0.1 * t, np.zeros(k), -np.minimum(t, 1.0)))
    lead = ref + rng.normal(scale=0.01, size=(k, 3))
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    fol = lead[:, None, :] + np.stack((c * slots[:, 0] - s * slots[:, 1], s * slots[:, 0] + c * slots[:, 1],
                                       np.zeros((k, n - 1))), axis=-1)
    fol = fol + rng.normal(scale=0.05, size=fol.shape) * np.exp(-t)[:, None, None]
    pos = np.concatenate((lead[:, None], fol), axis=1)
    pwm = np.clip(1500.0 + rng.normal(scale=200.0, size=(k, n, 4)), 1000.0, 2000.0)
    armed = rng.random((k, n)) > 0.05
    return dict(t=t, pos_ned_m=pos, leader_ref_ned_m=ref, leader_yaw_rad=yaw, slots_frd_m=slots, pwm_us=pwm,
                armed=armed, rotor_thrust_n=(pwm - 1000.0) / 1000.0 * 9.0, hover_rotor_thrust_n=4.5,
                t_takeoff_end_s=1.0, t_land_start_s=t[-1] - 1.0, t_land_end_s=t[-1] - 0.2,
                t_hover_window_s=(t[-1] - 2.0, t[-1] - 1.0), burst_onset_s=1.5)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("chunk", [1, 7, 256, 10_000])
def test_streamed_metrics_equal_the_whole_array_oracle_bit_for_bit(monkeypatch, chunk):
    data = _synthetic(1500, 6)
    expected = batch_metrics(**data)
    monkeypatch.setattr(metrics, "CHUNK_SAMPLES", chunk)
    got = compute_metrics(**data)
    assert got == expected
    assert got["formation_settle_s"] is not None and got["recovery_s"] is not None  # every figure exercised


@pytest.mark.timeout(60)
def test_indexed_pair_minimum_equals_all_pairs():
    """Random walks fast enough to force many rebuilds, a tight cluster, a coincident pair, a NaN sample."""
    rng = np.random.default_rng(7)
    k, n = 400, 60
    pos = np.cumsum(rng.normal(scale=0.15, size=(k, n, 3)), axis=0) + rng.uniform(-6, 6, size=(1, n, 3))
    pos[100:140, 5] = pos[100:140, 9]  # two vehicles at one point
    pos[200:260, :10] = pos[200:260, :1] + rng.normal(scale=0.05, size=(60, 10, 3))  # a cluster
    pos[300, 3, 1] = np.nan
    expected = all_pair_distances(pos)
    pm = PairMinimum(n, direct=False)
    got = np.concatenate([pm.add(pos[i:i + 37]) for i in range(0, k, 37)])
    np.testing.assert_array_equal(got, expected)
    np.testing.assert_array_equal(PairMinimum(n, direct=True).add(pos), expected)
    assert PairMinimum(1).add(pos[:, :1]).tolist() == [np.inf] * k


def _present_oracle(pos: np.ndarray, present: np.ndarray) -> np.ndarray:
    """Sample by sample, every pair of the vehicles present there (inf with fewer than two)."""
    return np.array([all_pair_distances(pos[k:k + 1, present[k]])[0] for k in range(pos.shape[0])])


@pytest.mark.timeout(60)
@pytest.mark.parametrize("direct", [True, False], ids=["direct", "indexed"])
def test_pair_minimum_over_the_present_vehicles_equals_their_pairs_alone(direct):
    """Vehicles absent over random stretches (a lost vehicle's held sample, a NaN one among them): the minimum
    is every present pair's, bit for bit, inf where fewer than two are present; the absent are never nearest,
    even where they sit on a present vehicle."""
    rng = np.random.default_rng(11)
    k, n = 300, 40
    pos = np.cumsum(rng.normal(scale=0.15, size=(k, n, 3)), axis=0) + rng.uniform(-6, 6, size=(1, n, 3))
    present = np.ones((k, n), dtype=bool)
    for i in rng.choice(n, size=12, replace=False):
        a = int(rng.integers(0, k - 10))
        present[a:a + int(rng.integers(5, 120)), i] = False
    absent = np.argwhere(~present)
    pos[absent[:, 0], absent[:, 1]] = pos[absent[:, 0], (absent[:, 1] + 1) % n]  # on a neighbour's place
    pos[absent[0, 0], absent[0, 1], 2] = np.nan
    present[250:260] = False
    present[250:255, 3] = True  # one vehicle alone: no pair
    present[255:260, 3:5] = True
    expected = _present_oracle(pos, present)
    pm = PairMinimum(n, direct=direct)
    got = np.concatenate([pm.add(pos[i:i + 37], present[i:i + 37]) for i in range(0, k, 37)])
    np.testing.assert_array_equal(got, expected)
    assert np.all(np.isinf(got[250:255])) and np.all(np.isfinite(got[255:260]))
    assert np.all(got[present.all(axis=1)] == all_pair_distances(pos[present.all(axis=1)]))


@pytest.mark.timeout(60)
def test_metrics_memory_is_o_n_per_sample():
    """K = 2000 samples of N = 200 vehicles: all pairs at once would take 1.9 GB; the stream keeps
    K (N + 2) floats (3.2 MB) plus bounded temporaries."""
    k, n = 2000, 200
    rng = np.random.default_rng(3)
    data = _synthetic(k, n)
    data["pos_ned_m"] = data["pos_ned_m"] + rng.normal(scale=0.2, size=(1, n, 3))
    tracemalloc.start()
    try:
        compute_metrics(**data)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 24e6, peak
