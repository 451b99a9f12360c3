"""The flight controller's estimation: gyro filters (PX4 mathlib), attitude estimation."""
