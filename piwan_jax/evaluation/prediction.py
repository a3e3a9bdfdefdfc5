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
from piwan_jax.control import controllers, registry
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


def online_estimators(
    trained: dict, models_dir=None, aero: str = "basic", rate_loop: str = defaults.DEFAULT_RATE_LOOP
) -> dict:
    """The one-step rows of Table I beyond the models: ``pi-wan + online correction`` (the
    ``pi-wan-adaptive`` estimator on PI-WAN's model, one per seed) when PI-WAN is among
    ``trained``, the observer ``dob`` and ``physics-dob`` (its drag law at the step's state
    plus its observer, from the steps before only; its coefficients and settings from
    ``models_dir``'s ``physics-dob.json`` of the plant's aerodynamics ``aero``, else the
    shipped ones) and ``pi-wan-physics`` (the same with its learned remainder, from
    ``models_dir``'s model of ``aero`` and ``rate_loop``, else the shipped one): ``{row:
    [estimator per seed]}``."""
    out = {}
    if "pi-wan" in trained:
        model = trained["pi-wan"]
        out[ONLINE_ROW] = [
            controllers.make_estimator(
                "pi-wan-adaptive", seed=s, model=model, models_dir=models_dir
            )
            for s in range(model.seeds)
        ]
    out["dob"] = [controllers.make_estimator("dob")]
    out["physics-dob"] = [
        controllers.make_estimator("physics-dob", models_dir=models_dir, aero=aero)
    ]
    out[defaults.PHYSICS_VARIANT] = [
        controllers.make_estimator(
            defaults.PHYSICS_VARIANT, models_dir=models_dir, aero=aero, rate_loop=rate_loop
        )
    ]
    return out


def row_sources(
    rows, models_dir=None, profile: str = "ideal", aero: str = "basic",
    rate_loop: str = defaults.DEFAULT_RATE_LOOP,
) -> dict:  # fmt: skip
    """``{row: what it read}`` for the rows of a prediction table (``ControllerSpec.sources``: the
    model directory or file and its checksum; ``{}`` for the nominal model), resolved as
    ``online_estimators`` and the variants' lookup build them, so a record says which models
    it scored."""
    named = {ONLINE_ROW: "pi-wan-adaptive"}
    out = {}
    for row in rows:
        name = named.get(row, row)
        # the physics rows are built with their ideal-sensing settings (online_estimators)
        own = "ideal" if registry.term_of(name) == "physics" else profile
        if name == "nom":
            out[row] = {}
            continue
        spec = controllers.resolve(
            name, aero=aero, rate_loop=rate_loop, models_dir=models_dir, sensing=own,
            weights="paper",
        )  # fmt: skip
        out[row] = spec.sources()
    return out


def _online_predictions(test: data_lib.Dataset, est, window: int) -> np.ndarray:
    """``(M,)``-ordered one-step predictions of an estimator over every episode, at the
    steps ``all_windows`` scores (``window - 1`` on), from the recorded measurements."""
    est = _at_period(est, float(test.control_dt))
    preds = np.asarray(_replay()(est, test.states, test.inputs, test.accel))  # (E, N, 3)
    return preds[:, window - 1 :].reshape(-1, 3)


def _at_period(est, dt: float):
    """``est`` with its filter run at the rows' period ``dt``."""
    if est.physics is not None and est.physics.dt != dt:
        est = est.replace(physics=est.physics.replace(dt=dt), dt=dt)
    return est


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


# --- along the horizon ----------------------------------------------------------------------

HELD = " (input held)"  # the suffix of a look-ahead row flown with the input of now held


def horizon_steps(horizons, dt: float) -> tuple[int, ...]:
    """Steps ahead ``k`` (``1`` first: Table I's one-step rows) of ``horizons`` in seconds at
    the rows' period ``dt``: ``k = h / dt``, the stage of the MPC's horizon that ends ``h``
    after now; ``ValueError`` unless each is a positive whole number of periods."""
    steps = [1]
    for h in horizons:
        k = float(h) / float(dt)
        if not (np.isfinite(k) and k >= 1 and abs(k - round(k)) < 1e-6):
            raise ValueError(
                f"--horizon {h} s is not a positive whole number of the data's period {dt} s"
            )
        if int(round(k)) not in steps:
            steps.append(int(round(k)))
    return tuple(steps)


def horizon_estimators(
    trained: dict, models_dir=None, aero: str = "basic", rate_loop=defaults.DEFAULT_RATE_LOOP
):
    """``online_estimators`` and ``pi-wan-horizon`` (PI-WAN's model along the horizon) when
    PI-WAN is among ``trained``: every estimator the horizon table scores online."""
    out = online_estimators(trained, models_dir, aero, rate_loop)
    if "pi-wan" in trained:
        model = trained["pi-wan"]
        out["pi-wan-horizon"] = [
            controllers.make_estimator("pi-wan-horizon", seed=s, model=model, models_dir=models_dir)
            for s in range(model.seeds)
        ]
    return out


def looks_ahead(est) -> bool:
    """True for an estimator whose disturbance changes with the predicted state (the drag
    law, a model along the horizon); the others hold theirs."""
    return est.kind == "physics" or bool(est.horizon_points)


@functools.lru_cache(maxsize=4)
def _lookahead(steps: tuple[int, ...], held: bool):
    """``(E, K, N, 3)`` predictions of ``v'`` at every step ``t`` for the step ``k - 1`` later
    (the stand-in: the recorded state and input there, the last row where it runs out),
    from the steps before ``t`` only; jitted once per horizon set."""
    import jax
    import jax.numpy as jnp

    from piwan_jax.estimators import disturbance as disturbance_lib

    def episode(est, states, inputs, accel):
        before = disturbance_lib.states_before(est, states, inputs, accel)
        n = states.shape[0]

        def offset(j):
            idx = jnp.minimum(jnp.arange(n) + j, n - 1)

            def one(st, x, u, xa, ua):
                return disturbance_lib.lookahead(est, st, (x, u), (xa, ua), u if held else None)

            return jax.vmap(one)(before, states, inputs, states[idx], inputs[idx])

        return jnp.stack([offset(k - 1) for k in steps])

    return jax.jit(jax.vmap(episode, in_axes=(None, 0, 0, 0)))


def _squares(errors, valid) -> np.ndarray:
    """``(E,)`` sums of the squared errors ``(E, N, 3)`` over the ``valid (E, N)`` rows."""
    return np.sum(np.where(valid[..., None], errors, 0.0) ** 2, axis=(1, 2))


def horizon_errors(test: data_lib.Dataset, trained: dict, window: int, online, steps) -> dict:
    """``{row: [(E, K) sums of squared errors per seed]}`` and the ``(E, K)`` row counts
    under ``"_count"``: for each step ``t`` a window's worth into a flight, the error of
    ``v'`` predicted for the step ``k - 1`` later against the true one, over the rows where
    that step is recorded. Models and ``nom`` hold their residual of ``t``; the online
    estimators look ahead as ``disturbance.lookahead`` does, and a look-ahead row once more
    with its input held (``HELD``)."""
    if test.num_episodes == 0:
        raise ValueError("the test dataset has no episodes: nothing to score")
    n = test.steps
    truth = np.asarray(test.label_truth)  # (E, N, 3)
    nominal = np.asarray(test.nominal)
    true_residual = truth - nominal
    t = np.arange(n)
    valid = {k: (t >= window - 1) & (t + k - 1 <= n - 1) for k in steps}
    count = np.stack([np.full(test.num_episodes, valid[k].sum()) for k in steps], 1)

    def ahead(a, k):  # a's row t + k - 1 at row t (zeros past the end)
        return np.concatenate([a[:, k - 1 :], np.zeros_like(a[:, : k - 1])], axis=1)

    def mask(k):  # (E, N): the rows t scored at step k
        return np.broadcast_to(valid[k], truth.shape[:2])

    def held_rows(residual_now):  # (E, N, 3) residual of t, held
        return np.stack(
            [_squares(residual_now - ahead(true_residual, k), mask(k)) for k in steps], axis=1
        )

    out = {"_count": count, "nom": [held_rows(np.zeros_like(true_residual))]}
    if trained:
        wins, _, nom_w, _ = data_lib.all_windows(test, window)
        for name, model in trained.items():
            w = wins[:, -model.spec.window :]
            seeds = []
            for s in range(model.seeds):
                res = np.zeros_like(true_residual)
                res[:, window - 1 :] = (
                    np.asarray(model.predict(w, seed=s)) - np.asarray(nom_w)
                ).reshape(test.num_episodes, n - window + 1, 3)
                seeds.append(held_rows(res))
            out[name] = seeds
    dt = float(test.control_dt)
    for name, ests in (online or {}).items():
        for held in (False, True):
            if held and not looks_ahead(ests[0]):
                continue
            seeds = []
            for est in ests:
                est = _at_period(est, dt)
                preds = np.asarray(
                    _lookahead(tuple(steps), held)(est, test.states, test.inputs, test.accel)
                )  # (E, K, N, 3)
                seeds.append(
                    np.stack(
                        [
                            _squares(preds[:, i] - ahead(truth, k), mask(k))
                            for i, k in enumerate(steps)
                        ],
                        axis=1,
                    )
                )
            out[name + (HELD if held else "")] = seeds
    return out


def horizon_table(test: data_lib.Dataset, trained: dict, window: int, online, horizons) -> dict:
    """The prediction along the horizon as one JSON-ready object: for each row and each
    horizon (``horizons`` in seconds; the first column is one step, Table I's one-step rows),
    the RMSE of ``v'`` pooled over the rows of each flight (``by_flight``) and of all of them
    (``overall``), mean and std over the training seeds."""
    dt = float(test.control_dt)
    steps = horizon_steps(horizons, dt)
    sq = horizon_errors(test, trained, window, online, steps)
    count = sq.pop("_count")
    flights = list(dict.fromkeys(test.names))

    def pooled(seeds, idx):
        per_seed = [np.sqrt(s[idx].sum(0) / count[idx].sum(0)) for s in seeds]  # (K,) each
        mean, std = np.mean(per_seed, 0), np.std(per_seed, 0)
        return [{"mean": float(m), "std": float(d)} for m, d in zip(mean, std, strict=True)]

    names = np.asarray(test.names)
    return {
        "table": "horizon_prediction_rmse",
        "unit": "m/s^2",
        "dt": dt,
        "steps": list(steps),
        "horizons_s": [round(k * dt, 6) for k in steps],
        "stand_in": "the recorded state and input at t + k - 1; held rows: the residual of t",
        "look_ahead_rows": sorted(r for r in sq if r.endswith(HELD) or r + HELD in sq),
        "overall": {row: pooled(seeds, np.arange(test.num_episodes)) for row, seeds in sq.items()},
        "by_flight": {
            row: {f: pooled(seeds, np.nonzero(names == f)[0]) for f in flights}
            for row, seeds in sq.items()
        },
    }


def horizon_markdown(table: dict, flight: str | None = None) -> str:
    """A row per estimator, a column per horizon (s): the pooled RMSE of ``v'`` overall, or
    of one ``flight``."""
    cells = table["overall"] if flight is None else {
        r: v[flight] for r, v in table["by_flight"].items()
    }  # fmt: skip
    cols = [f"{h:g} s" for h in table["horizons_s"]]
    lines = ["| row | " + " | ".join(cols) + " |", "|" + " --- |" * (len(cols) + 1)]
    for row, values in cells.items():
        text = [
            f"{c['mean']:.3f}" if c["std"] < 1e-9 else f"{c['mean']:.3f} ± {c['std']:.3f}"
            for c in values
        ]
        lines.append(f"| {row} | " + " | ".join(text) + " |")
    return "\n".join(lines)


def horizon_ratios(table: dict, base: str = "dob") -> dict:
    """``{row: {"overall": [ratio per horizon], "worst_flight": [(flight, ratio) per
    horizon]}}``: each look-ahead row's pooled RMSE over ``base``'s (the observer by
    default), overall and on its worst flight."""
    if base not in table["overall"]:
        raise ValueError(f"the table has no {base!r} row to compare with")
    out = {}
    for row, cells in table["overall"].items():
        if row == base or row == "nom":
            continue
        ratios = [c["mean"] / b["mean"] for c, b in zip(cells, table["overall"][base], strict=True)]
        worst = []
        for i in range(len(cells)):
            per = {
                f: table["by_flight"][row][f][i]["mean"] / table["by_flight"][base][f][i]["mean"]
                for f in table["by_flight"][row]
            }
            flight = max(per, key=per.get)
            worst.append((flight, per[flight]))
        out[row] = {"overall": ratios, "worst_flight": worst}
    return out


def horizon_ratio_markdown(table: dict, base: str = "dob") -> str:
    """``horizon_ratios`` as a table: a row per estimator, per horizon its pooled RMSE over
    ``base``'s, and (after a slash) its worst flight's."""
    cols = [f"{h:g} s" for h in table["horizons_s"]]
    lines = [f"| row (÷ {base}: pooled / worst flight) | " + " | ".join(cols) + " |"]
    lines.append("|" + " --- |" * (len(cols) + 1))
    for row, r in horizon_ratios(table, base).items():
        cells = [
            f"{o:.3f} / {w:.3f} ({f})"
            for o, (f, w) in zip(r["overall"], r["worst_flight"], strict=True)
        ]
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
