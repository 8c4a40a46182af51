"""Plots people would rather see than numbers (PNG, no display needed: the Agg backend)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from piezod.identify.modes import SweepAnalysis  # noqa: E402


def plot_sweep(path: str | Path, frequency_hz, magnitude_nm, analysis: SweepAnalysis, *,
               drive_amplitude_v: float, title: str) -> Path:
    """Displacement magnitude [nm] against excitation frequency [kHz], base mode marked."""
    path = Path(path)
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
    fig.savefig(path)
    plt.close(fig)
    return path
