"""piezod_sim: the simulated rig (driver ``sim``) — a 215 kHz-excited piezo plate and an MSN-400
vibrometer emulator. Imports only piezod.driver, piezod.errors and piezod.model."""

from piezod_sim.config import FaultConfig, ModeConfig, SensorConfig, SimConfig
from piezod_sim.driver import SimDriver, read_state

__all__ = ["FaultConfig", "ModeConfig", "SensorConfig", "SimConfig", "SimDriver", "read_state"]
