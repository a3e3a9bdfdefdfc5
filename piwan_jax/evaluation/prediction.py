"""The paper's Table I: how well each model predicts ``v'`` on recorded flights, and the
markdown of the paper's table layout (Table I and Table II share it).

The prediction RMSE of a model on an episode is ``sqrt(mean_k |a_pred,k - a_true,k|^2)``
over all its windows, in m/s^2; a variant's entry is the mean and standard deviation over
its training seeds. Any dataset can be scored, a user's imported flight logs too: per
flight (episodes of one name) and overall. One-step rows score what an online estimator
hands the MPC, from the recorded measurements up to the step before.
"""

from __future__ import annotations

import functools
import json

import numpy as np

from piwan_jax.base import defaults
from piwan_jax.control import registry
from piwan_jax.learn import dataset as data_lib
from piwan_jax.model import trajectories

PAPER_WIND = defaults.PAPER_WIND


def trajectory_split() -> dict:
    """``{trajectory: "trained" | "unseen"}`` of the seven."""
    return {
        n: ("trained" if n in trajectories.TRAINING else "unseen") for n in trajectories.names()
    }


def _episode_rmse(pred, true) -> float:
    return float(np.sqrt(np.mean(np.sum((np.asarray(pred) - np.asarray(true)) ** 2, axis=-1))))


ONLINE_ROW = "pi-wan + online correction"  # Table I's row for what pi-wan-adaptive hands over


def online_estimators(trained: dict, models_dir=None, aero: str = "basic") -> dict:
    """The one-step rows of Table I beyond the models: ``pi-wan + online correction`` (the
    ``pi-wan-adaptive`` estimator on PI-WAN's model, one per seed) when PI-WAN is among
    ``trained``, the observer ``dob`` and ``physics-dob`` (its drag law at the step's state
    plus its observer, from the steps before only; its coefficients and settings from
    ``models_dir``'s ``physics-dob.json`` of the plant's aerodynamics ``aero``, else the
    shipped ones) and ``pi-wan-physics`` (the same with its learned remainder, from
    ``models_dir``'s model of ``aero``, else the shipped one): ``{row: [estimator per
    seed]}``."""
    out = {}
    if "pi-wan" in trained:
        model = trained["pi-wan"]
        out[ONLINE_ROW] = [
            registry.make_estimator("pi-wan-adaptive", seed=s, model=model, models_dir=models_dir)
            for s in range(model.seeds)
        ]
    out["dob"] = [registry.make_estimator("dob")]
    out["physics-dob"] = [registry.make_estimator("physics-dob", models_dir=models_dir, aero=aero)]
    out[defaults.PHYSICS_VARIANT] = [
        registry.make_estimator(defaults.PHYSICS_VARIANT, models_dir=models_dir, aero=aero)
    ]
    return out


def _online_predictions(test: data_lib.Dataset, est, window: int) -> np.ndarray:
    """``(M,)``-ordered one-step predictions of an estimator over every episode, at the
    steps ``all_windows`` scores (``window - 1`` on), from the recorded measurements."""
    dt = float(test.control_dt)
    if est.physics is not None and est.physics.dt != dt:  # a filter runs at the rows' period
        est = est.replace(physics=est.physics.replace(dt=dt), dt=dt)
    preds = np.asarray(_replay()(est, test.states, test.inputs, test.accel))  # (E, N, 3)
    return preds[:, window - 1 :].reshape(-1, 3)


@functools.lru_cache(maxsize=1)
def _replay():
    """``disturbance.one_step_predictions`` over episodes, jitted once: the estimator is an
    argument, so every seed's (same structure, other parameters) reuses the graph."""
    import jax

    from piwan_jax.estimators import disturbance as disturbance_lib

    return jax.jit(jax.vmap(disturbance_lib.one_step_predictions, in_axes=(None, 0, 0, 0)))


def prediction_rmse(test: data_lib.Dataset, trained: dict, window: int, online=None):
    """``{model: {episode index: [rmse per seed]}}`` with ``"nom"`` the nominal model;
    ``online`` (``online_estimators``) adds rows scored one step ahead: the estimator sees
    the recorded measurements up to the step before the one it predicts."""
    if test.num_episodes == 0:
        raise ValueError("the test dataset has no episodes: nothing to score")
    wins, labels, nominal, episode = data_lib.all_windows(test, window)
    episode, labels, nominal = np.asarray(episode), np.asarray(labels), np.asarray(nominal)
    out = {"nom": {}}
    for e in range(test.num_episodes):
        sel = episode == e
        out["nom"][e] = [_episode_rmse(nominal[sel], labels[sel])]
    for name, model in trained.items():
        if model.spec.window > window:
            raise ValueError(f"model {name} needs windows of {model.spec.window} > {window}")
        w = wins[:, -model.spec.window :]
        preds = [np.asarray(model.predict(w, seed=s)) for s in range(model.seeds)]
        out[name] = {}
        for e in range(test.num_episodes):
            sel = episode == e
            out[name][e] = [_episode_rmse(p[sel], labels[sel]) for p in preds]
    for name, ests in (online or {}).items():
        preds = [_online_predictions(test, est, window) for est in ests]
        out[name] = {
            e: [_episode_rmse(p[episode == e], labels[episode == e]) for p in preds]
            for e in range(test.num_episodes)
        }
    return out


def _seed_stats(per_episode: dict, idx) -> dict:
    # Per seed: the mean over the selected episodes; then mean and std over seeds.
    by_seed = np.mean([per_episode[e] for e in idx], axis=0)
    return {"mean": float(np.mean(by_seed)), "std": float(np.std(by_seed))}


def prediction_table(test: data_lib.Dataset, trained: dict, window: int = 20, online=None) -> dict:
    """Table I as one JSON-ready object: ``rows`` (the paper's layout: the seven
    trajectories at 5 m/s x-wind), ``rows_wind_average`` (over every wind of the data),
    ``rows_by_flight`` (grouped by the episodes' own names, e.g. an imported log's flights)
    and ``overall`` (every episode). Rows the data has no episode for are left out.
    ``online`` adds one-step rows (``online_estimators``). For a dataset of imported flight
    logs (``piwan import-csv``) only the user's flights and the overall rows are written:
    the paper's rows, split and wind do not apply to them."""
    per = prediction_rmse(test, trained, window, online)
    winds = [tuple(float(v) for v in w[:2]) for w in np.asarray(test.episode_wind)]
    seeds = max((m.seeds for m in trained.values()), default=1)
    flights = list(dict.fromkeys(test.names))  # in order of appearance

    def rows(select):
        table = {}
        for model, episodes in per.items():
            table[model] = {}
            for name in trajectories.names():
                idx = [e for e in episodes if test.names[e] == name and select(winds[e])]
                if idx:
                    table[model][name] = _seed_stats(episodes, idx)
        return table

    out = {
        "table": "prediction_rmse",
        "unit": "m/s^2",
        "wind": [*PAPER_WIND, 0.0],
        "seeds": seeds,
        "rows": rows(lambda w: np.allclose(w, PAPER_WIND)),
        "rows_wind_average": rows(lambda w: True),
        "winds_averaged": sorted(set(winds)),
        "rows_by_flight": {
            model: {
                f: _seed_stats(episodes, [e for e in episodes if test.names[e] == f])
                for f in flights
            }
            for model, episodes in per.items()
        },
        "overall": {model: _seed_stats(eps, list(eps)) for model, eps in per.items()},
        "episodes": test.num_episodes,
        "one_step_rows": sorted(online or {}),
        "split": trajectory_split(),
    }
    if is_imported(test):
        for key in ("wind", "rows", "rows_wind_average", "winds_averaged", "split"):
            del out[key]
        out["source"] = "imported flight logs"
    return out


def is_imported(test: data_lib.Dataset) -> bool:
    """True for a dataset written by ``piwan import`` (a user's flight logs)."""
    try:
        meta = json.loads(test.meta)
    except (TypeError, ValueError):
        return False
    return isinstance(meta, dict) and meta.get("kind") in ("import-csv", "import-ulog")


def has_paper_rows(table: dict) -> bool:
    """True when the table has any of the seven trajectories at the paper's wind."""
    return any(table.get("rows", {}).values())


def markdown(table: dict, rows_key: str = "rows") -> str:
    """The table in the paper's layout: a row per model, a column per trajectory, and for
    Table II the change against Nom-MPC on the unseen trajectories."""
    names = [n for n in trajectories.names() if any(n in r for r in table[rows_key].values())]
    split = table["split"]
    change = table.get("change_vs_nom_percent", {})
    unseen = [n for n in names if split[n] == "unseen"] if change else []
    cols = [f"{n}{'' if split[n] == 'trained' else ' (unseen)'}" for n in names]
    cols += [f"Δ {n} vs nom" for n in unseen]
    lines = ["| model | " + " | ".join(cols) + " |", "|" + " --- |" * (len(cols) + 1)]
    for model, row in table[rows_key].items():
        # No training seeds and no sensing seeds: no spread to show.
        single = model in defaults.UNLEARNED_CONTROLLERS and all(
            c["std"] < 1e-6 for c in row.values() if c is not None
        )
        cells = []
        for n in names:
            c = row.get(n)
            if c is None:
                cells.append("–")
            else:
                cells.append(f"{c['mean']:.3f}" if single else f"{c['mean']:.3f} ± {c['std']:.3f}")
        cells += [f"{change[model][n]:+.1f} %" for n in unseen]
        lines.append(f"| {model} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def markdown_by_flight(table: dict) -> str:
    """Table I of any dataset: a row per model, a column per flight, and the overall RMSE."""
    by_flight = table["rows_by_flight"]
    flights = list(next(iter(by_flight.values())))
    lines = [
        "| model | " + " | ".join(flights) + " | overall |",
        "|" + " --- |" * (len(flights) + 2),
    ]
    for model, row in by_flight.items():
        cells = [row[f] for f in flights] + [table["overall"][model]]
        text = [
            f"{c['mean']:.3f}"
            if model in defaults.UNLEARNED_CONTROLLERS
            else f"{c['mean']:.3f} ± {c['std']:.3f}"
            for c in cells
        ]
        lines.append(f"| {model} | " + " | ".join(text) + " |")
    return "\n".join(lines)
