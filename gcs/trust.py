"""What the ground station believes of the wire, and what it does not: pure helpers, no I/O, no clocks.

* `SeqWindow`: the MAVLink sequence numbers of one stream (one source address, sysid and compid: every
  component has its own counter) and their frames' checksums, which catch a frame that arrives twice (a
  duplicating link, a replay of a recent frame).  `seq` is 8 bits and wraps at 256; the window remembers the last `SEQ_WINDOW` numbers behind
  the newest one.
* `AttitudeWatch`: whether a vehicle flies the attitude the GCS commands, so that another sender's
  SET_ATTITUDE_TARGET is noticed and tracking lag and noise are not: the reported attitude against the commands,
  with a tolerance and a persistence (`observe`), and, where the vehicle reports its attitude target
  (ATTITUDE_TARGET), whether that target is one of ours (`targets_foreign`): a disturbance moves the attitude,
  not the target; a stalled host delays our commands, not the vehicle's attitude.
"""
from __future__ import annotations

import math
from collections import deque

import numpy as np

SEQ_WINDOW = 128
"""Sequence numbers remembered behind the newest: a frame up to this far behind is a duplicate if its number
was seen, else a late (reordered) frame; one further ahead than 255 - SEQ_WINDOW is a new run of the counter."""


class SeqWindow:
    """One stream's recent sequence numbers, each with its frame's checksum.  `seen(seq, crc)`: was this very
    frame delivered already (a duplicate: the same number and the same checksum)?  `mark(seq, crc)` records a
    delivered frame.  The ground station marks only frames its checks accepted, so a forged frame that was
    dropped cannot shadow the genuine frame of the same number; a frame that reuses a number with other content
    (a sender's counter restarted, a boot heartbeat) is not a duplicate."""

    __slots__ = ("newest", "_seen", "_crc")

    def __init__(self) -> None:
        self.newest: int | None = None
        self._seen = 0  # bit k: newest - k was seen
        self._crc: list[int | None] = [None] * 256

    def seen(self, seq: int, crc: int | None = None) -> bool:
        if self.newest is None or self._crc[seq] != crc:
            return False
        ahead = (seq - self.newest) & 0xFF
        if ahead == 0:
            return True
        if ahead < 256 - SEQ_WINDOW:  # newer (a gap is frames lost on the way)
            return False
        return bool(self._seen & (1 << (256 - ahead)))  # 1 .. SEQ_WINDOW behind: late, or a copy

    def mark(self, seq: int, crc: int | None = None) -> None:
        self._crc[seq] = crc
        if self.newest is None:
            self.newest, self._seen = seq, 1
            return
        ahead = (seq - self.newest) & 0xFF
        if 0 < ahead < 256 - SEQ_WINDOW:
            self._seen = ((self._seen << ahead) | 1) & ((1 << SEQ_WINDOW) - 1)
            self.newest = seq
        elif ahead:
            self._seen |= 1 << (256 - ahead)

    def accept(self, seq: int, crc: int | None = None) -> bool:
        """seen + mark: True (and recorded) for a frame not delivered before."""
        if self.seen(seq, crc):
            return False
        self.mark(seq, crc)
        return True


ATTITUDE_TOL_RAD = math.radians(12.0)
"""A reported attitude further than this from every attitude the GCS commanded over the last
`ATTITUDE_LAG_S` departs from it."""
ATTITUDE_LAG_S = 0.4
"""The attitude loop's tracking lag allowed (vehicle time): the commands of this window are all candidates."""
ATTITUDE_PERSIST_S = 0.5
"""A departure must last this long (every attitude sample departing, vehicle time) to be interference."""
TARGET_TOL_RAD = math.radians(2.0)
"""An attitude target echo further than this from every recent command is not ours (float32, tilt limits)."""
TARGET_LAG_S = 1.0
"""The commands of this window (vehicle time) are all candidates for a target echo (another sender's targets
are none of them anyway)..."""
TARGET_LAST = 5
"""...and the last this many commands before the echo, however old: a vehicle keeps its last target while the
GCS is late (a stalled host), and that target is ours."""
TARGET_COUNT = 3
TARGET_WINDOW_S = 1.0
"""Foreign target echoes: this many within this window (vehicle time) are interference (one is not enough)."""


COMMANDS_KEPT = 256
"""Commands remembered per vehicle (a ring: 2.5 s at 100 Hz, more than TARGET_LAG_S at any control rate <= 200 Hz
with one command per sample)."""


class AttitudeWatch:
    """Commands sent to one vehicle (time, attitude: a ring of the last COMMANDS_KEPT) against its reported
    attitude and attitude target samples."""

    def __init__(self, tol_rad: float = ATTITUDE_TOL_RAD, lag_s: float = ATTITUDE_LAG_S,
                 persist_s: float = ATTITUDE_PERSIST_S) -> None:
        self.tol_rad, self.lag_s, self.persist_s = tol_rad, lag_s, persist_s
        self._t = np.full(COMMANDS_KEPT, -math.inf)
        self._q = np.zeros((COMMANDS_KEPT, 4))
        self._k = 0
        self._since: float | None = None
        self.worst_rad = 0.0  # the largest departure seen in a sample (for the record)
        self.worst_target_rad = 0.0
        self.has_target = False  # the vehicle echoes its attitude target: the attitude itself is not judged
        self._foreign_targets: deque[float] = deque()

    def commanded(self, t_s: float, q_wxyz) -> None:
        k = self._k % COMMANDS_KEPT
        self._t[k] = t_s
        self._q[k] = q_wxyz
        self._k += 1

    def _departure(self, t_s: float, q_wxyz, lag_s: float, last: int = 0) -> float | None:
        """The angle (rad) from q to the nearest of the commands of [t_s - lag_s, t_s + 0.05] and of the `last`
        commands for instants up to t_s + 0.05, however old (the one still in force when the GCS was late);
        None if there is none."""
        upto = self._t <= t_s + 0.05
        sel = upto & (self._t >= t_s - lag_s)
        if last and upto.any():
            older = np.flatnonzero(upto & ~sel)
            if older.size:
                sel[older[np.argsort(self._t[older])[-last:]]] = True
        if not sel.any() or not np.all(np.isfinite(q_wxyz)):
            return None  # nothing commanded for this instant (not flying under our setpoints yet)
        d = float(np.max(np.abs(self._q[sel] @ np.asarray(q_wxyz, dtype=float))))
        return 2.0 * math.acos(min(1.0, d))

    def observe_target(self, t_s: float, q_wxyz) -> None:
        """The vehicle's attitude target at t_s: recorded as foreign when it is none of our recent commands."""
        self.has_target = True
        err = self._departure(t_s, q_wxyz, TARGET_LAG_S, last=TARGET_LAST)
        if err is None:
            return
        self.worst_target_rad = max(self.worst_target_rad, err)
        if err > TARGET_TOL_RAD:
            self._foreign_targets.append(t_s)

    def targets_foreign(self, t_s: float) -> bool:
        """TARGET_COUNT foreign target echoes within the TARGET_WINDOW_S before t_s."""
        f = self._foreign_targets
        while f and f[0] < t_s - TARGET_WINDOW_S:
            f.popleft()
        return len(f) >= TARGET_COUNT

    def grounded(self) -> None:
        """The vehicle is on the ground: its attitude is the ground's, and its attitude target its idle's (an
        armed autopilot on the ground holds its target level until the thrust lifts it), neither another
        sender's: no departure persists across this, no foreign target echo counts."""
        self._since = None
        self._foreign_targets.clear()

    def observe(self, t_s: float, q_wxyz) -> float | None:
        """A reported attitude at t_s (same clock as the commands); the departure (rad) once it has persisted
        for persist_s, else None."""
        err = self._departure(t_s, q_wxyz, self.lag_s)
        if err is None:
            return None
        self.worst_rad = max(self.worst_rad, err)
        if err <= self.tol_rad:
            self._since = None
            return None
        if self._since is None:
            self._since = t_s
        return err if t_s - self._since >= self.persist_s else None
