"""The world clock's pacing (agents/world_clock.py, agents.cli.run with `world`), driven by an injected clock:
a process that starts late joins at the world's time, never steps a tick before its wall instant, and after a
stall catches up by stepping (counting the late ticks) instead of drifting."""
from __future__ import annotations

import math
import types

import pytest

from agents.cli import run
from agents.world_clock import WorldClock

DT = 0.005


class FakeSwarm:
    """Just what the pacing loop touches: a fleet period, a time, a step (which records its wall instant)."""

    def __init__(self, clock) -> None:
        self.fleet = types.SimpleNamespace(dt_s=DT)
        self.steps = 0
        self.clock = clock
        self.stepped_at: list[float] = []
        self.vehicles = []

    @property
    def t_s(self) -> float:
        return self.steps * DT

    def step(self) -> None:
        self.steps += 1
        self.stepped_at.append(self.clock.now)


class FakeClock:
    def __init__(self, now: float) -> None:
        self.now = now
        self.stall_at: float | None = None

    def __call__(self) -> float:
        return self.now

    def sleep(self, s: float) -> None:
        self.now += s
        if self.stall_at is not None and self.now >= self.stall_at:
            self.now += 0.2  # the host stalls 0.2 s once
            self.stall_at = None


@pytest.mark.timeout(10)
@pytest.mark.parametrize("speedup", [1.0, 7.0])
def test_a_late_process_joins_the_world_never_runs_ahead_and_catches_up_after_a_stall(speedup):
    epoch = 1_800_000_000.0
    clock = FakeClock(epoch + 0.5)  # started 0.5 s of wall time after the epoch
    clock.stall_at = epoch + 1.0
    world = WorldClock(epoch, speedup, DT, clock=clock)
    swarm = FakeSwarm(clock)
    run(swarm, speedup=speedup, duration_s=2.0 * speedup, sleep=clock.sleep, world=world)
    assert world.joined_at_s == pytest.approx(0.5 * speedup)
    assert abs(world.join_ticks - 0.5 * speedup / DT) <= 3  # stepped back to back up to the world's time
    for k, wall in enumerate(swarm.stepped_at, start=1):  # tick k never before its instant
        assert wall >= epoch + k * DT / speedup - 1e-9
    # after the stall it caught up: the last tick was stepped within one period of its instant
    assert swarm.stepped_at[-1] - (epoch + len(swarm.stepped_at) * DT / speedup) < DT / speedup + 1e-9
    late = math.floor(0.2 * speedup / DT)
    assert late - 3 <= world.late_ticks <= late + 1, (world.late_ticks, late)
    assert world.max_lag_s == pytest.approx(0.2 * speedup, abs=2 * DT)
    assert "late ticks" in world.summary()


@pytest.mark.timeout(10)
def test_bad_world_clocks_are_refused():
    for args in ((math.nan, 1.0, DT), (1.0, 0.0, DT), (1.0, 1.0, 0.0)):
        with pytest.raises(ValueError):
            WorldClock(*args)
