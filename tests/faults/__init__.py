"""Fault injection against real piezod processes: real signals, real Zenoh on loopback."""
