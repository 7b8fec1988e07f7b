"""Flight-mode numbers of the two autopilots we speak to, as their HEARTBEAT's custom_mode carries them.

ArduPilot copter: custom_mode is the mode number (ArduCopter's `mode.h`, `enum class Number`).  PX4: custom_mode
packs the main mode in bits 16..23 and the sub mode in bits 24..31 (`px4_custom_mode.h`); only AUTO has sub modes.
One table each, used by the ground station's profiles (gcs/profiles.py) and by the SITL's personalities.
"""
from __future__ import annotations

ARDUPILOT_COPTER_MODES = {"STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6,
                          "CIRCLE": 7, "LAND": 9, "BRAKE": 17, "GUIDED_NOGPS": 20}
"""name -> custom_mode of the ArduCopter modes we know."""

PX4_MAIN_MANUAL, PX4_MAIN_ALTCTL, PX4_MAIN_POSCTL, PX4_MAIN_AUTO = 1, 2, 3, 4
PX4_MAIN_ACRO, PX4_MAIN_OFFBOARD, PX4_MAIN_STABILIZED = 5, 6, 7
PX4_SUB_AUTO_READY, PX4_SUB_AUTO_TAKEOFF, PX4_SUB_AUTO_LOITER, PX4_SUB_AUTO_MISSION = 1, 2, 3, 4
PX4_SUB_AUTO_RTL, PX4_SUB_AUTO_LAND = 5, 6

PX4_MODES = {  # name -> (main, sub); LOITER is QGroundControl's name for HOLD (the first name is the one reported)
    "MANUAL": (PX4_MAIN_MANUAL, 0), "ALTCTL": (PX4_MAIN_ALTCTL, 0), "POSCTL": (PX4_MAIN_POSCTL, 0),
    "ACRO": (PX4_MAIN_ACRO, 0), "OFFBOARD": (PX4_MAIN_OFFBOARD, 0), "STABILIZED": (PX4_MAIN_STABILIZED, 0),
    "READY": (PX4_MAIN_AUTO, PX4_SUB_AUTO_READY), "TAKEOFF": (PX4_MAIN_AUTO, PX4_SUB_AUTO_TAKEOFF),
    "HOLD": (PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER), "LOITER": (PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER),
    "MISSION": (PX4_MAIN_AUTO, PX4_SUB_AUTO_MISSION), "RTL": (PX4_MAIN_AUTO, PX4_SUB_AUTO_RTL),
    "LAND": (PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND),
}


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """PX4's HEARTBEAT custom_mode: main mode in bits 16..23, sub mode in bits 24..31."""
    return (int(main_mode) & 0xFF) << 16 | (int(sub_mode) & 0xFF) << 24


def px4_mode_parts(custom_mode: int) -> tuple[int, int]:
    """(main, sub) of a PX4 custom_mode; the inverse of `px4_custom_mode`."""
    return (int(custom_mode) >> 16) & 0xFF, (int(custom_mode) >> 24) & 0xFF
