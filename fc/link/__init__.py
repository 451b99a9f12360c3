"""The flight controller's side of each wire: ground stations, link delay, CAN output."""
