"""The mission's events, typed: what happened (`EventKind`), when (mission time), to which vehicle, and the one
line a user reads.  The CLI, the console and the web view choose by kind, never by the text; metrics.json keeps
the lines (`"<t> <text>"`)."""
from __future__ import annotations

import dataclasses
import enum


class EventKind(enum.Enum):
    PHASE = "phase"
    """The phase machine entered a phase (text "phase <name>")."""
    VEHICLES = "vehicles"
    """The vehicles chosen to fly, with their profiles."""
    FAILSAFE = "failsafe"
    """The GCS-loss failsafe was set on the vehicles (shown even by a quiet CLI: a vehicle's setting changed)."""
    OFF_PADS = "off-pads"
    """The followers do not stand on the scenario's pads: the spread starts from where they stand."""
    TAKEOFF = "takeoff"
    FORMATION = "formation"
    """The followers move to new slots (a shape or spacing change, a re-forming after a promotion)."""
    LOST = "lost"
    DROPPED = "dropped"
    """A follower left the formation (lost or taken out); the others keep their slots."""
    PROMOTED = "promoted"
    """The leader was lost or taken out and a follower leads now."""
    NO_LEADER = "no-leader"
    """The formation has no vehicle left to lead it."""
    INTERFERENCE = "interference"
    """A vehicle no longer flies what the GCS commands: taken out of the formation."""
    BACK = "back"
    """A vehicle lost earlier is heard again, out of the formation: it is landed."""
    REJOIN = "rejoin"
    """A vehicle lost earlier is heard again on the ground, disarmed (restarted): set up to rejoin, rejoined."""
    LAND_MODE = "land-mode"
    """A vehicle is sent to its own LAND mode."""
    LANDING = "landing"
    """Landing requested (Ctrl-C, the console's `land`)."""
    HANDED_OVER = "handed-over"
    """The operator gave the vehicles to a firmware mode: the GCS stops commanding."""
    WARNING = "warning"
    FAILED = "failed"
    """The mission cannot go on (its error); the vehicles land."""


NOTABLE = frozenset({EventKind.FAILSAFE, EventKind.OFF_PADS, EventKind.LOST, EventKind.DROPPED, EventKind.PROMOTED,
                     EventKind.NO_LEADER, EventKind.INTERFERENCE, EventKind.REJOIN, EventKind.WARNING, EventKind.FAILED})
"""The kinds a CLI shows as they happen (the others are in the status line, metrics.json and the web view)."""


@dataclasses.dataclass(frozen=True)
class MissionEvent:
    """What happened (`kind`), at `t_s` (mission time; fleet time before take-off), the line a person reads
    (`text`), and the vehicle it is about (`sysid`, None for the whole mission)."""

    kind: EventKind
    t_s: float
    text: str
    sysid: int | None = None

    def line(self) -> str:
        """As metrics.json keeps it."""
        return f"{self.t_s:.2f} {self.text}"
