"""model.modes: PX4's custom_mode packing and the one mode table both sides read."""
from __future__ import annotations

import pytest

from agents.personality import ARDUPILOT, PX4
from model.modes import ARDUPILOT_COPTER_MODES, PX4_MODES, px4_custom_mode, px4_mode_parts

pytestmark = pytest.mark.timeout(10)


def test_px4_custom_mode_packing():
    # PX4's px4_custom_mode.h: OFFBOARD is main 6; AUTO.LAND is main 4, sub 6
    assert px4_custom_mode(6) == 6 << 16 == 393216
    assert px4_custom_mode(4, 6) == (4 << 16) | (6 << 24) == 100925440
    for main in range(256):
        for sub in (0, 1, 6, 255):
            assert px4_mode_parts(px4_custom_mode(main, sub)) == (main, sub)


def test_the_sitl_personalities_use_the_same_numbers():
    for name, number in ARDUPILOT.modes.items():
        assert ARDUPILOT_COPTER_MODES[name] == number, name
    for name, custom in PX4.modes.items():
        assert px4_custom_mode(*PX4_MODES[name]) == custom, name
