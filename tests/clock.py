"""The one simulated clock of the tests: a callable returning `t`, which the test (or the harness) sets from
the simulated time it steps; handed to the ground station as its wall clock and to link code as its clock."""
from __future__ import annotations


class SimClock:
    def __init__(self, t: float = 0.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t
