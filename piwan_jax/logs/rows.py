"""Users' own flight logs: a CSV of logged flight turned into a training dataset, and the
rows-to-dataset step every reader shares (``from_rows``: the plug-in point for a new format).

The CSV has one row per logged sample and a header naming its columns (any order; extra
columns are ignored):

==================  ========  ===========================================================
column              unit      meaning
==================  ========  ===========================================================
``t``               s         time stamp, strictly increasing within an episode
``px, py, pz``      m         position, world frame (z up)
``qw, qx, qy, qz``  -         attitude quaternion, body to world (normalised on import)
``vx, vy, vz``      m/s       velocity, world frame
``thrust``          m/s^2     commanded mass-normalised collective thrust
``wx, wy, wz``      rad/s     commanded body rates
``ax, ay, az``      m/s^2     optional: measured linear acceleration ``v'`` (gravity in)
``wind_x, ...``     m/s       optional: wind velocity (kept for evaluation only)
``px_d, py_d, pz_d``  m       optional: the logged controller's position set-point (empty or
                              ``nan`` where it had none); ``piwan evaluate --flight`` scores it
``episode``         -         optional: integer flight id (default: one flight)
==================  ========  ===========================================================

``read_csv`` resamples every flight to the control period (linear interpolation;
quaternions re-normalised after interpolation) and cuts it into segments of equal length,
since a dataset holds episodes of one length. Without measured acceleration the label is
the smoothed derivative of velocity: a Savitzky-Golay fit (local quadratic over
``smooth_window`` samples) of the velocity, then its change over each step, which is the
mean acceleration over the step, the same label ``collect`` records.

``write_csv`` writes the same columns from arrays (e.g. a plant run), so a round trip
``write_csv`` -> ``read_csv`` is a test of the importer and an example of the format.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from piwan_jax.base import defaults
from piwan_jax.base import io as io_lib
from piwan_jax.learn import dataset as dataset_lib
from piwan_jax.model import nominal

POSITION = ("px", "py", "pz")
QUATERNION = ("qw", "qx", "qy", "qz")
VELOCITY = ("vx", "vy", "vz")
INPUT = ("thrust", "wx", "wy", "wz")
REQUIRED = ("t", *POSITION, *QUATERNION, *VELOCITY, *INPUT)
ACCEL = ("ax", "ay", "az")
WIND = ("wind_x", "wind_y", "wind_z")
SETPOINT = ("px_d", "py_d", "pz_d")
EPISODE = "episode"
GAP_S = 0.5  # s between two rows of a log (ULog, bag) that splits a flight
# A logged quaternion whose norm is this far from 1 is a units or column-order mistake, not
# rounding: refuse it rather than silently normalising.
QUAT_TOLERANCE = 0.05


def write_csv(
    path, times, states, inputs, *, accel=None, wind=None, episode=None, setpoint=None
) -> Path:
    """Write a log with the documented columns atomically: ``times (M,)`` s, ``states (M, 10)``,
    ``inputs (M, 4)``, optional ``accel (M, 3)``, ``wind (M, 3)``, ``setpoint (M, 3)`` and
    ``episode (M,)``."""
    times = np.asarray(times, dtype=float)
    m = times.shape[0]
    header = ["t", *POSITION, *QUATERNION, *VELOCITY, *INPUT]
    blocks = [times.reshape(m, 1)]
    named = [("states", states, 10), ("inputs", inputs, 4), ("accel", accel, 3),
             ("wind", wind, 3), ("setpoint", setpoint, 3)]  # fmt: skip
    for label, values, width in named:
        if values is None:
            continue
        values = np.asarray(values, dtype=float)
        if values.shape != (m, width):
            raise ValueError(
                f"{label} must have shape ({m}, {width}) to match times, got {values.shape}"
            )
        blocks.append(values)
        header += {"accel": list(ACCEL), "wind": list(WIND), "setpoint": list(SETPOINT)}.get(
            label, []
        )
    if episode is not None:
        header.append(EPISODE)
        blocks.append(np.asarray(episode, dtype=float).reshape(m, 1))
    table = np.concatenate(blocks, axis=1)
    with io_lib.atomic_path(path) as tmp, open(tmp, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(header)
        # time stamps in full (an epoch time needs 16 digits for microseconds); the rest
        # at 9 significant digits, more than float32 holds
        formats = {"t": "{:.17g}", EPISODE: "{:.0f}"}
        for row in table:
            writer.writerow(
                [formats.get(h, "{:.9g}").format(v) for h, v in zip(header, row, strict=True)]
            )
    return Path(path)


def _read_table(path: Path) -> tuple[list[str], np.ndarray]:
    if not path.is_file():
        raise ValueError(f"no flight log at {path}: give the path of a CSV file")
    with open(path, newline="") as fh:
        reader = csv.reader(fh)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise ValueError(
                f"{path} is empty: a header row naming the columns is needed"
            ) from None
        missing = [c for c in REQUIRED if c not in header]
        if missing:
            raise ValueError(
                f"{path} lacks the columns {', '.join(missing)}; the log needs "
                f"{', '.join(REQUIRED)} (see `piwan import-csv --help`)"
            )
        wanted = [h for h in header if h in (*REQUIRED, *ACCEL, *WIND, *SETPOINT, EPISODE)]
        index = [header.index(h) for h in wanted]
        # a set-point may be missing where the logged controller had none (not position mode)
        blank_ok = [h in SETPOINT for h in wanted]
        rows = []
        for line, row in enumerate(reader, start=2):
            if not row or all(not c.strip() for c in row):
                continue
            try:
                rows.append([
                    float("nan") if ok and not row[i].strip() else float(row[i])
                    for i, ok in zip(index, blank_ok, strict=True)
                ])  # fmt: skip
            except (ValueError, IndexError):
                raise ValueError(
                    f"{path}, line {line}: every value of {', '.join(wanted)} must be a number"
                ) from None
    if not rows:
        raise ValueError(f"{path} has a header but no data rows")
    table = np.asarray(rows, dtype=float)
    checked = table[:, [not ok for ok in blank_ok]]
    if not np.all(np.isfinite(checked)):
        bad = int(np.argwhere(~np.isfinite(checked))[0, 0]) + 2
        raise ValueError(f"{path}, line {bad}: NaN or infinite value; drop or fill that sample")
    return wanted, table


def _savgol_smooth(values: np.ndarray, window: int) -> np.ndarray:
    """Local quadratic least-squares fit at every sample (Savitzky-Golay, order 2): one fixed
    kernel inside, windows shrunk to the data at the ends so no sample is invented."""
    half = window // 2
    n = values.shape[0]
    if half == 0 or n < 3:
        return values

    def fit_weights(offsets: np.ndarray) -> np.ndarray:
        order = min(2, len(offsets) - 1)
        return np.linalg.pinv(np.vander(offsets, order + 1, increasing=True))[0]

    out = np.empty_like(values)
    kernel = fit_weights(np.arange(-half, half + 1))
    for j in range(values.shape[1]):
        # np.convolve flips its kernel; the fit's weights are symmetric, so it is the fit.
        out[half : n - half, j] = np.convolve(values[:, j], kernel, mode="valid")
    for i in (*range(min(half, n)), *range(max(half, n - half), n)):
        lo, hi = max(0, i - half), min(n, i + half + 1)
        out[i] = fit_weights(np.arange(lo, hi) - i) @ values[lo:hi]
    return out


def resample(times: np.ndarray, values: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """``values (M, C)`` at ``times (M,)`` linearly interpolated to ``grid (K,)``."""
    return np.stack([np.interp(grid, times, values[:, j]) for j in range(values.shape[1])], 1)


def _check_flight(path, eid, t, q) -> None:
    if np.any(np.diff(t) <= 0):
        raise ValueError(
            f"{path}: time stamps of episode {int(eid)} are not strictly increasing; "
            "sort the log by t and remove duplicate samples"
        )
    norm = np.linalg.norm(q, axis=1)
    if np.any(np.abs(norm - 1.0) > QUAT_TOLERANCE):
        worst = float(norm[np.argmax(np.abs(norm - 1.0))])
        raise ValueError(
            f"{path}: a quaternion of episode {int(eid)} has norm {worst:.3f}; columns "
            "qw, qx, qy, qz must hold a unit quaternion (w first, body to world)"
        )


def resample_flight(rows: np.ndarray, col: dict, dt: float, smooth_window: int):
    """One flight's rows on the control grid of period ``dt``: states ``(K, 10)``, inputs
    ``(K, 4)``, labels ``(K - 1, 3)`` (the mean acceleration of each step: the logged one
    averaged over the step, else the Savitzky-Golay derivative of velocity), wind
    ``(K, 3)`` (zeros when not logged) and the position set-point ``(K, 3)`` (NaN where the
    log has none)."""
    t = rows[:, col["t"]]
    q = rows[:, [col[c] for c in QUATERNION]]
    q = continuous_signs(q)
    grid = t[0] + dt * np.arange(int(np.floor((t[-1] - t[0]) / dt + 1e-9)) + 1)
    p = resample(t, rows[:, [col[c] for c in POSITION]], grid)
    q = resample(t, q, grid)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    v = resample(t, rows[:, [col[c] for c in VELOCITY]], grid)
    u = resample(t, rows[:, [col[c] for c in INPUT]], grid)
    if all(c in col for c in ACCEL):
        a = resample(t, rows[:, [col[c] for c in ACCEL]], grid)
        # Mean over each step of the logged acceleration (trapezoid): the collect label.
        a = 0.5 * (a[:-1] + a[1:])
    else:
        a = np.diff(_savgol_smooth(v, int(smooth_window)), axis=0) / dt
    has_wind = all(c in col for c in WIND)
    w = resample(t, rows[:, [col[c] for c in WIND]], grid) if has_wind else np.zeros_like(p)
    if all(c in col for c in SETPOINT):
        sp = resample(t, rows[:, [col[c] for c in SETPOINT]], grid)
    else:
        sp = np.full_like(p, np.nan)
    return np.concatenate([p, q, v], axis=1), u, a, w, sp


def segments(arrays, length: int):
    """Cut one resampled flight's ``arrays`` (e.g. states, inputs, labels, wind) into whole
    episodes of ``length`` steps, as many as the shortest array holds (the remainder is
    dropped): a list of tuples of ``(length, ...)`` arrays."""
    n = min(len(a) for a in arrays)
    return [tuple(a[s : s + length] for a in arrays) for s in range(0, n - length + 1, length)]


def check_settings(dt, segment_seconds, smooth_window) -> None:
    """``ValueError`` unless the import settings make sense (every log reader's boundary)."""
    if not (np.isfinite(dt) and 0 < dt <= 1.0):
        raise ValueError(f"dt must be a control period in (0, 1] s, got {dt}")
    if not (np.isfinite(segment_seconds) and segment_seconds >= 2 * dt):
        raise ValueError(
            f"segment_seconds must be at least two control periods, got {segment_seconds}"
        )
    if int(smooth_window) != smooth_window or smooth_window < 1:
        raise ValueError(f"smooth_window must be a positive integer, got {smooth_window}")


def continuous_signs(q: np.ndarray) -> np.ndarray:
    """``(M, 4)`` quaternions with consecutive signs made consistent: interpolating between
    ``q`` and ``-q`` (the same attitude) would pass through zero."""
    flips = np.sign(np.sum(q[1:] * q[:-1], axis=1))
    return q * np.concatenate([[1.0], np.cumprod(np.where(flips == 0, 1.0, flips))])[:, None]


def read_csv(
    path,
    *,
    dt: float = defaults.CONTROL_DT,
    segment_seconds: float = 5.0,
    smooth_window: int = 9,
    name: str | None = None,
):
    """Read a flight log (see the module docstring) into a ``dataset.Dataset``.

    ``dt``: the control period to resample to (the models' step, recorded as the dataset's
    ``control_dt``); ``segment_seconds``: the length of the equal episodes the flights are
    cut into (the remainder of a flight is dropped); ``smooth_window``: samples of the
    Savitzky-Golay fit used when the log has no measured acceleration (odd, >= 3; 1 turns
    smoothing off).
    """
    path = Path(path)
    check_settings(dt, segment_seconds, smooth_window)  # before the file is read
    header, table = _read_table(path)
    return from_table(
        path, header, table, dt=dt, segment_seconds=segment_seconds,
        smooth_window=smooth_window, name=name, kind="import-csv",
    )  # fmt: skip


def from_table(
    path, header, table, *, dt, segment_seconds, smooth_window, name=None, kind="import-csv",
    extra: dict | None = None, digest: str | None = None,
):  # fmt: skip
    """The dataset of a log already read into ``table (M, C)`` with the CSV's column names
    ``header`` (what ``read_csv`` and the ULog reader share): flights by the ``episode``
    column, resampled, cut into equal segments; ``extra`` is added to the metadata;
    ``digest`` is the file's ``base.io.digest`` when the caller has it already."""
    path = Path(path)
    check_settings(dt, segment_seconds, smooth_window)
    col = {h: i for i, h in enumerate(header)}
    has_accel = all(c in col for c in ACCEL)
    episode_ids = table[:, col[EPISODE]] if EPISODE in col else np.zeros(len(table))
    length = int(round(segment_seconds / dt))
    pieces, names = [], []
    stem = name or path.stem
    for eid in np.unique(episode_ids):
        rows = table[episode_ids == eid]
        _check_flight(path, eid, rows[:, col["t"]], rows[:, [col[c] for c in QUATERNION]])
        cut = segments(resample_flight(rows, col, dt, smooth_window), length)
        pieces += cut
        names += [f"{stem}:{int(eid)}"] * len(cut)
    if not pieces:
        raise ValueError(
            f"{path}: no flight is longer than segment_seconds={segment_seconds} s; "
            "lower --segment-seconds"
        )
    states, inputs, accels, winds, setpoints = (
        np.stack(part).astype(np.float32) for part in zip(*pieces, strict=True)
    )
    has_setpoint = bool(np.isfinite(setpoints).any())
    nom = jax.jit(jax.vmap(jax.vmap(nominal.accel)))(jnp.asarray(states), jnp.asarray(inputs))
    meta = {
        "format": dataset_lib.FORMAT,
        "kind": kind,
        "source": str(path),
        "source_sha256": io_lib.digest(path) if digest is None else digest,
        "config": {
            "dt": dt,
            "segment_seconds": segment_seconds,
            "smooth_window": int(smooth_window),
            "labels": "measured" if has_accel else "savitzky-golay",
        },
        "flights": int(len(np.unique(episode_ids))),
        "setpoint": has_setpoint,
        "version": dataset_lib.version(),
        **(extra or {}),
    }
    return dataset_lib.Dataset(
        states=jnp.asarray(states),
        inputs=jnp.asarray(inputs),
        accel=jnp.asarray(accels),
        nominal=nom,
        wind=jnp.asarray(winds),
        episode_wind=jnp.asarray(winds.mean(axis=1)),
        names=tuple(names),
        meta=json.dumps(meta, sort_keys=True),
        control_dt=float(dt),
        setpoint=jnp.asarray(setpoints) if has_setpoint else None,
    )


def logged_tracking(data) -> dict:
    """The logged controller's tracking error of a dataset with a position set-point
    (``Dataset.setpoint``): per segment and overall, the RMSE and the largest error of the
    position against the set-point, in m, over the steps that had one."""
    if data.setpoint is None:
        source = json.loads(data.meta or "{}").get("source", "this dataset")
        raise ValueError(
            f"{source} has no position set-point to score the logged controller against: "
            "import a log that has one (PX4 trajectory_setpoint, a ROS bag with --topic "
            "reference=TOPIC, or a CSV with px_d, py_d, pz_d columns)"
        )
    err = np.linalg.norm(np.asarray(data.states)[..., :3] - np.asarray(data.setpoint), axis=-1)
    scored = np.isfinite(err)  # (E, N)
    rows, seen = [], {}
    for i, name in enumerate(data.names or [f"episode:{i}" for i in range(len(err))]):
        seen[name] = seen.get(name, -1) + 1
        e = err[i][scored[i]]
        rows.append({
            "segment": f"{name}#{seen[name]}",
            "steps": int(scored[i].sum()),
            "rmse": float(np.sqrt(np.mean(e**2))) if len(e) else None,
            "max": float(e.max()) if len(e) else None,
        })  # fmt: skip
    every = err[scored]
    return {
        "metric": "position error |p - p_setpoint| [m] of the logged controller, per step "
        "with a set-point",
        "source": json.loads(data.meta or "{}").get("source"),
        "segments": rows,
        "overall": {
            "steps": int(scored.sum()),
            "rmse": float(np.sqrt(np.mean(every**2))) if len(every) else None,
            "max": float(every.max()) if len(every) else None,
        },
    }


def tracking_markdown(table: dict) -> str:
    """``logged_tracking``'s table: a row per segment and the overall row."""

    def cell(v):
        return "-" if v is None else f"{v:.3f}"

    lines = ["| segment | steps scored | RMSE [m] | max [m] |", "| --- | --- | --- | --- |"]
    for r in [*table["segments"], {"segment": "overall", **table["overall"]}]:
        lines.append(f"| {r['segment']} | {r['steps']} | {cell(r['rmse'])} | {cell(r['max'])} |")
    return "\n".join(lines)


def held(t_from: np.ndarray, values: np.ndarray, t_to: np.ndarray) -> np.ndarray:
    """The last of ``values`` at or before each of ``t_to`` (zero-order hold; the first
    value before ``t_from[0]``)."""
    idx = np.clip(np.searchsorted(t_from, t_to, side="right") - 1, 0, len(t_from) - 1)
    return np.asarray(values)[idx]


def from_rows(
    path, t, p, q, v, u, airborne, *, accel=None, setpoint=None, dt, segment_seconds,
    smooth_window, name=None, kind, extra=None, digest=None,
):  # fmt: skip
    """The dataset of a log's rows already in this package's frames (what the ULog and bag
    readers share): time stamps ``t (M,)`` s, position ``p``, attitude ``q``, velocity
    ``v``, input ``u (M, 4)``, ``airborne (M,)`` bool, optional ``accel (M, 3)`` (the
    label) and ``setpoint (M, 3)``. A flight is a run of airborne rows with no gap over
    ``GAP_S``; only airborne rows are kept."""
    new = np.concatenate([[True], (np.diff(t) > GAP_S) | (airborne[1:] & ~airborne[:-1])])
    episode = np.cumsum(new) - 1
    columns = [*POSITION, *QUATERNION, *VELOCITY, *INPUT]
    blocks = [t[:, None], p, q, v, u]
    if accel is not None:
        columns += list(ACCEL)
        blocks.append(accel)
    checked = np.concatenate(blocks, axis=1)[airborne]
    if not len(checked):
        raise ValueError(f"{path}: the vehicle is never armed and airborne in this log")
    if not np.all(np.isfinite(checked)):
        raise ValueError(f"{path}: NaN or infinite values in the airborne rows")
    if setpoint is not None:  # NaN allowed: where the logged controller had none
        columns += list(SETPOINT)
        blocks.append(setpoint)
    table = np.concatenate([*blocks, episode[:, None].astype(float)], axis=1)[airborne]
    return from_table(
        path, ["t", *columns, EPISODE], table, dt=dt, segment_seconds=segment_seconds,
        smooth_window=smooth_window, name=name, kind=kind, extra=extra, digest=digest,
    )  # fmt: skip
