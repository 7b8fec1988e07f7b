"""One simulated world clock for every SITL process of one swarm (issue 10, section 4).

A swarm sharded over processes (`swarm-sitl --processes K`), or spread over hosts, shares one *epoch*: a
CLOCK_REALTIME instant (`time.time()`, seconds since 1970) at which the world's simulated time is 0.  At wall
instant `w` the world's simulated time is `(w - epoch) * speedup`, and every process has stepped exactly the
control ticks whose end lies at or before it: tick k (ending at simulated k * dt) is stepped at
`epoch + k * dt / speedup` or later, never earlier.  So all processes read the same quantised function of the
wall clock, whenever they started: a process that starts late joins at the world's current time (its vehicles,
built and on the ground, begin there: `SwarmSitl.start_at`), one that falls behind (a stalled host, a speedup the CPU does not hold)
catches up by stepping and counts the lag, instead of drifting.  Across hosts this holds to the accuracy of their
clock synchronisation (NTP: about a millisecond on a LAN; PTP: microseconds).

The clock is injected (`clock`): only the pacing loop (agents/cli.py) reads it; the simulation never does.
"""
from __future__ import annotations

import math
import time
from typing import Callable

LATE_TICKS = 2
"""A tick stepped more than this many control periods after its wall instant is a late tick (counted)."""


class WorldClock:
    """The pacing of one process against the world's epoch, and what it tells about its lag."""

    def __init__(self, epoch_s: float, speedup: float, dt_s: float,
                 clock: Callable[[], float] = time.time) -> None:
        if not (math.isfinite(epoch_s) and speedup > 0 and math.isfinite(speedup) and dt_s > 0):
            raise ValueError("a world clock needs a finite epoch, a speedup > 0 and a control period > 0")
        self.epoch_s = epoch_s
        self.speedup = speedup
        self.dt_s = dt_s
        self.clock = clock
        self.joined_at_s: float | None = None
        """The world's simulated time when this process first stepped (None before)."""
        self.join_ticks = 0
        """Ticks stepped back to back to join the world at `joined_at_s`."""
        self.late_ticks = 0
        """Ticks stepped more than LATE_TICKS control periods late after joining (caught up by stepping)."""
        self.max_lag_s = 0.0
        """The largest lag after joining, simulated seconds: how far this process's time fell behind the world's."""
        self._joining = True

    def world_s(self, wall_s: float | None = None) -> float:
        """The world's simulated time at wall instant `wall_s` (now if None), unquantised."""
        return ((self.clock() if wall_s is None else wall_s) - self.epoch_s) * self.speedup

    def ticks_due(self, wall_s: float | None = None) -> int:
        """The ticks the world has completed at `wall_s` (now if None; 0 before the epoch)."""
        return max(0, math.floor(self.world_s(wall_s) / self.dt_s + 1e-9))

    def wall_of_tick(self, k: int) -> float:
        """The wall instant at which tick k (ending at simulated k * dt) is due."""
        return self.epoch_s + k * self.dt_s / self.speedup

    def note_step(self, k: int, wall_s: float) -> None:
        """Tick k is being stepped at `wall_s` (at or after `wall_of_tick(k)`): the join and lag accounting."""
        lag_s = max(0.0, self.world_s(wall_s) - k * self.dt_s)
        if self._joining:
            if self.joined_at_s is None:
                self.joined_at_s = self.world_s(wall_s)
            if lag_s <= LATE_TICKS * self.dt_s:
                self._joining = False
            else:
                self.join_ticks += 1
            return
        if lag_s > LATE_TICKS * self.dt_s:
            self.late_ticks += 1
        self.max_lag_s = max(self.max_lag_s, lag_s)

    def summary(self) -> str:
        if self.joined_at_s is None:
            joined = "not yet"
        else:
            joined = (f"at {self.joined_at_s:.3f} s ({self.join_ticks} ticks to catch up"
                      + ("; still behind: the speedup is not held)" if self._joining else ")"))
        return (f"world clock: epoch {self.epoch_s:.6f} x{self.speedup:g}, joined {joined}, "
                f"late ticks {self.late_ticks}, max lag {self.max_lag_s * 1e3:.1f} ms")


__all__ = ["WorldClock", "LATE_TICKS"]
