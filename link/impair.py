"""A seeded link-impairment wrapper around any `link.transport.DatagramTransport`: a bad radio in user space.

`ImpairedTransport(inner, send=Impairment, receive=Impairment, clock=..., seed=...)` impairs each direction
on its own: what the wrapper sends goes through `send`'s impairment before the inner transport sends it, and
what the inner transport receives goes through `receive`'s before the caller sees it.  Per direction and
per datagram, in this order:

* burst loss (Gilbert-Elliott, `burst=P:R`): a two-state chain stepped once per datagram, good -> bad with
  probability P and bad -> good with R; every datagram is lost in the bad state (Gilbert's model; mean loss
  P / (P + R), mean burst length 1 / R datagrams);
* independent loss (`loss=`): each datagram that survived the burst state is lost with this probability;
* a bandwidth cap (`rate=`): datagrams are serialised one after another at that bit rate (their own bytes,
  no header overhead), behind a queue of at most `limit` datagrams (netem's default 1000; beyond it dropped
  and counted, as a real radio's buffer overflows);
* delay (`delay=`) and jitter (`jitter=`): each datagram leaves after delay + u, u uniform in
  [-jitter, +jitter] (never before it was sent), drawn independently, so a jitter larger than the spacing
  of datagrams reorders them, as netem's does;
* reordering (`reorder=`): a datagram skips the delay and jitter and leaves at once (netem's `reorder`: it
  overtakes those queued before it; with no delay it has nothing to overtake);
* duplication (`dup=`): a second copy, with its own jitter draw, follows the original.

Time is the injected `clock` (seconds: the harness's simulated clock, the SITL's simulated time, the ground
station's vehicle time, `RateClock`); nothing here reads a clock of its own, so with a simulated clock and a seed a run is the
same bit for bit.  Held datagrams are released when the wrapper is next called (`send` or `receive`) at or
after their time: in a stepped loop, a delay is rounded up to the caller's step.  The random draws come from
one numpy generator per direction (seeded from `seed`, the direction and `stream`), a fixed number per
datagram, so the impairment of one direction does not depend on the traffic of the other.

Specs (`parse_spec`): comma-separated `key=value`, e.g. `loss=0.2,delay=50ms,jitter=10ms,dup=0.01,
reorder=0.05,burst=0.1:0.5,rate=250kbit,seed=7`; probabilities as fractions (0.2) or percentages (20%),
times in s, ms or us (a bare number is seconds), rates in bit, kbit, mbit (per second) or B, kB (bytes per
second).  A bad spec raises `ImpairError` with one line.  `none` (or an empty spec) is a perfect link.
"""
from __future__ import annotations

import dataclasses
import heapq
import math
import re
from collections.abc import Callable

import numpy as np

from link.counts import Counts
from link.transport import Address, CountedTransport, DatagramTransport


TIME_EPS_S = 1e-9
"""Release times within this of the clock count as come (a stepped clock's k * dt against t + delay)."""


class ImpairError(ValueError):
    """A link-impairment spec that cannot be used; one line for users."""


@dataclasses.dataclass(frozen=True)
class Impairment:
    """One direction's impairment (the module docstring gives the semantics; times in seconds)."""

    loss: float = 0.0
    burst_p: float = 0.0
    """Gilbert-Elliott: good -> bad per datagram (0: no burst loss)."""
    burst_r: float = 1.0
    """Gilbert-Elliott: bad -> good per datagram."""
    delay_s: float = 0.0
    jitter_s: float = 0.0
    dup: float = 0.0
    reorder: float = 0.0
    rate_bit_s: float | None = None
    limit: int = 1000
    """Datagrams waiting for the bandwidth cap at most (beyond: dropped, counted as lost by `overflow`)."""
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("loss", "burst_p", "dup", "reorder"):
            v = getattr(self, name)
            if not (0.0 <= v <= 1.0):
                raise ImpairError(f"{name} must be a probability in 0..1, got {v:g}")
        if not 0.0 < self.burst_r <= 1.0:
            raise ImpairError(f"burst's bad -> good probability must be in (0, 1], got {self.burst_r:g}")
        for name in ("delay_s", "jitter_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 60.0):
                raise ImpairError(f"{name[:-2]} must be within 0..60 s, got {v:g} s")
        if self.rate_bit_s is not None and not (math.isfinite(self.rate_bit_s) and self.rate_bit_s >= 8.0):
            raise ImpairError(f"rate must be at least 8 bit/s, got {self.rate_bit_s:g}")
        if self.limit < 1:
            raise ImpairError(f"limit must be at least 1 datagram, got {self.limit}")

    @property
    def perfect(self) -> bool:
        return (self.loss == 0.0 and self.burst_p == 0.0 and self.delay_s == 0.0 and self.jitter_s == 0.0
                and self.dup == 0.0 and self.reorder == 0.0 and self.rate_bit_s is None)

    @property
    def mean_loss(self) -> float:
        """The long-run fraction of datagrams lost (burst state and independent loss together)."""
        bad = self.burst_p / (self.burst_p + self.burst_r) if self.burst_p > 0 else 0.0
        return bad + (1.0 - bad) * self.loss

    def describe(self) -> str:
        """The spec back, canonical (`parse_spec(x.describe()) == x`): each key of `SPEC_KEYS` that is set."""
        shown = ((self.loss, lambda: f"{self.loss:g}"),
                 (self.burst_p, lambda: f"{self.burst_p:g}:{self.burst_r:g}"),
                 (self.delay_s, lambda: f"{self.delay_s * 1e3:g}ms"),
                 (self.jitter_s, lambda: f"{self.jitter_s * 1e3:g}ms"),
                 (self.dup, lambda: f"{self.dup:g}"),
                 (self.reorder, lambda: f"{self.reorder:g}"),
                 (self.rate_bit_s is not None, lambda: f"{self.rate_bit_s:g}bit"),
                 (self.limit != 1000, lambda: f"{self.limit}"),
                 (self.seed, lambda: f"{self.seed}"))
        return ",".join(f"{key}={text()}" for key, (on, text) in zip(SPEC_KEYS, shown) if on) or "none"


SPEC_KEYS = ("loss", "burst", "delay", "jitter", "dup", "reorder", "rate", "limit", "seed")
"""The keys of a `--link-impair` spec, in `describe`'s canonical order."""


_TIME_UNITS = {"": 1.0, "s": 1.0, "ms": 1e-3, "us": 1e-6}
_RATE_UNITS = {"bit": 1.0, "kbit": 1e3, "mbit": 1e6, "b": 8.0, "kb": 8e3, "mb": 8e6}
_NUMBER = r"([0-9]*\.?[0-9]+(?:e[-+]?[0-9]+)?)"


def _probability(key: str, text: str) -> float:
    m = re.fullmatch(_NUMBER + r"(%?)", text.strip(), re.IGNORECASE)
    if m is None:
        raise ImpairError(f"{key}: expected a probability like 0.2 or 20%, got {text!r}")
    v = float(m.group(1)) / (100.0 if m.group(2) else 1.0)
    if v > 1.0:
        raise ImpairError(f"{key}: a probability must be at most 1 (100%), got {text!r}")
    return v


def _duration(key: str, text: str) -> float:
    m = re.fullmatch(_NUMBER + r"([a-z]*)", text.strip(), re.IGNORECASE)
    if m is None or m.group(2).lower() not in _TIME_UNITS:
        raise ImpairError(f"{key}: expected a time like 50ms, 0.05s or 200us, got {text!r}")
    return float(m.group(1)) * _TIME_UNITS[m.group(2).lower()]


def _rate(text: str) -> float:
    m = re.fullmatch(_NUMBER + r"([a-z]+)", text.strip(), re.IGNORECASE)
    if m is None or m.group(2).lower() not in _RATE_UNITS:
        raise ImpairError(f"rate: expected a rate like 250kbit, 1mbit or 5760B (bytes/s), got {text!r}")
    unit = m.group(2)
    factor = _RATE_UNITS[unit.lower()]
    if unit.lower() in ("b", "kb", "mb") and unit[-1] == "b":  # lower-case b: bits, as netem's kbit
        raise ImpairError(f"rate: write bits as bit/kbit/mbit and bytes as B/kB/MB, got {text!r}")
    return float(m.group(1)) * factor


def parse_spec(text: str) -> Impairment:
    """`loss=0.2,delay=50ms,...` -> Impairment (module docstring); ImpairError with one line when bad."""
    text = text.strip()
    if text.lower() in ("", "none"):
        return Impairment()
    kw: dict = {}
    for item in text.split(","):
        key, sep, value = item.partition("=")
        key = key.strip().lower()
        if not sep or not value.strip():
            raise ImpairError(f"expected key=value in {item.strip()!r} (keys: {', '.join(SPEC_KEYS)})")
        if key in kw or (key == "burst" and "burst_p" in kw):
            raise ImpairError(f"{key} given twice")
        if key in ("loss", "dup", "reorder"):
            kw[key] = _probability(key, value)
        elif key == "burst":
            p, sep2, r = value.partition(":")
            if not sep2:
                raise ImpairError(f"burst: expected P:R (good->bad and bad->good probabilities), got {value!r}")
            kw["burst_p"], kw["burst_r"] = _probability("burst", p), _probability("burst", r)
            if kw["burst_r"] == 0.0:
                raise ImpairError("burst: R (bad -> good) must be above 0, or the link never comes back")
        elif key in ("delay", "jitter"):
            kw[key + "_s"] = _duration(key, value)
        elif key == "rate":
            kw["rate_bit_s"] = _rate(value)
        elif key in ("limit", "seed"):
            try:
                kw[key] = int(value)
            except ValueError:
                raise ImpairError(f"{key}: expected an integer, got {value!r}") from None
        else:
            raise ImpairError(f"unknown key {key!r} (keys: {', '.join(SPEC_KEYS)})")
    return Impairment(**kw)


LOSSES = ("burst", "random", "overflow")
"""Why a datagram was lost (`ImpairCounters.lost`): in the Gilbert-Elliott chain's bad state or an outage,
by the independent loss draw, at a full queue behind the bandwidth cap."""


@dataclasses.dataclass
class ImpairCounters:
    """One direction's datagrams: offered, delivered, and why the others were not (`lost`, by `LOSSES`)."""

    offered: int = 0
    """datagrams handed to this direction"""
    delivered: int = 0
    """datagrams (copies included) released to the far side"""
    duplicated: int = 0
    """second copies made"""
    reordered: int = 0
    """datagrams that skipped the delay (overtaking those queued before them)"""
    delayed: int = 0
    """datagrams (copies included) held to a later time than they were offered at (delay, jitter, the cap)"""
    lost: Counts = dataclasses.field(default_factory=lambda: Counts(LOSSES))

    def line(self) -> str:
        """'offered 100 delivered 80 delayed 80 lost 20 (random 20)': for a command line's summary."""
        lost = ", ".join(f"{k} {n}" for k, n in self.lost.nonzero().items())
        return (f"offered {self.offered} delivered {self.delivered} delayed {self.delayed} lost {self.lost.total}"
                + (f" ({lost})" if lost else "") + (f" duplicated {self.duplicated}" if self.duplicated else "")
                + (f" reordered {self.reordered}" if self.reordered else ""))


class ImpairedPath:
    """One direction: datagrams offered at a time, released at theirs (pure: time is passed in)."""

    DIRECTIONS = {"send": 1, "receive": 2}

    def __init__(self, imp: Impairment, *, seed: int = 0, direction: int = 0, stream: int = 0) -> None:
        self.imp = imp
        self._rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([imp.seed, seed, direction,
                                                                              stream])))
        self._bad = False
        self._heap: list[tuple[float, int, bytes, object]] = []
        self._n = 0  # tie-break: equal release times leave in offer order
        self._link_free_s = -math.inf  # when the bandwidth cap's serialiser is free again
        self._serialising: list[float] = []  # end times of datagrams in the serialiser's queue (a heap)
        self.counters = ImpairCounters()
        self.outage_until_s = -math.inf
        """Until this time every datagram is lost (a total outage; counted as burst loss)."""

    def offer(self, data: bytes, meta: object, now_s: float) -> None:
        imp, c, rng = self.imp, self.counters, self._rng
        c.offered += 1
        if imp.perfect and now_s >= self.outage_until_s:
            self._push(now_s, data, meta)
            return
        # a fixed number of draws per datagram: [burst step, loss, dup, reorder, jitter, jitter of the copy]
        u = rng.random(6)
        if imp.burst_p > 0.0:
            self._bad = (u[0] >= imp.burst_r) if self._bad else (u[0] < imp.burst_p)
        if now_s < self.outage_until_s or self._bad:
            c.lost.add("burst")
            return
        if u[1] < imp.loss:
            c.lost.add("random")
            return
        t = now_s
        if imp.rate_bit_s is not None:
            while self._serialising and self._serialising[0] <= now_s + TIME_EPS_S:
                heapq.heappop(self._serialising)
            if len(self._serialising) >= imp.limit:
                c.lost.add("overflow")
                return
            t = max(now_s, self._link_free_s) + 8.0 * len(data) / imp.rate_bit_s
            self._link_free_s = t
            heapq.heappush(self._serialising, t)
        copies = 2 if u[2] < imp.dup else 1
        c.duplicated += copies - 1
        if u[3] < imp.reorder:
            c.reordered += 1
            self._push(t, data, meta, now_s)
            if copies == 2:
                self._push(t + self._delay(u[5]), data, meta, now_s)
            return
        self._push(t + self._delay(u[4]), data, meta, now_s)
        if copies == 2:
            self._push(t + self._delay(u[5]), data, meta, now_s)

    def _delay(self, u: float) -> float:
        imp = self.imp
        return max(0.0, imp.delay_s + (2.0 * u - 1.0) * imp.jitter_s)

    def _push(self, t_s: float, data: bytes, meta: object, now_s: float | None = None) -> None:
        if now_s is not None and t_s > now_s + TIME_EPS_S:
            self.counters.delayed += 1
        heapq.heappush(self._heap, (t_s, self._n, data, meta))
        self._n += 1

    def due(self, now_s: float) -> list[tuple[bytes, object]]:
        """Every held datagram whose time has come, in order of their times."""
        out = []
        heap = self._heap
        now_s += TIME_EPS_S
        while heap and heap[0][0] <= now_s:
            _, _, data, meta = heapq.heappop(heap)
            out.append((data, meta))
        self.counters.delivered += len(out)
        return out

    @property
    def held(self) -> int:
        return len(self._heap)


class ImpairedTransport(CountedTransport):
    """A DatagramTransport whose two directions pass an `ImpairedPath` each (module docstring).

    `fileno()` is None (a datagram held here wakes no selector): callers poll, at most `poll_interval_s`
    apart (the ground station's `Station.wait` honours it; swarm-sitl reads every vehicle each tick).  A send
    returns True once the datagram is accepted by the impairment (a lost datagram is the radio's business,
    counted in `counters`), and the inner transport's errors are counted in `send_errors` when it is
    released."""

    poll_interval_s = 0.001

    def __init__(self, inner: DatagramTransport, *, send: Impairment | None = None,
                 receive: Impairment | None = None, clock: Callable[[], float], seed: int = 0,
                 stream: int = 0) -> None:
        self.inner = inner
        self.local_address = inner.local_address
        self.clock = clock
        """The time the delays are counted in (replaceable before traffic flows: the ground station's vehicle
        time, `RateClock`)."""
        d = ImpairedPath.DIRECTIONS
        self.tx = ImpairedPath(send or Impairment(), seed=seed, direction=d["send"], stream=stream)
        self.rx = ImpairedPath(receive or Impairment(), seed=seed, direction=d["receive"], stream=stream)
        super().__init__()

    def __getattr__(self, name: str):  # the inner transport's other attributes (counters, peers, rx_bytes...)
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)

    def _flush(self, now_s: float) -> None:
        for data, addr in self.tx.due(now_s):
            if self.inner.send(data, addr):
                self.sent += 1
            else:
                self.send_errors += 1

    def send(self, data: bytes, addr: Address) -> bool:
        now = self.clock()
        self.tx.offer(bytes(data), addr, now)
        self._flush(now)
        return True

    def receive(self, max_datagrams: int = 1024) -> list[tuple[bytes, Address]]:
        now = self.clock()
        self._flush(now)
        for data, addr in self.inner.receive(max_datagrams):
            self.rx.offer(data, addr, now)
        out = self.rx.due(now)
        self.received += len(out)
        return out  # type: ignore[return-value]

    def outage(self, until_s: float) -> None:
        """Lose everything both ways until `until_s` (the clock's time): a total outage, as a radio shadowed."""
        self.tx.outage_until_s = self.rx.outage_until_s = until_s

    def fileno(self) -> int | None:
        return None

    def close(self) -> None:
        self.inner.close()


class RateClock:
    """Seconds of another clock, counted on the wall: each reading advances by the wall time elapsed since the
    last times `rate()` (read then).  The ground station's vehicle time: `rate` is the vehicles' speedup that
    gcs.fleet measures against the wall (1 until it is measured), so its delays are the vehicles' seconds at any
    speedup; continuous and never decreasing (no jump when the vehicles' own clock is first heard)."""

    def __init__(self, wall: Callable[[], float], rate: Callable[[], float]) -> None:
        self._wall = wall
        self._rate = rate
        self._last_wall_s: float | None = None
        self.t_s = 0.0

    def __call__(self) -> float:
        w = self._wall()
        if self._last_wall_s is not None and w > self._last_wall_s:
            self.t_s += (w - self._last_wall_s) * max(0.0, float(self._rate()))
        if self._last_wall_s is None or w > self._last_wall_s:
            self._last_wall_s = w
        return self.t_s


def impaired(inner: DatagramTransport, up: Impairment | None, down: Impairment | None, *, vehicle_side: bool,
             clock: Callable[[], float], seed: int = 0, stream: int = 0) -> DatagramTransport:
    """`inner` wrapped for a link whose uplink (vehicle -> ground station) is `up` and downlink `down`: on a
    vehicle's side up is what it sends, on the ground station's what it receives.  A perfect link both ways
    (or None) returns `inner` itself: the wrapper is never in the way of a perfect link."""
    up, down = up or Impairment(), down or Impairment()
    if up.perfect and down.perfect:
        return inner
    send, receive = (up, down) if vehicle_side else (down, up)
    return ImpairedTransport(inner, send=send, receive=receive, clock=clock, seed=seed, stream=stream)


def summary(transports, *, vehicle_side: bool) -> str | None:
    """One line of what the impairment did on the impaired ones of `transports`, both directions summed (None
    when none is impaired): the proof a command line's --link-impair reached its links, whatever the transport."""
    imp = [t for t in transports if isinstance(t, ImpairedTransport)]
    if not imp:
        return None
    total = {"up": ImpairCounters(), "down": ImpairCounters()}
    for t in imp:
        for name, path in (("up", t.tx if vehicle_side else t.rx), ("down", t.rx if vehicle_side else t.tx)):
            c, s = total[name], path.counters
            for f in ("offered", "delivered", "duplicated", "reordered", "delayed"):
                setattr(c, f, getattr(c, f) + getattr(s, f))
            for k, n in s.lost.nonzero().items():
                c.lost.add(k, n)
    kind = type(imp[0].inner).__name__
    return (f"link impairment ({len(imp)} {kind} link{'s' if len(imp) > 1 else ''}): up {total['up'].line()}; "
            f"down {total['down'].line()}")


# ---- the command lines' options (swarm-sitl and swarm-gcs share them) ----------------------------------------
def add_arguments(parser) -> None:
    """--link-impair SPEC (both ways), --link-impair-up / --link-impair-down SPEC (one way, over it)."""
    import argparse

    def spec(text: str) -> Impairment:
        try:
            return parse_spec(text)
        except ImpairError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    g = parser.add_argument_group("link impairment (a bad radio in user space; docs/links.md)")
    g.add_argument("--link-impair", type=spec, default=None, metavar="SPEC",
                   help="impair every link both ways, e.g. loss=0.2,delay=50ms,jitter=10ms,dup=0.01,reorder=0.05,"
                        "burst=0.1:0.5,rate=250kbit,seed=7")
    g.add_argument("--link-impair-up", type=spec, default=None, metavar="SPEC",
                   help="vehicle -> ground station only (over --link-impair)")
    g.add_argument("--link-impair-down", type=spec, default=None, metavar="SPEC",
                   help="ground station -> vehicle only (over --link-impair)")


def from_args(args) -> tuple[Impairment | None, Impairment | None]:
    """(up, down) from the options of `add_arguments`."""
    both = args.link_impair
    return (args.link_impair_up or both, args.link_impair_down or both)
