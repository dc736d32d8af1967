"""Unicycle robot dynamics and the simulator node."""
