"""Bounded per-source tables: state kept for each sender (address, stream, sysid) that a flood of senders
cannot grow without bound.

`BoundedTable` is a dict with a size limit: inserting a new key into a full table evicts the least recently
used entry (`get` and `touch` refresh a key) and counts it in `evicted`.  Anyone can send from any number of
UDP source addresses, so every table keyed by something a frame says or where it came from is one of these
(gcs.link's parsers, peers and sequence windows, gcs.fleet's per-vehicle tables, agents' peers).
"""
from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Iterator
from typing import Generic, TypeVar

K = TypeVar("K")
V = TypeVar("V")


class BoundedTable(Generic[K, V]):
    """At most `limit` entries, least recently used evicted first (counted in `evicted`).  `protect(key)` ->
    True keeps a key from eviction while another one can go (a bound vehicle's address, say)."""

    __slots__ = ("limit", "evicted", "_d", "_protect")

    def __init__(self, limit: int, protect: Callable[[K], bool] | None = None) -> None:
        if limit < 1:
            raise ValueError(f"a bounded table needs a limit >= 1, got {limit}")
        self.limit = limit
        self.evicted = 0
        self._d: OrderedDict[K, V] = OrderedDict()
        self._protect = protect

    def __len__(self) -> int:
        return len(self._d)

    def __contains__(self, key: object) -> bool:
        return key in self._d

    def __iter__(self) -> Iterator[K]:
        return iter(self._d)

    def items(self):
        return self._d.items()

    def values(self):
        return self._d.values()

    def get(self, key: K, default: V | None = None) -> V | None:
        """The value (refreshed as most recently used), or `default`."""
        d = self._d
        v = d.get(key, default)
        if key in d:
            d.move_to_end(key)
        return v

    def touch(self, key: K) -> None:
        if key in self._d:
            self._d.move_to_end(key)

    def __getitem__(self, key: K) -> V:
        v = self._d[key]
        self._d.move_to_end(key)
        return v

    def __setitem__(self, key: K, value: V) -> None:
        d = self._d
        if key in d:
            d[key] = value
            d.move_to_end(key)
            return
        if len(d) >= self.limit:
            self._evict_one()
        d[key] = value

    def pop(self, key: K, default: V | None = None) -> V | None:
        return self._d.pop(key, default)

    def __delitem__(self, key: K) -> None:
        del self._d[key]

    def _evict_one(self) -> None:
        d = self._d
        victim = next(iter(d))
        if self._protect is not None and self._protect(victim):
            victim = next((k for k in d if not self._protect(k)), victim)
        del d[victim]
        self.evicted += 1
