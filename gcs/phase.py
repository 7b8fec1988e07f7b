"""The phases of a mission (gcs/mission.py's phase machine)."""
from __future__ import annotations

import enum


class Phase(str, enum.Enum):
    WAIT = "wait"
    SETUP = "setup"
    ENGAGE = "arm"
    FLY = "fly"
    DISARM = "disarm"
    LAND = "land"
    """After a failure: every armed vehicle lands by its own LAND mode; the mission ends (FAILED) when each is
    disarmed or lost."""
    DONE = "done"
    FAILED = "failed"
