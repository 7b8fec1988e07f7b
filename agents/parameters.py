"""The parameters room of the firmware: the vehicle's parameter table (specs, order, values).

`ParameterTable` owns the values; the firmware reads them (``params["WPNAV_SPEED"]``) and changes them only
through `set` (a PARAM_SET: checked against the spec, then applied by the firmware, rolled back when it refuses)
or `store` (the firmware's own bookkeeping, e.g. REQUEST_DATA_STREAM's SR0_* rates).  PARAM_VALUE messages are
built by `agents.encode`.
"""
from __future__ import annotations

from typing import Callable, Iterable

from agents.personality import ParamSpec, Personality


class ParameterTable:
    """One vehicle's parameters, in the order PARAM_REQUEST_LIST sends them."""

    def __init__(self, personality: Personality, sysid: int, overrides: dict[str, float] | None = None) -> None:
        self.specs: dict[str, ParamSpec] = dict(personality.param_specs())
        self.names: list[str] = []
        self._values: dict[str, float] = {}
        for spec in personality.params:
            self._add(spec)
        for name, value in (overrides or {}).items():
            if name in self.specs:
                self._values[name] = float(value)
        self._values[personality.sysid_param] = float(sysid)

    def _add(self, spec: ParamSpec) -> None:
        self.specs[spec.name] = spec
        if spec.name not in self._values:
            self.names.append(spec.name)
        self._values[spec.name] = spec.default

    def add(self, specs: Iterable[ParamSpec], values: dict[str, float]) -> None:
        """More parameters (the swarm's attitude LQR weights), with initial values where `values` has them."""
        for s in specs:
            self._add(s)
            if s.name in values:
                self._values[s.name] = float(values[s.name])

    def __getitem__(self, name: str) -> float:
        return self._values[name]

    def __contains__(self, name: str) -> bool:
        return name in self._values

    def get(self, name: str, default=None):
        return self._values.get(name, default)

    def index(self, name: str) -> int:
        return self.names.index(name)

    def store(self, name: str, value: float) -> None:
        self._values[name] = float(value)

    def set(self, name: str, value: float, apply: Callable[[str, float], bool]) -> bool:
        """A PARAM_SET: False (value unchanged) when the spec or `apply(name, old)` refuses it."""
        spec = self.specs.get(name)
        if spec is None or not spec.accepts(value):
            return False
        old = self._values[name]
        self._values[name] = float(value)
        if not apply(name, old):
            self._values[name] = old
            return False
        return True
