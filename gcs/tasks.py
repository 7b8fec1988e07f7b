"""Cooperative per-vehicle procedures (set a parameter and check the echo, switch mode, arm) on one event loop.

A procedure is a generator that yields `Wait`s: a condition, a timeout in fleet time, and an optional resend
action repeated until the condition holds (MAVLink is unreliable: a command or PARAM_SET is repeated, as
MAVProxy and MAVSDK do).  `TaskRunner.step()` advances every procedure whose condition holds, resends what is
due, and throws `StepTimeout` into a procedure whose wait expired.  No threads, no sleeps.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Generator


class StepTimeout(Exception):
    pass


class ProcedureFailed(Exception):
    """A vehicle refused or never answered a step; the message is one line for users."""


@dataclasses.dataclass
class Wait:
    done: Callable[[], bool]
    timeout_s: float
    what: str
    resend: Callable[[], None] | None = None
    resend_every_s: float = 0.5
    round_trip: object | None = None
    """An exchange (one request, one answer: `done`) with this gcs.quality.RoundTrip: resent no sooner than the
    round trip (`interval_s`), its timeout stretched by as much, and measured when answered after one send."""


Procedure = Generator[Wait, None, None]


@dataclasses.dataclass
class _Task:
    key: object
    gen: Procedure
    wait: Wait | None = None
    t0_s: float = 0.0
    wall0_s: float = 0.0
    last_send_t_s: float = -math.inf
    last_send_wall_s: float = -math.inf
    sends: int = 0
    first_send_t_s: float = math.nan


class TaskRunner:
    """Runs procedures keyed (for example) by sysid.  `failed` maps key -> message, `finished` is a set."""

    def __init__(self, wall_backstop_factor: float = 2.0, wall_backstop_extra_s: float = 1.0) -> None:
        self._tasks: dict[object, _Task] = {}
        self.failed: dict[object, str] = {}
        self.finished: set[object] = set()
        self._factor = wall_backstop_factor
        self._extra = wall_backstop_extra_s
        self.loss = 0.0
        """The link's loss rate (gcs.quality.SeqLoss, the worst live vehicle's): a resend it explains is no
        reason to back off (gcs.quality.RoundTrip.resent)."""
        self.patience = 1.0
        """A factor on the timeout of every wait (a lossy link: gcs.quality.patience): one that resends loses
        requests and answers, one that waits for a periodic message (a mode or armed state in the 1 Hz HEARTBEAT)
        loses those messages."""

    def start(self, key: object, gen: Procedure, t_s: float, wall_s: float) -> None:
        self.failed.pop(key, None)
        self.finished.discard(key)
        task = _Task(key, gen)
        self._tasks[key] = task
        self._advance(task, t_s, wall_s, None)

    def cancel(self, key: object) -> None:
        task = self._tasks.pop(key, None)
        if task is not None:
            task.gen.close()

    def running(self, key: object | None = None) -> bool:
        return bool(self._tasks) if key is None else key in self._tasks

    def waiting_on(self, key: object) -> str | None:
        t = self._tasks.get(key)
        return t.wait.what if t is not None and t.wait is not None else None

    def _advance(self, task: _Task, t_s: float, wall_s: float, exc: Exception | None) -> None:
        try:
            wait = task.gen.throw(exc) if exc is not None else next(task.gen)
        except StopIteration:
            self._tasks.pop(task.key, None)
            self.finished.add(task.key)
            return
        except (ProcedureFailed, StepTimeout) as e:
            self._tasks.pop(task.key, None)
            self.failed[task.key] = str(e)
            return
        task.wait = wait
        task.t0_s, task.wall0_s = t_s, wall_s
        task.last_send_t_s = task.last_send_wall_s = -math.inf
        task.sends, task.first_send_t_s = 0, t_s
        self._maybe_resend(task, t_s, wall_s)

    @staticmethod
    def _every_s(w: Wait) -> float:
        return w.resend_every_s if w.round_trip is None else w.round_trip.interval_s(w.resend_every_s)

    def _maybe_resend(self, task: _Task, t_s: float, wall_s: float) -> None:
        w = task.wait
        if w is None or w.resend is None:
            return
        every = self._every_s(w)
        if t_s - task.last_send_t_s >= every or wall_s - task.last_send_wall_s >= every:
            if task.sends and w.round_trip is not None:
                w.round_trip.resent(self.loss)
            w.resend()
            task.sends += 1
            task.last_send_t_s, task.last_send_wall_s = t_s, wall_s

    def step(self, t_s: float, wall_s: float) -> None:
        for task in list(self._tasks.values()):
            # a finished wait may immediately be followed by another already satisfied: bounded loop
            for _ in range(16):
                w = task.wait
                if w is None or task.key not in self._tasks:
                    break
                if w.done():
                    if w.round_trip is not None and task.sends == 1:  # Karn's rule: one request, its answer
                        w.round_trip.sample(t_s - task.first_send_t_s)
                    self._advance(task, t_s, wall_s, None)
                    continue
                fleet_elapsed = t_s - task.t0_s
                wall_elapsed = wall_s - task.wall0_s
                timeout_s = w.timeout_s * self.patience
                if w.round_trip is not None:  # as many attempts as at the base interval
                    timeout_s *= self._every_s(w) / w.resend_every_s
                if fleet_elapsed > timeout_s or wall_elapsed > self._factor * timeout_s + self._extra:
                    self._advance(task, t_s, wall_s, StepTimeout(f"timed out waiting for {w.what}"))
                    continue
                self._maybe_resend(task, t_s, wall_s)
                break
