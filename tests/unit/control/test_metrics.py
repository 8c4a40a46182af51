"""Tracking figures on synthetic runs whose answers are known by construction."""

import numpy as np
import pytest

from piezod.control.metrics import tracking_metrics
from piezod.control.record import RunRecord
from piezod.control.trajectory import Square, Staircase

DT = 1e-4


def record(traj, y, v=None):
    t = np.arange(y.size) * DT
    cols = {"t_s": t, "measured_at_s": t, "setpoint_nm": traj.position_nm(t), "position_nm": y,
            "voltage_v": np.zeros(y.size) if v is None else v}
    return RunRecord(columns=cols, dt_s=DT, trajectory=traj, controller={})


def test_a_first_order_step_response():
    # y approaches 20 nm as 20(1 − e^(−t/τ)), τ = 1 ms, then overshoots by nothing
    traj = Staircase(levels_nm=(20.0,), step_s=1.0, duration_s=0.02)
    t = np.arange(201) * DT
    y = 20 * (1 - np.exp(-t / 1e-3))
    m = tracking_metrics(record(traj, y))
    assert m["overshoot_pct"] == 0.0
    # the 1 ms trailing RMS of 20 e^(−t/τ) falls below 1 nm a little after ln(20) τ ≈ 3 ms
    assert 3e-3 < m["settling_time_s"] < 5e-3
    assert m["steady_state_error_nm"] == pytest.approx(0.0, abs=1e-3)


def test_overshoot_of_a_known_ring():
    traj = Square(low_nm=0.0, high_nm=10.0, period_s_=0.02, duration_s=0.02)
    t = np.arange(201) * DT
    y = np.where(t < 0.01, 10 + 2.0 * np.exp(-t / 10e-3) * np.sin(2 * np.pi * t / 8e-3), 0.0)
    y[0] = 0.0  # the plate is at 0 before the first step
    m = tracking_metrics(record(traj, y))
    # the first lobe: 2 e^(−0.2) = 1.64 nm over the level at t = 2 ms; the 1 ms average keeps 97 %
    assert 15.0 < m["overshoot_pct"] < 16.5


def test_peak_voltage_and_missing_readings():
    traj = Staircase(levels_nm=(0.0,), step_s=1.0, duration_s=0.01)
    y = np.zeros(101)
    y[50] = np.nan
    m = tracking_metrics(record(traj, y, v=np.linspace(-3.0, 2.0, 101)))
    assert m["peak_voltage_v"] == 3.0 and m["missing_readings"] == 1
