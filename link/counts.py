"""Counts by reason: one small type for every "how many, and why" counter of the links.

`Counts(reasons)` holds one count per reason of a fixed, declared set (in that order): `add(reason, n=1)`
counts, `c[reason]` reads, `total` sums them all and `sum(reasons)` some, `as_dict()` gives every reason and
`nonzero()` the counted ones.  A reason outside the set is a programming error (`KeyError`), never a new key:
a misspelt reason must not count silently where nobody looks.

The vehicle's hostile-input faults, the ground station's datagram faults and refusals, the signing verdicts
and an impaired path's losses are each one `Counts`.
"""
from __future__ import annotations

from collections.abc import Iterable, Iterator


class Counts:
    """One count per reason, over a fixed, declared set of reasons (see the module docstring)."""

    __slots__ = ("_n",)

    def __init__(self, reasons: Iterable[str]) -> None:
        self._n: dict[str, int] = dict.fromkeys(reasons, 0)
        if not self._n:
            raise ValueError("Counts needs at least one reason")

    @property
    def reasons(self) -> tuple[str, ...]:
        return tuple(self._n)

    def add(self, reason: str, n: int = 1) -> None:
        if reason not in self._n:
            raise KeyError(f"{reason!r} is not one of the declared reasons {tuple(self._n)}")
        self._n[reason] += n

    def merge(self, other: Counts) -> None:
        """Add `other`'s counts to these (its reasons must be declared here too)."""
        for reason, n in other._n.items():
            self.add(reason, n)

    def __getitem__(self, reason: str) -> int:
        return self._n[reason]

    def __iter__(self) -> Iterator[str]:
        return iter(self._n)

    @property
    def total(self) -> int:
        return sum(self._n.values())

    def sum(self, reasons: Iterable[str]) -> int:
        """The sum of the counts of `reasons` (each one declared)."""
        n = self._n
        return sum(n[r] for r in reasons)

    def as_dict(self) -> dict[str, int]:
        """Every reason, in declared order, with its count (zeros included)."""
        return dict(self._n)

    def nonzero(self) -> dict[str, int]:
        """The reasons counted at least once, in declared order."""
        return {r: n for r, n in self._n.items() if n}

    def summary(self) -> str:
        """'crc 3, truncated 2' (the reasons counted, in declared order), or 'none'."""
        return ", ".join(f"{r} {n}" for r, n in self._n.items() if n) or "none"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Counts) and self._n == other._n

    __hash__ = None  # mutable

    def __repr__(self) -> str:
        return f"Counts({self._n!r})"
