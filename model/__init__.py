"""The vehicle model shared by the world (sim), the flight code (flight) and both ends of the wire.

Conventions, everywhere in QuadSwarm: NED world frame, FRD body frame, SI units, quaternions scalar-first
(w, x, y, z) rotating body vectors into the world frame. See docs/model.md.
"""
