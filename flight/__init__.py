"""Pure flight code shared by the vehicles' firmware (agents) and the ground station (gcs): control laws,
allocation, formation shapes and trajectory planning.  No I/O, no clocks, no pymavlink: state and setpoint
in, command out, vectorised over vehicles (arrays of shape (N, ...))."""
