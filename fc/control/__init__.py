"""The flight controller's control laws: the SLERP law, the mixer, and PX4's chain (px4/)."""
