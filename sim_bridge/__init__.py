"""Bundled stand-in for a PX4 flight controller: the plant (physics) and, on top, a MAVLink vehicle."""
