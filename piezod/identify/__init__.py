"""Identification from measured data: plate modes from a frequency sweep (modes.py); the PSO
identification of the Bouc–Wen profile arrives with its issue."""
