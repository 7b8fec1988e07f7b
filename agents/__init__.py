"""The SITL firmware: every simulated quadrotor is a MAVLink system on UDP (``swarm-sitl``).

`agents.swarm.SwarmSitl` owns the fleet (one vectorised physics + attitude-loop step for all vehicles), the
per-vehicle firmware (`agents.vehicle.Vehicle` and its rooms: parameters, modes and arming, setpoints, land
detector, failsafes, sticks, RTL, mission flight, commands), the per-vehicle MAVLink endpoints
(`agents.mavlink_endpoint`, with the MAVLink edge `agents.decode` / `agents.encode`) and the telemetry scheduler
(`agents.streams`), all in simulated time.  `agents.personality` holds what differs between ArduPilot and PX4.  See docs/agents.md.
"""
