"""The world: the paper's Newton-quaternion quadrotors (eqs. 7-10), their ESCs and rotors, the ground and
disturbances, advanced together by one vectorised RK4 step.  Pure numerics: no I/O, no clocks."""
from sim.fleet import Fleet, FleetState

__all__ = ["Fleet", "FleetState"]
