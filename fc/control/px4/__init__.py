"""PX4 v1.16.1's multicopter chain, as PX4 splits it."""
