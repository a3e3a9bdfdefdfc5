"""Figures. Matplotlib is imported inside each function (no import-time side effects) and
only its object-oriented API is used, so no GUI backend is ever touched."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from piwan_jax.io import atomic_path


def _save(fig, path, dpi: int) -> Path:
    """Write ``fig`` atomically, in the format its suffix names (PNG by default)."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format=Path(path).suffix.lstrip(".") or "png")
    return Path(path)


def flight_figure(path: str | os.PathLike, reference, runs: dict, title: str, caption: str) -> Path:
    """Top view and position error over time of several runs against one reference.

    ``reference (N, 3)``; ``runs`` maps a label to ``(positions (N, 3), times (N,))``;
    ``caption`` states how the figure was produced and is printed under it.
    """
    from matplotlib.figure import Figure

    reference = np.asarray(reference)
    fig = Figure(figsize=(10, 4.4), layout="constrained")
    top, err = fig.subplots(1, 2)
    top.plot(reference[:, 0], reference[:, 1], "k--", lw=1.2, label="reference")
    for label, (pos, times) in runs.items():
        pos = np.asarray(pos)
        top.plot(pos[:, 0], pos[:, 1], lw=1.0, label=label)
        err.plot(np.asarray(times), np.linalg.norm(pos - reference, axis=-1), lw=1.0, label=label)
    top.set(xlabel="x [m]", ylabel="y [m]", title="top view", aspect="equal")
    err.set(xlabel="t [s]", ylabel="position error [m]", title="tracking error")
    top.legend(fontsize=8)
    err.legend(fontsize=8)
    fig.suptitle(title)
    fig.supxlabel(caption, fontsize=7, color="0.3")
    return _save(fig, path, dpi=120)


def heatmap_figure(
    path: str | os.PathLike, rmse, controllers, trajectories, wind_x, wind_y, caption: str
) -> Path:
    """Tracking RMSE over the wind grid: a row per trajectory, a column per controller.

    ``rmse (C, R, len(wind_y), len(wind_x))`` in m; one colour scale per row, so controllers
    compare at a glance on each trajectory.
    """
    from matplotlib.figure import Figure

    rmse = np.asarray(rmse)
    n_c, n_r = len(controllers), len(trajectories)
    fig = Figure(figsize=(2.3 * n_c + 1.0, 2.2 * n_r + 0.6), layout="constrained")
    axes = np.atleast_2d(fig.subplots(n_r, n_c, squeeze=False))
    extent = (wind_x[0], wind_x[-1], wind_y[0], wind_y[-1])
    for r, name in enumerate(trajectories):
        vmax = float(rmse[:, r].max())
        for c, controller in enumerate(controllers):
            ax = axes[r, c]
            im = ax.imshow(
                rmse[c, r],
                origin="lower",
                extent=extent,
                aspect="auto",
                vmin=0.0,
                vmax=vmax,
                cmap="viridis",
            )
            ax.set_title(f"{controller}: {rmse[c, r].mean():.3f} m", fontsize=8)
            if c == 0:
                ax.set_ylabel(f"{name}\nwind y [m/s]", fontsize=8)
            if r == n_r - 1:
                ax.set_xlabel("wind x [m/s]", fontsize=8)
            ax.tick_params(labelsize=7)
        fig.colorbar(im, ax=axes[r, :].tolist(), shrink=0.9, label="RMSE [m]")
    fig.supxlabel(caption, fontsize=7, color="0.3")
    return _save(fig, path, dpi=110)
