"""A SITL process whose vehicle 1 is on Zenoh (its session listens) and whose others are on UDP: one world and
one clock for the mixed test (tests/test_zenoh_e2e.py).  swarm-sitl puts a whole process on one transport;
this builds the same `SwarmSitl` with one transport per vehicle and runs swarm-sitl's pacing loop.

    python -m tests.zenoh_mixed_sitl LISTEN_ENDPOINT GROUP GCS_UDP_PORT PADS_JSON SPEEDUP
"""
from __future__ import annotations

import json
import signal
import sys

import numpy as np

from agents import personality as P
from agents.cli import run
from agents.swarm import SwarmConfig, SwarmSitl, VehicleSpec
from link.transport import UdpTransport
from link.zenoh_transport import ZenohOptions, ZenohVehicleLink


def main(argv: list[str]) -> int:
    listen, group, gcs_port, pads, speedup = argv
    stop = {"flag": False}
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.update(flag=True))
    pos0 = np.asarray(json.loads(open(pads).read()), dtype=float)
    zlink = ZenohVehicleLink(ZenohOptions(listen=(listen,), lease_s=1.0), group)
    swarm = None
    try:
        pers = [P.PERSONALITIES[n] for n in ("ardupilot", "px4", "ardupilot")][:len(pos0)]
        specs = [VehicleSpec(1, pers[0], zlink.transport(1), gcs_address=zlink.gcs_address)]
        specs += [VehicleSpec(i + 1, pers[i], UdpTransport(("127.0.0.1", 0))) for i in range(1, len(pos0))]
        swarm = SwarmSitl(specs, config=SwarmConfig(gcs_address=("127.0.0.1", int(gcs_port))), pos0_ned_m=pos0)
        run(swarm, speedup=float(speedup), duration_s=400.0, should_stop=lambda: stop["flag"])
    finally:
        if swarm is not None:
            swarm.close()
        zlink.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
