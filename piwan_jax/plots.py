"""Figures. Matplotlib is imported inside each function (no import-time side effects) and
only its object-oriented API is used, so no GUI backend is ever touched."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from piwan_jax.io import atomic_path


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
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120, format=Path(path).suffix.lstrip(".") or "png")
    return Path(path)
