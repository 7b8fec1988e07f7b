"""swarm-gcs: the centralized leader-follower ground station, a real MAVLink GCS (docs/gcs.md).

Layers: `link` (connections, pymavlink parsing per peer, routing, tlog), `fleet` (discovery, state, ages,
loss), `station` (the one event loop), `tasks` (per-vehicle procedures), `profiles` (ArduPilot, PX4),
`controller` (vectorised leader LQR + follower SMC), `mission` (phases), `cli`.  Never imports `agents`.
"""
