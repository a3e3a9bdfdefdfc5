"""Evaluation in closed loop: the paper's Table II (tracking RMSE), the wind-sweep heat
maps, the stress sweep and the disturbance matrix, as JSON-ready objects and markdown
(Table I, the prediction RMSE, is ``evaluation.prediction``; its test data is flown by
``learn.collect.collect_test``).

The three closed-loop sweeps are one helper, ``fly_cells``: a list of controllers, each
flying a list of cells (trajectory, wind, mass and drag scale) in one batched episode.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from piwan_jax.base import defaults
from piwan_jax.base import io as io_lib
from piwan_jax.control import controllers, registry
from piwan_jax.evaluation.prediction import (
    trajectory_split,
)
from piwan_jax.loop import scenarios as scenarios_lib
from piwan_jax.model import trajectories

PAPER_WIND = defaults.PAPER_WIND
TEST_WINDS = defaults.TEST_WINDS
HEATMAP_TRAJECTORIES = defaults.HEATMAP_TRAJECTORIES
HEATMAP_WIND_X = defaults.HEATMAP_WIND_X
HEATMAP_WIND_Y = defaults.HEATMAP_WIND_Y


# --- the closed-loop sweeps -------------------------------------------------------------------


def fly_cells(
    controller_names,
    cells,
    *,
    settings=None,
    all_seeds: bool = True,
    desc: str = "track",
    **flight,
) -> dict:
    """Fly every controller on every cell.

    Args:
      controller_names: names of ``defaults.CONTROLLERS`` or model directories.
      cells: a list of ``(trajectory, wind, mass_scale, drag_scale)`` (``wind`` a ``Wind``
        or ``(vx, vy[, vz])``).
      settings: a ``closed_loop.FlightSettings`` (plant, seconds, models, progress,
        reference, sensing, sensing seeds), or its fields as keywords (``flight``).
      all_seeds: a learned controller flies once per training seed, else with seed 0.
      desc: the progress bar's label.

    Returns:
      ``{controller: {"rmse", "max_error", "finite", "fallbacks", "spec"}}``, each but the
      ``spec`` (the controller as resolved, ``controllers.ControllerSpec``) an array
      ``(model seeds x sensing seeds, cells)``; all cells of a controller and model seed
      are one batched episode (every cell once per sensing seed).
    """
    from piwan_jax.loop import closed_loop

    settings = flight_settings(settings, **flight)
    plant, profile = settings.on_plant(), settings.profile
    for name in controller_names:
        registry.check(name)
    sensing_seeds = settings.sensing_seeds
    scenarios = [
        scenarios_lib.scenario(t, w, mass_scale=m, drag_scale=d, seed=seed)
        for seed in sensing_seeds
        for t, w, m, d in cells
    ]
    n_cells, n_sense = len(cells), len(sensing_seeds)
    out = {}
    bar = io_lib.progress_bar(len(controller_names), desc, settings.progress, unit="controller")
    for name in controller_names:
        # once, for every seed; per profile where a model was trained on its data
        spec = controllers.resolve(name, plant, settings=settings)
        seeds = spec.seeds if all_seeds else 1
        rows = {"rmse": [], "max_error": [], "finite": [], "fallbacks": []}
        for s in range(seeds):
            ctrl = controllers.build(spec, plant, seed=s)
            result = closed_loop.run(
                plant, ctrl, scenarios, seconds=settings.seconds, sensing=profile
            )
            finite = np.all(np.isfinite(np.asarray(result.states)), axis=(1, 2))
            per = {
                "rmse": np.asarray(result.rmse),
                "max_error": np.asarray(result.max_error),
                "finite": finite,
                "fallbacks": np.asarray(result.fallbacks),
            }
            for key, value in per.items():  # (sensing seeds, cells), one row per seed
                rows[key].extend(value.reshape(n_sense, n_cells))
        out[name] = {k: np.stack(v) for k, v in rows.items()}
        out[name]["spec"] = spec
        bar.update(1)
    bar.close()
    return out


def spec_records(flown: dict) -> dict:
    """``{controller: spec.record()}`` of a ``fly_cells`` result: what each one read."""
    return {name: res["spec"].record() for name, res in flown.items()}


def actuator_record(settings, flown: dict) -> bool | dict:
    """The ``actuator_model`` of a sweep's JSON: the flag, or under ``"best"`` what each
    controller of a ``fly_cells`` result flew (its spec's)."""
    if settings.actuator_model != "best":
        return settings.actuator_model == "on"
    return {name: res["spec"].actuator_model for name, res in flown.items()}


def sensing_record(sensing, sensing_seeds, plant=None) -> dict:
    """The ``sensing`` object of a JSON output: every parameter, the rounding, the seeds."""
    from piwan_jax.sim import plant as plant_lib
    from piwan_jax.sim import sensing as sensing_lib

    params = (plant or plant_lib.make("jax")).params
    out = sensing_lib.describe(sensing_lib.resolve(sensing), params.physics_dt, params.control_dt)
    out["seeds"] = [int(s) for s in sensing_seeds]
    return out


def _record(settings) -> dict:
    """``sensing_record`` of a ``closed_loop.FlightSettings``."""
    return sensing_record(settings.sensing, settings.sensing_seeds, settings.plant)


def flight_settings(settings=None, **flight):
    """How a sweep's episodes fly: ``settings`` (a ``closed_loop.FlightSettings``) or its
    fields as keywords: ``plant`` (MJX by default), ``seconds`` (each trajectory's duration by
    default), ``models_dir`` (where named variants load from), ``progress``, ``reference``
    (``"aware"`` or ``"paper"``), ``actuator_model`` (every MPC predicts through the
    actuators), ``sensing`` (a profile) and ``sensing_seeds`` (``sensing_seed=s``: the one
    seed ``s``). Every sweep here takes them the same way; any other keyword is refused."""
    from piwan_jax.loop import closed_loop

    if "sensing_seed" in flight:
        flight["sensing_seeds"] = (flight.pop("sensing_seed"),)
    if "sensing_seeds" in flight:
        flight["sensing_seeds"] = tuple(flight["sensing_seeds"])
    known = [f.name for f in dataclasses.fields(closed_loop.FlightSettings)]
    unknown = sorted(set(flight) - set(known))
    if unknown:
        raise ValueError(
            f"unknown flight settings {', '.join(unknown)}: give fields of "
            f"closed_loop.FlightSettings ({', '.join(known)}) or sensing_seed"
        )
    return closed_loop.FlightSettings.merge(settings, **flight)


def tracking_table(
    controller_names=defaults.CONTROLLERS,
    *,
    wind=PAPER_WIND,
    settings=None,
    **flight,
) -> dict:
    """Table II: tracking RMSE in m of each controller on all seven trajectories in ``wind``
    ``(vx, vy)`` m/s; mean and std over the training seeds of learned controllers (each
    seed's model flies) and over ``sensing_seeds``; ``change_vs_nom`` is the relative change
    of the mean against Nom-MPC, in percent.

    Args:
      controller_names: the rows (names of ``defaults.CONTROLLERS`` or model directories).
      wind: ``(vx, vy)`` m/s.
      settings, flight: how the episodes fly, a ``closed_loop.FlightSettings`` or its
        fields as keywords (see ``flight_settings``). Every cell flies once per sensing seed.
    """
    settings = flight_settings(settings, **flight)
    names = trajectories.names()
    vx, vy = float(wind[0]), float(wind[1])
    cells = [(n, (vx, vy), 1.0, 1.0) for n in names]
    flown = fly_cells(controller_names, cells, settings=settings)
    rows = {}
    for name, res in flown.items():
        per_seed = res["rmse"]  # (S, 7)
        rows[name] = {
            n: {"mean": float(per_seed[:, i].mean()), "std": float(per_seed[:, i].std())}
            for i, n in enumerate(names)
        }
    change = {}
    if "nom" in rows:
        for name, row in rows.items():
            change[name] = {
                n: 100.0 * (row[n]["mean"] - rows["nom"][n]["mean"]) / rows["nom"][n]["mean"]
                for n in trajectories.UNSEEN
            }
    return {
        "table": "tracking_rmse",
        "unit": "m",
        "reference": settings.reference,
        "actuator_model": actuator_record(settings, flown),
        "weights": settings.weights,
        "sensing": _record(settings),
        "wind": [vx, vy, 0.0],
        "seeds": max(res["rmse"].shape[0] for res in flown.values()),
        "rows": rows,
        "change_vs_nom_percent": change,
        "split": trajectory_split(),
        "spec": spec_records(flown),
    }


def wind_sweep(
    controller_names=defaults.CONTROLLERS,
    *,
    trajectory_names=HEATMAP_TRAJECTORIES,
    wind_x=HEATMAP_WIND_X,
    wind_y=HEATMAP_WIND_Y,
    settings=None,
    **flight,
) -> dict:
    """Tracking RMSE over a wind grid for each controller (seed 0 of learned ones) over
    trajectories x winds.

    Args:
      controller_names: names of ``defaults.CONTROLLERS`` or model directories.
      trajectory_names: the trajectories flown.
      wind_x, wind_y: the grid's constant winds, m/s.
      settings, flight: how the episodes fly, a ``closed_loop.FlightSettings`` or its
        fields as keywords (see ``flight_settings``). The first sensing seed flies.

    Returns:
      A JSON-ready object with ``rmse[controller]`` of shape
      ``(trajectories, len(wind_y), len(wind_x))``.
    """
    settings = flight_settings(settings, **flight)
    cells = [(n, (vx, vy), 1.0, 1.0) for n in trajectory_names for vy in wind_y for vx in wind_x]
    flown = fly_cells(controller_names, cells, settings=settings, all_seeds=False, desc="sweep")
    shape = (len(trajectory_names), len(wind_y), len(wind_x))
    return {
        "table": "wind_sweep_rmse",
        "unit": "m",
        "reference": settings.reference,
        "actuator_model": actuator_record(settings, flown),
        "weights": settings.weights,
        "sensing": _record(settings),
        "trajectories": list(trajectory_names),
        "wind_x": list(wind_x),
        "wind_y": list(wind_y),
        "rmse": {c: res["rmse"][0].reshape(shape).tolist() for c, res in flown.items()},
        "spec": spec_records(flown),
    }


STRESS_SPEEDS = (0.0, 4.0, 8.0, 12.0)  # m/s mean wind, heading drawn per episode
STRESS_GUST = 1.5  # m/s Dryden sigma
STRESS_SCALES = (0.7, 1.0, 1.3)  # mass and drag scales, each
DIVERGED_ERROR = 2.0  # m: an episode whose position error exceeds this has diverged


def stress_sweep(
    controller_names=defaults.CONTROLLERS,
    *,
    trajectory_names=HEATMAP_TRAJECTORIES,
    speeds=STRESS_SPEEDS,
    gust: float = STRESS_GUST,
    mass_scales=STRESS_SCALES,
    drag_scales=STRESS_SCALES,
    seed: int = 0,
    settings=None,
    **flight,
) -> dict:
    """Every controller over trajectories x mean wind speeds x mass scales x drag scales, in
    Dryden gusts, the wind heading and gust seed drawn per episode from ``seed`` (the same
    draws for every controller). An episode *diverged* when its position error exceeded
    ``DIVERGED_ERROR`` or its state went non-finite; the sweep itself never raises on a
    diverging episode. Returns the diverged fraction per controller, overall and per speed,
    with the MPC fallback counts and the median RMSE of the episodes that held.

    Args:
      controller_names: names of ``defaults.CONTROLLERS`` or model directories.
      trajectory_names: the trajectories flown.
      speeds: mean wind speeds, m/s; gust: the Dryden sigma, m/s.
      mass_scales, drag_scales: the plant's scales flown, each.
      seed: draws the headings and gust seeds.
      settings, flight: how the episodes fly, a ``closed_loop.FlightSettings`` or its
        fields as keywords (see ``flight_settings``). The first sensing seed flies.
    """
    from piwan_jax.model import wind as wind_lib

    settings = flight_settings(settings, **flight)
    grid = [
        (n, v, m, d)
        for n in trajectory_names
        for v in speeds
        for m in mass_scales
        for d in drag_scales
    ]
    rng = np.random.default_rng(seed)
    headings = rng.uniform(0.0, 2.0 * np.pi, len(grid))
    winds = [
        wind_lib.dryden((v * np.cos(h), v * np.sin(h), 0.0), gust, seed=seed * 100_003 + i)
        for i, ((_, v, _, _), h) in enumerate(zip(grid, headings, strict=True))
    ]
    cells = [(n, w, m, d) for (n, _, m, d), w in zip(grid, winds, strict=True)]
    flown = fly_cells(controller_names, cells, settings=settings, all_seeds=False, desc="stress")
    speed_of = np.array([v for _, v, _, _ in grid])
    out = {
        "table": "stress_diverged_fraction",
        "reference": settings.reference,
        "actuator_model": actuator_record(settings, flown),
        "weights": settings.weights,
        "sensing": _record(settings),
        "diverged_when": f"position error > {DIVERGED_ERROR} m or a non-finite state",
        "trajectories": list(trajectory_names),
        "speeds": list(speeds),
        "gust_sigma": gust,
        "mass_scales": list(mass_scales),
        "drag_scales": list(drag_scales),
        "episodes_per_controller": len(cells),
        "seed": seed,
        "controllers": {},
        "spec": spec_records(flown),
    }
    for name, res in flown.items():
        finite, max_error, rmse = res["finite"][0], res["max_error"][0], res["rmse"][0]
        diverged = ~finite | ~(max_error <= DIVERGED_ERROR)
        out["controllers"][name] = {
            "diverged_fraction": float(diverged.mean()),
            "diverged_fraction_by_speed": {
                f"{v:g}": float(diverged[speed_of == v].mean()) for v in speeds
            },
            "non_finite_episodes": int((~finite).sum()),
            "mpc_fallback_steps": int(res["fallbacks"][0].sum()),
            "median_rmse_held": float(np.median(rmse[~diverged])) if (~diverged).any() else None,
        }
    return out


# --- the disturbance matrix -------------------------------------------------------------------

MATRIX_CONTROLLERS = ("nom", "pi-wan", "dob", "pi-wan-horizon", "pi-wan-adaptive", "oracle")
MATRIX_SENSING = ("ideal", "mocap", "onboard")
MATRIX_TRAJECTORIES = (*defaults.UNSEEN_TRAJECTORIES, "fast_circle")
GUST_SEEDS = (0, 1, 2)
# Where the disturbance the vehicle meets changes along the MPC's horizon.
CHANGING = ("dryden", "sinusoid")
CHANGING_TRAJECTORIES = ("fast_circle",)


def matrix_disturbances() -> dict:
    """``{name: (description, [(wind, mass_scale, drag_scale), ...])}``: the cases of the
    disturbance matrix, the Dryden case once per gust seed."""
    from piwan_jax.model import wind as wind_lib

    steady = wind_lib.constant(5.0, 0.0)
    return {
        "steady": ("steady 5 m/s x-wind", [(steady, 1.0, 1.0)]),
        "dryden": (
            "Dryden gusts sigma 1.5 m/s, length 5 m on all axes, over a 4 m/s x mean, seeds "
            + ",".join(map(str, GUST_SEEDS)),
            [
                (wind_lib.dryden((4.0, 0.0, 0.0), sigma=1.5, seed=s, length=5.0), 1.0, 1.0)
                for s in GUST_SEEDS
            ],
        ),
        "sinusoid": (
            "sinusoidal x-wind 3 +- 2 m/s at 1 Hz",
            [(wind_lib.sinusoid((3.0, 0.0, 0.0), (2.0, 0.0, 0.0), frequency=1.0), 1.0, 1.0)],
        ),
        "payload": ("20 % payload (mass x 1.2) in 5 m/s x-wind", [(steady, 1.2, 1.0)]),
        "drag": ("drag x 1.3 in 5 m/s x-wind", [(steady, 1.0, 1.3)]),
    }


def disturbance_matrix(
    controller_names=MATRIX_CONTROLLERS,
    *,
    sensings=MATRIX_SENSING,
    trajectory_names=MATRIX_TRAJECTORIES,
    sensing_seeds=(0, 1, 2),
    checked=None,
    **flight,
) -> dict:
    """Tracking RMSE (m) of every controller in every disturbance case on every trajectory
    under every sensing profile: mean and std over model seeds x sensing seeds (x gust seeds
    for Dryden). Under ``ideal`` the sensing seeds change nothing and only the first flies.
    ``ratio_to_dob`` divides each controller's mean by DOB-MPC's in the same cell; the
    ``checks`` summarise each controller of ``checked`` against the observer, Nom-MPC and
    the oracle under each non-ideal profile (``matrix_checks``).

    Args:
      controller_names: the columns (names of ``defaults.CONTROLLERS``).
      sensings: the sensing profiles, one table each.
      trajectory_names: the trajectories (``trajectories.get`` names).
      sensing_seeds: every non-ideal cell flies once per seed.
      checked: the controllers the ``checks`` describe (default: every one of
        ``controller_names`` but ``nom``, ``dob`` and ``oracle``).
      flight: the other fields of ``closed_loop.FlightSettings`` (``flight_settings``), for
        every profile.
    """
    if "sensing" in flight:
        raise ValueError("the matrix flies every profile of sensings=; give no sensing=")
    base = flight_settings(None, **flight)
    for t in trajectory_names:
        trajectories.get(t)
    cases = matrix_disturbances()
    cells, where = [], []
    for dist, (_, variants) in cases.items():
        for t in trajectory_names:
            for wind, mass, drag in variants:
                where.append((dist, t))
                cells.append((t, wind, mass, drag))
    rows, records, specs, first = {}, {}, {}, None
    for profile in sensings:
        seeds = (sensing_seeds[0],) if profile == "ideal" else tuple(sensing_seeds)
        settings = dataclasses.replace(base, sensing=profile, sensing_seeds=seeds)
        flown = fly_cells(controller_names, cells, settings=settings, desc=f"matrix {profile}")
        records[profile] = _record(settings)
        rows[profile] = _matrix_rows(flown, where, cases, trajectory_names)
        specs[profile] = spec_records(flown)
        first = flown if first is None else first
    out = {
        "table": "disturbance_matrix",
        "unit": "m",
        "reference": base.reference,
        "actuator_model": actuator_record(base, first),
        "weights": base.weights,
        "controllers": list(controller_names),
        "trajectories": list(trajectory_names),
        "peak_speed": {t: trajectories.describe(t)["peak_speed"] for t in trajectory_names},
        "disturbances": {k: v[0] for k, v in cases.items()},
        "sensing": records,
        "rows": rows,
        "spec": specs,
    }
    out["ratio_to_dob"] = _ratios(out)
    if checked is None:
        checked = [c for c in controller_names if c not in ("nom", "dob", "oracle")]
    elif isinstance(checked, str):
        checked = [checked]
    out["checks"] = {}
    for name in checked:
        for profile, entry in matrix_checks(out, name).items():
            out["checks"].setdefault(profile, {})[name] = entry
    return out


def _matrix_rows(flown: dict, where: list, cases, trajectory_names) -> dict:
    """``{controller: {disturbance: {trajectory: mean, std, diverged}}}`` of one profile's
    flights; ``where[i]`` is the ``(disturbance, trajectory)`` of cell ``i``."""
    table = {}
    for name, res in flown.items():
        table[name] = {}
        for dist in cases:
            table[name][dist] = {}
            for t in trajectory_names:
                idx = [i for i, w in enumerate(where) if w == (dist, t)]
                vals = res["rmse"][:, idx].ravel()
                finite = res["finite"][:, idx].ravel()
                table[name][dist][t] = {
                    "mean": float(vals.mean()),
                    "std": float(vals.std()),
                    "diverged": int((~finite).sum()),
                }
    return table


def _ratios(table: dict) -> dict:
    out = {}
    for profile, rows in table["rows"].items():
        if "dob" not in rows:
            continue
        out[profile] = {
            name: {
                d: {t: row[d][t]["mean"] / rows["dob"][d][t]["mean"] for t in row[d]} for d in row
            }
            for name, row in rows.items()
        }
    return out


def _changing(dist: str, trajectory: str) -> bool:
    return dist in CHANGING or trajectory in CHANGING_TRAJECTORIES


def matrix_checks(table: dict, name: str, profiles=None) -> dict:
    """The summary of controller ``name`` in a disturbance matrix, per profile of
    ``profiles`` (default: every profile but ``ideal``, the ones the issues pin): the worst
    ratio to DOB-MPC, the mean ratio over the cells whose disturbance changes along the
    horizon (with the oracle's beside it), the smallest reduction against Nom-MPC and the
    diverged episodes."""
    out = {}
    for profile, ratios in table.get("ratio_to_dob", {}).items():
        rows = table["rows"][profile]
        wanted = profile != "ideal" if profiles is None else profile in profiles
        if not wanted or name not in ratios or "nom" not in rows:
            continue
        cells = [(d, t) for d in ratios[name] for t in ratios[name][d]]
        changing = [c for c in cells if _changing(*c)]
        mean_ratio = float(np.mean([ratios[name][d][t] for d, t in changing]))
        entry = {
            "controller": name,
            "worst_ratio_to_dob": float(max(ratios[name][d][t] for d, t in cells)),
            "changing_cells": [list(c) for c in changing],
            "mean_ratio_changing": mean_ratio,
            "reduction_vs_nom_min_percent": float(
                min(
                    100.0 * (1.0 - rows[name][d][t]["mean"] / rows["nom"][d][t]["mean"])
                    for d, t in cells
                )
            ),
            "diverged": int(sum(rows[name][d][t]["diverged"] for d, t in cells)),
        }
        if "oracle" in ratios:
            entry["oracle_mean_ratio_changing"] = float(
                np.mean([ratios["oracle"][d][t] for d, t in changing])
            )
        out[profile] = entry
    return out


def matrix_markdown(table: dict) -> str:
    """One table per sensing profile: a row per (disturbance, trajectory), a column per
    controller, mean ± std in m; then the ratio of each controller to DOB-MPC."""
    parts = []
    names = table["controllers"]
    for profile, rows in table["rows"].items():
        parts.append(f"**{profile}** (RMSE [m], mean ± std)\n")
        head = "| disturbance | trajectory | " + " | ".join(names) + " |"
        lines = [head, "|" + " --- |" * (len(names) + 2)]
        for d in table["disturbances"]:
            for t in table["trajectories"]:
                cells = [
                    f"{rows[n][d][t]['mean']:.3f} ± {rows[n][d][t]['std']:.3f}"
                    + (f" ({rows[n][d][t]['diverged']} div.)" if rows[n][d][t]["diverged"] else "")
                    for n in names
                ]
                lines.append(f"| {d} | {t} | " + " | ".join(cells) + " |")
        parts.append("\n".join(lines) + "\n")
    parts += [line + "\n" for line in matrix_check_lines(table)]
    return "\n".join(parts)


def _check_entries(table: dict):
    """``(profile, entry)`` of every check: ``checks`` maps a profile to one entry (records
    written before the checks covered every controller) or to one entry per controller."""
    for profile, value in table.get("checks", {}).items():
        if "worst_ratio_to_dob" in value:
            yield profile, value
        else:
            yield from ((profile, entry) for entry in value.values())


def matrix_check_lines(table: dict) -> list[str]:
    """One sentence per profile and checked controller of the matrix's ``checks`` (a bound
    is rounded down, so "at least" never claims more than was measured)."""
    lines = []
    for profile, check in _check_entries(table):
        least = math.floor(10.0 * check["reduction_vs_nom_min_percent"]) / 10.0
        # a controller above Nom-MPC somewhere is said so, not "at least -x % below"
        vs_nom = (
            f"at least {least:.1f} % below Nom-MPC"
            if least >= 0
            else f"{-least:.1f} % above Nom-MPC in its worst cell"
        )
        lines.append(
            f"{check.get('controller', 'pi-wan-adaptive')} under {profile}: worst ratio to "
            f"DOB-MPC {check['worst_ratio_to_dob']:.2f}, mean ratio on the changing cells "
            f"{check['mean_ratio_changing']:.2f} (oracle "
            f"{check.get('oracle_mean_ratio_changing', float('nan')):.2f}), {vs_nom}, "
            f"{check['diverged']} diverged"
        )
    return lines
