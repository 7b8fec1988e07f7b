"""Link quality from MAVLink sequence numbers, and what the ground station does with it; pure (no I/O, no clocks).

Every MAVLink component numbers its frames 0..255 in turn, so the gaps in a vehicle's accepted sequence
numbers are the frames the uplink lost.  `SeqLoss` keeps an exponentially forgetting count of frames
received and missed (a memory of about `memory` frames: 256, a few seconds of telemetry); a frame that
arrives late (behind the latest, a reordering link) was counted missed and is taken back.  Duplicates never
reach it (the link drops them first).

The downlink's loss cannot be seen from the ground (a vehicle acknowledges commands, but not every setpoint),
so the station takes it to be the uplink's (radios are close to symmetric) and scales what depends on it:

* `heartbeat_period_s`: the GCS HEARTBEAT often enough that the vehicles' GCS-loss failsafe (ArduPilot's
  FS_GCS_TIMEOUT, 5 s by default) misses every one of them in a window with probability at most `miss`
  (1e-6): at 20 % loss every 0.5 s, at 40 % every 0.29 s, at no loss once a second (the perfect link's
  traffic unchanged);
* `patience`: a factor on the time a procedure resends a command or request before it gives up, so that an
  exchange (request and answer, each lost with the loss rate) fails in a whole wait with probability at most
  `miss`: 1 at no loss, 2.3 at 20 %, 5.2 at 40 % for the 3 s / 0.5 s command waits.  A wait for a state shown
  by a periodic message (the mode in the 1 Hz HEARTBEAT: 4 s) is stretched alike: unstretched, 40 % loss
  missed 4 HEARTBEATs in a row 2.6 % of the time, and failed the setup of one flight in 8 (seeds 0-3, two
  impaired targets).

`RoundTrip` measures a vehicle's round trip from the procedures' own exchanges (a command and its
COMMAND_ACK, a parameter request and its PARAM_VALUE), as TCP does (Jacobson and Karels' smoothed mean and
deviation; Karn's rule: only an exchange answered before it was sent again is a sample, since neither answer
says which request it answers).  A request is resent no sooner than the round trip could bring its answer
(`interval_s`: the smoothed mean plus four deviations, never under the procedure's own 0.5 s); until the first
sample, on a clean link, it backs off (each resend doubles the interval, up to twice: round trips to 1 s), so
that a round trip longer than 0.5 s is measured at all.  The waits that resend are stretched by the same factor (as many attempts
as at 0.5 s).  On a perfect link every answer comes within a few ticks and nothing changes.
"""
from __future__ import annotations

import math


class SeqLoss:
    """One stream's loss rate from its sequence numbers (module docstring)."""

    def __init__(self, memory: int = 256) -> None:
        self._keep = 1.0 - 1.0 / memory
        self._last: int | None = None
        self.received = 0.0
        self.missed = 0.0

    def observe(self, seq: int) -> None:
        if self._last is None:
            self._last = seq
            self.received = 1.0
            return
        d = (seq - self._last) % 256
        if d == 0:
            return  # the same number again with other content (a restarted counter): no information
        if d < 128:
            k = self._keep ** d
            self.received = self.received * k + 1.0
            self.missed = self.missed * k + (d - 1) * k ** 0.5  # the gap's frames, aged to its middle
            self._last = seq
        else:  # late: it was counted missed when a later frame came
            self.received += 1.0
            self.missed = max(0.0, self.missed - 1.0)

    @property
    def loss(self) -> float:
        n = self.received + self.missed
        return self.missed / n if n > 0 else 0.0


def heartbeat_period_s(base_s: float, loss: float, window_s: float = 5.0, miss: float = 1e-6,
                       min_s: float = 0.1) -> float:
    """The HEARTBEAT period for a link losing `loss` of its frames (module docstring)."""
    if loss <= 0.0:
        return base_s
    n = math.log(miss) / math.log(min(loss, 0.99))
    return max(min_s, min(base_s, window_s / math.ceil(n + 1.0)))


def patience(loss: float, timeout_s: float = 3.0, every_s: float = 0.5, miss: float = 1e-6) -> float:
    """How many times longer to keep resending an exchange that fails with 1 - (1 - loss)^2 per attempt."""
    if loss <= 0.0:
        return 1.0
    fail = 1.0 - (1.0 - min(loss, 0.9)) ** 2
    attempts = math.log(miss) / math.log(fail)
    return max(1.0, attempts * every_s / timeout_s)


class RoundTrip:
    """One vehicle's request -> answer round trip, in fleet time (module docstring)."""

    def __init__(self, max_backoff: float = 2.0, clean_loss: float = 0.05) -> None:
        self.srtt_s: float | None = None
        self.rttvar_s = 0.0
        self.samples = 0
        self.backoff = 1.0
        self.max_backoff = max_backoff
        self.clean_loss = clean_loss

    def sample(self, rtt_s: float) -> None:
        """An exchange answered `rtt_s` after its only request (RFC 6298's gains 1/8 and 1/4)."""
        r = max(0.0, float(rtt_s))
        if self.srtt_s is None:
            self.srtt_s, self.rttvar_s = r, r / 2.0
        else:
            self.rttvar_s = 0.75 * self.rttvar_s + 0.25 * abs(self.srtt_s - r)
            self.srtt_s = 0.875 * self.srtt_s + 0.125 * r
        self.samples += 1
        self.backoff = 1.0

    def resent(self, loss: float = 0.0) -> None:
        """A request went again before its answer came.  With no sample yet, on a link that loses less than
        `clean_loss` (where a loss does not explain it: a round trip longer than the interval does), wait twice as
        long next time.  On a lossy link the exchanges that lost nothing are samples soon enough, and a backoff
        would only cut the attempts that the loss needs (40 % loss: setups past their 30 s)."""
        if self.srtt_s is None and loss < self.clean_loss:
            self.backoff = min(self.max_backoff, 2.0 * self.backoff)

    def interval_s(self, base_s: float) -> float:
        """How long to wait for an answer before resending (at least `base_s`)."""
        if self.srtt_s is None:
            return base_s * self.backoff
        return max(base_s, self.srtt_s + 4.0 * self.rttvar_s)
