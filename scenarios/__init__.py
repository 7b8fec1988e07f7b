"""Scenarios: what to fly (specs by built-in name or TOML), the mission plan shared by the offline runner and
the ground station, the offline runner itself (swarm-sim), metrics and paper-style plots."""
