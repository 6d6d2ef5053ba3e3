"""The force-vs-time plot: how well the contact force followed its set-point (``sim scan``, the demo)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_force_series(t: np.ndarray, force_n: np.ndarray, setpoint_n: np.ndarray, path: Path, title: str,
                      shade: np.ndarray | None = None, shade_label: str = "sweep") -> Path:
    """PNG of measured force and set-point over time; ``setpoint_n`` NaN where the probe was off the skin,
    ``shade`` (bool per sample) marks a phase such as the sweep."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 3.6), dpi=110)
    ax.plot(t, force_n, lw=0.8, label="measured force (filtered)")
    ax.plot(t, setpoint_n, lw=1.2, ls="--", label="set-point (in contact)")
    if shade is not None and np.any(shade):
        top = max(float(np.nanmax(force_n)) if len(force_n) else 1.0, 1.0) * 1.1
        ax.fill_between(t, 0, top, where=shade, color="tab:green", alpha=0.08, label=shade_label)
    finite = [v for v in (np.nanmax(force_n) if len(force_n) else 0.0, np.nanmax(setpoint_n)
                          if np.isfinite(setpoint_n).any() else 0.0) if np.isfinite(v)]
    ax.set_ylim(min(-1.0, float(np.nanmin(force_n)) if len(force_n) else -1.0), max(finite + [1.0]) * 1.35)
    ax.set_xlabel("simulated time (s)")
    ax.set_ylabel("force along the probe axis (N)")
    ax.set_title(title)
    ax.legend(loc="upper left", fontsize=8, ncol=3)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
