"""Plots people would rather see than numbers (PNG, no display needed: the Agg backend).

Each ``plot_*`` draws its ``*_figure`` and writes it with ``save``; the figures hold the data as
given (converted only to the units on the axes), so a test can read a figure's lines back.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from piezod.identify.modes import SweepAnalysis  # noqa: E402


def save(fig: Figure, path: str | Path) -> Path:
    """Write ``fig`` as a PNG and release it."""
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_sweep(path: str | Path, frequency_hz, magnitude_nm, analysis: SweepAnalysis, *,
               drive_amplitude_v: float, title: str) -> Path:
    """``sweep_figure`` written to ``path``."""
    return save(sweep_figure(frequency_hz, magnitude_nm, analysis, drive_amplitude_v=drive_amplitude_v, title=title),
                path)


def sweep_figure(frequency_hz, magnitude_nm, analysis: SweepAnalysis, *, drive_amplitude_v: float,
                 title: str) -> Figure:
    """Displacement magnitude [nm] against excitation frequency [kHz], shape (F,) each; the modes
    as vertical lines, the base mode (``analysis.modes[0]``) in red. Line 0: the measured magnitude."""
    frequency_hz = np.asarray(frequency_hz)
    fig, ax = plt.subplots(figsize=(9, 4.8), dpi=120)
    ax.plot(frequency_hz / 1e3, magnitude_nm, color="tab:blue", lw=1.4, label="measured magnitude")
    for i, mode in enumerate(analysis.modes):
        base = i == 0
        ax.axvline(mode.frequency_hz / 1e3, color="tab:red" if base else "0.6", lw=1.2 if base else 0.8,
                   ls="-" if base else "--")
        label = f"{'base mode ' if base else ''}{mode.frequency_hz / 1e3:.1f} kHz"
        ax.annotate(label, (mode.frequency_hz / 1e3, mode.magnitude_nm), xytext=(6, -4 if base else 4),
                    textcoords="offset points", color="tab:red" if base else "0.3",
                    fontweight="bold" if base else "normal")
    ax.set_xlabel("excitation frequency [kHz]")
    ax.set_ylabel("displacement magnitude [nm]")
    ax.set_title(f"{title} — drive amplitude {drive_amplitude_v:g} V")
    ax.grid(True, alpha=0.3)
    ax.set_xlim(frequency_hz[0] / 1e3, frequency_hz[-1] / 1e3)
    ax.set_ylim(bottom=0)
    ax.legend(loc="upper left")
    fig.tight_layout()
    return fig


def plot_tracking(path: str | Path, t_s, setpoint_nm, position_nm, error_nm, voltage_v, *, title: str,
                  subtitle: str = "") -> Path:
    """``tracking_figure`` written to ``path``."""
    return save(tracking_figure(t_s, setpoint_nm, position_nm, error_nm, voltage_v, title=title, subtitle=subtitle),
                path)


def tracking_figure(t_s, setpoint_nm, position_nm, error_nm, voltage_v, *, title: str, subtitle: str = "") -> Figure:
    """y and y_m, e and the voltage against time [ms], as the seed's Figures 10–11; arrays (N,).

    Axes 0: y_m (line 0) and y (line 1) [nm]; axes 1: e [nm] (line 0); axes 2: the voltage [V]."""
    t_ms = 1e3 * np.asarray(t_s)
    fig, ax = plt.subplots(3, 1, figsize=(9, 7.5), dpi=120, sharex=True,
                           gridspec_kw={"height_ratios": [2, 1, 1]})
    ax[0].plot(t_ms, setpoint_nm, color="0.2", lw=1.2, ls="--", label="y_m (reference)")
    ax[0].plot(t_ms, position_nm, color="tab:blue", lw=1.0, label="y (measured)")
    ax[0].set_ylabel("position [nm]")
    ax[0].legend(loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=2, frameon=False, fontsize=9)
    ax[1].plot(t_ms, error_nm, color="tab:red", lw=0.9)
    ax[1].axhline(0, color="0.5", lw=0.6)
    ax[1].set_ylabel("error e = y - y_m [nm]")
    ax[2].plot(t_ms, voltage_v, color="tab:green", lw=1.0)
    ax[2].set_ylabel("voltage [V]")
    ax[2].set_xlabel("time [ms]")
    for a in ax:
        a.grid(True, alpha=0.3)
    fig.suptitle(title + (f"\n{subtitle}" if subtitle else ""), fontsize=10)
    fig.tight_layout()
    return fig


def plot_identification(path, t_s, voltage_v, measured_nm, fitted_nm, *, title: str) -> Path:
    """``identification_figure`` written to ``path``."""
    return save(identification_figure(t_s, voltage_v, measured_nm, fitted_nm, title=title), path)


def identification_figure(t_s, voltage_v, measured_nm, fitted_nm, *, title: str) -> Figure:
    """The measured (line 0) and fitted (line 1) hysteresis loops, position [nm] against voltage
    [V], and the residual [nm] against time [s]; arrays (N,)."""
    fig, ax = plt.subplots(1, 2, figsize=(11, 4.8), dpi=120, gridspec_kw={"width_ratios": [3, 2]})
    ax[0].plot(voltage_v, measured_nm, ".", ms=1.5, color="tab:blue", alpha=0.5, label="measured")
    ax[0].plot(voltage_v, fitted_nm, "-", lw=0.8, color="tab:red", label="identified model")
    ax[0].set_xlabel("voltage [V]")
    ax[0].set_ylabel("displacement [nm]")
    ax[0].legend(loc="upper left")
    r = measured_nm - fitted_nm
    ax[1].plot(t_s, r, lw=0.5, color="0.3")
    ax[1].set_xlabel("time [s]")
    ax[1].set_ylabel(f"residual [nm] (rms {np.sqrt(np.mean(r**2)):.3g})")
    for a in ax:
        a.grid(True, alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    return fig
