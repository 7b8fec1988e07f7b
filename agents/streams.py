"""Which telemetry message is due when, in simulated time (`StreamScheduler`, one per vehicle).

Rates come from three sources, highest priority first (as ArduPilot's GCS_MAVLINK does):
SET_MESSAGE_INTERVAL overrides per message (-1 stops a message, 0 returns it to its default), then the
ArduPilot stream-group rates set by REQUEST_DATA_STREAM / the SR0_* parameters, then the personality's
default streams.  Intervals are kept in phase (``next_due += interval``), so the rate over a window is exact to
one control tick; a rate above the control rate is capped at the control rate.
"""
from __future__ import annotations

import math


class StreamScheduler:
    """Per-vehicle periodic messages: ``due(t_s)`` returns the message ids to send this tick."""

    def __init__(self, defaults_hz: dict[int, float], control_hz: float) -> None:
        self.control_hz = float(control_hz)
        self._defaults_hz = dict(defaults_hz)
        self._group_hz: dict[int, float] = {}
        self._override_s: dict[int, float] = {}  # msgid -> interval (s); math.inf = stopped
        self._interval_s: dict[int, float] = {}
        self._next_s: dict[int, float] = {}
        self._next_any = math.inf
        self._now = 0.0
        self._recompute()

    # ---- configuration ------------------------------------------------------------------------------
    def set_default_hz(self, msgid: int, hz: float) -> None:
        self._defaults_hz[msgid] = hz
        self._recompute()

    def set_group_hz(self, msgids: tuple[int, ...], hz: float) -> None:
        for m in msgids:
            self._group_hz[m] = float(hz)
        self._recompute()

    def set_interval_us(self, msgid: int, interval_us: float) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL semantics: -1 stop, 0 default, > 0 interval in microseconds."""
        if interval_us < 0:
            self._override_s[msgid] = math.inf
        elif interval_us == 0:
            self._override_s.pop(msgid, None)
        else:
            self._override_s[msgid] = interval_us * 1e-6
        self._recompute()

    def interval_us(self, msgid: int) -> int:
        """For MESSAGE_INTERVAL: the interval in us, -1 when the message is not streamed."""
        s = self._interval_s.get(msgid)
        return -1 if s is None else int(round(s * 1e6))

    def rates_hz(self) -> dict[int, float]:
        return {m: 1.0 / s for m, s in self._interval_s.items()}

    def _recompute(self) -> None:
        min_s = 1.0 / self.control_hz
        new: dict[int, float] = {}
        for m in set(self._defaults_hz) | set(self._group_hz) | set(self._override_s):
            if m in self._override_s:
                s = self._override_s[m]
            elif self._group_hz.get(m, 0.0) > 0:
                s = 1.0 / self._group_hz[m]
            elif m in self._group_hz and m not in self._defaults_hz:
                continue
            elif self._defaults_hz.get(m, 0.0) > 0:
                s = 1.0 / self._defaults_hz[m]
            else:
                continue
            if math.isfinite(s):
                new[m] = max(s, min_s)
        for m, s in new.items():
            if m not in self._next_s:
                self._next_s[m] = self._now  # a new stream starts at once
            elif self._interval_s.get(m) != s:
                self._next_s[m] = min(self._next_s[m], self._now + s)
        for m in list(self._next_s):
            if m not in new:
                del self._next_s[m]
        self._interval_s = new
        self._next_any = min(self._next_s.values(), default=math.inf)

    # ---- per tick -------------------------------------------------------------------------------------
    def due(self, t_s: float) -> list[int]:
        self._now = t_s
        if t_s + 1e-9 < self._next_any:
            return []
        out = []
        eps = 1e-9
        for m, nxt in self._next_s.items():
            if t_s + eps >= nxt:
                out.append(m)
                s = self._interval_s[m]
                nxt += s
                if nxt <= t_s + eps:  # fell behind by more than one interval: restart the phase
                    nxt = t_s + s
                self._next_s[m] = nxt
        self._next_any = min(self._next_s.values(), default=math.inf)
        return out
