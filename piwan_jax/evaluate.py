"""Evaluation: the paper's Table I (prediction RMSE of ``v'``) in markdown and JSON.

Test data is flown exactly like the training data (Nom-MPC on the plant) but on all seven
trajectories, at the paper's 5 m/s x-wind and over a set of winds that includes speeds the
training grid never saw. The prediction RMSE of a model on an episode is
``sqrt(mean_k |a_pred,k - a_true,k|^2)`` over all its windows, in m/s^2; a variant's entry is
the mean and standard deviation over its training seeds.
"""

from __future__ import annotations

import numpy as np

from piwan_jax import data as data_lib
from piwan_jax import trajectories

PAPER_WIND = (5.0, 0.0)
# Unseen speeds (1, 3, 5, 7 m/s) and directions, none on the training grid.
TEST_WINDS = ((1.0, 0.0), (3.0, -2.0), (5.0, 0.0), (7.0, 2.0))


def test_config(winds=TEST_WINDS, seconds: float = 20.0, backend: str = "mjx", seed: int = 1):
    """One episode per trajectory and wind. ``CollectConfig`` takes a grid, so collect a
    grid per wind and concatenate (see ``collect_test``)."""
    return [
        data_lib.CollectConfig(
            wind_x=(vx,),
            wind_y=(vy,),
            trajectories=trajectories.names(),
            seconds=seconds,
            backend=backend,
            seed=seed,
            chunk=len(trajectories.names()),
        )
        for vx, vy in winds
    ]


def collect_test(winds=TEST_WINDS, *, seconds=20.0, backend="mjx", plant=None, progress=True):
    """The test dataset: every trajectory at every wind of ``winds``."""
    parts = [
        data_lib.collect(c, plant=plant, progress=progress)
        for c in test_config(winds, seconds, backend)
    ]
    first = parts[0]
    cat = {k: np.concatenate([np.asarray(getattr(p, k)) for p in parts]) for k in data_lib._ARRAYS}
    names = tuple(n for p in parts for n in p.names)
    return data_lib.Dataset(**cat, names=names, meta=first.meta)


def _episode_rmse(pred, true) -> float:
    return float(np.sqrt(np.mean(np.sum((np.asarray(pred) - np.asarray(true)) ** 2, axis=-1))))


def prediction_rmse(test: data_lib.Dataset, trained: dict, window: int):
    """``{model: {episode index: [rmse per seed]}}`` with ``"nom"`` the nominal model."""
    wins, labels, nominal, episode = data_lib.all_windows(test, window)
    episode = np.asarray(episode)
    out = {"nom": {}}
    for e in range(test.num_episodes):
        sel = episode == e
        out["nom"][e] = [_episode_rmse(np.asarray(nominal)[sel], np.asarray(labels)[sel])]
    for name, model in trained.items():
        if model.spec.window > window:
            raise ValueError(f"model {name} needs windows of {model.spec.window} > {window}")
        w = wins[:, -model.spec.window :]
        preds = [np.asarray(model.predict(w, seed=s)) for s in range(model.seeds)]
        out[name] = {}
        for e in range(test.num_episodes):
            sel = episode == e
            out[name][e] = [_episode_rmse(p[sel], np.asarray(labels)[sel]) for p in preds]
    return out


def prediction_table(test: data_lib.Dataset, trained: dict, window: int = 20) -> dict:
    """Table I as one JSON-ready object (the contract's layout), plus the wind average."""
    per = prediction_rmse(test, trained, window)
    winds = [tuple(float(v) for v in w[:2]) for w in np.asarray(test.episode_wind)]
    seeds = max((m.seeds for m in trained.values()), default=1)

    def rows(select):
        table = {}
        for model, episodes in per.items():
            table[model] = {}
            for name in trajectories.names():
                idx = [e for e in episodes if test.names[e] == name and select(winds[e])]
                if not idx:
                    continue
                # Per seed: the mean over the selected episodes; then mean and std over seeds.
                by_seed = np.mean([episodes[e] for e in idx], axis=0)
                table[model][name] = {
                    "mean": float(np.mean(by_seed)),
                    "std": float(np.std(by_seed)),
                }
        return table

    return {
        "table": "prediction_rmse",
        "unit": "m/s^2",
        "wind": [*PAPER_WIND, 0.0],
        "seeds": seeds,
        "rows": rows(lambda w: np.allclose(w, PAPER_WIND)),
        "rows_wind_average": rows(lambda w: True),
        "winds_averaged": sorted({w for w in winds}),
        "split": {
            n: ("trained" if n in trajectories.TRAINING else "unseen") for n in trajectories.names()
        },
    }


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
        single = model in ("nom", "dob")  # no training seeds: no spread to show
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


def tracking_table(
    controllers=("nom", "tcn", "pi-mlp", "pi-tcn", "pi-wan", "dob"),
    *,
    wind=PAPER_WIND,
    plant=None,
    seconds=None,
    progress: bool = True,
) -> dict:
    """Table II: tracking RMSE in m of each controller on all seven trajectories in ``wind``;
    learned controllers: mean and std over their training seeds (each seed's model flies);
    ``change_vs_nom`` is the relative change of the mean against Nom-MPC, in percent."""
    from piwan_jax import closed_loop
    from piwan_jax import plant as plant_lib
    from piwan_jax import wind as wind_lib

    plant = plant or plant_lib.make()
    names = trajectories.names()
    trajs = [trajectories.get(n) for n in names]
    winds = [wind_lib.constant(float(wind[0]), float(wind[1]))] * len(names)
    rows, seeds_used = {}, 1
    bar = data_lib.progress_bar(len(controllers), "track", progress, unit="controller")
    for controller in controllers:
        model = None
        if controller not in ("nom", "dob"):
            model = closed_loop.load_controller_model(controller)  # once, for every seed
        n_seeds = 1 if model is None else model.seeds
        seeds_used = max(seeds_used, n_seeds)
        per_seed = []
        for s in range(n_seeds):
            est = closed_loop.make_estimator(controller, seed=s, model=model)
            result = closed_loop.track_many(
                controller, trajs, winds, plant=plant, seconds=seconds, estimator=est
            )
            per_seed.append(np.asarray(result.rmse))
        per_seed = np.array(per_seed)  # (S, 7)
        rows[controller] = {
            n: {"mean": float(per_seed[:, i].mean()), "std": float(per_seed[:, i].std())}
            for i, n in enumerate(names)
        }
        bar.update(1)
    bar.close()
    change = {}
    if "nom" in rows:
        for controller, row in rows.items():
            change[controller] = {
                n: 100.0 * (row[n]["mean"] - rows["nom"][n]["mean"]) / rows["nom"][n]["mean"]
                for n in trajectories.UNSEEN
            }
    return {
        "table": "tracking_rmse",
        "unit": "m",
        "wind": [float(wind[0]), float(wind[1]), 0.0],
        "seeds": seeds_used,
        "rows": rows,
        "change_vs_nom_percent": change,
        "split": {n: ("trained" if n in trajectories.TRAINING else "unseen") for n in names},
    }


HEATMAP_TRAJECTORIES = ("spiral", "warped_ellipse", "lemniscate_e")
HEATMAP_WIND_X = (0.0, 2.0, 4.0, 6.0, 8.0)
HEATMAP_WIND_Y = (-4.0, -2.0, 0.0, 2.0, 4.0)


def wind_sweep(
    controllers=("nom", "tcn", "pi-mlp", "pi-tcn", "pi-wan", "dob"),
    *,
    trajectories_=HEATMAP_TRAJECTORIES,
    wind_x=HEATMAP_WIND_X,
    wind_y=HEATMAP_WIND_Y,
    plant=None,
    seconds=None,
    progress: bool = True,
) -> dict:
    """Tracking RMSE over a wind grid for each controller (seed 0 of learned ones): one
    vmapped ``track_many`` per controller over trajectories x winds. Returns a JSON-ready
    object with ``rmse[controller]`` of shape (trajectories, len(wind_y), len(wind_x))."""
    from piwan_jax import closed_loop
    from piwan_jax import plant as plant_lib
    from piwan_jax import wind as wind_lib

    plant = plant or plant_lib.make()
    cells = [(n, vx, vy) for n in trajectories_ for vy in wind_y for vx in wind_x]
    trajs = [trajectories.get(n) for n, _, _ in cells]
    winds = [wind_lib.constant(vx, vy) for _, vx, vy in cells]
    shape = (len(trajectories_), len(wind_y), len(wind_x))
    out = {
        "table": "wind_sweep_rmse",
        "unit": "m",
        "trajectories": list(trajectories_),
        "wind_x": list(wind_x),
        "wind_y": list(wind_y),
        "rmse": {},
    }
    bar = data_lib.progress_bar(len(controllers), "sweep", progress, unit="controller")
    for controller in controllers:
        result = closed_loop.track_many(controller, trajs, winds, plant=plant, seconds=seconds)
        out["rmse"][controller] = np.asarray(result.rmse).reshape(shape).tolist()
        bar.update(1)
    bar.close()
    return out


STRESS_SPEEDS = (0.0, 4.0, 8.0, 12.0)  # m/s mean wind, heading drawn per episode
STRESS_GUST = 1.5  # m/s Dryden sigma
STRESS_SCALES = (0.7, 1.0, 1.3)  # mass and drag scales, each
DIVERGED_ERROR = 2.0  # m: an episode whose position error exceeds this has diverged


def stress_sweep(
    controllers=("nom", "tcn", "pi-mlp", "pi-tcn", "pi-wan", "dob"),
    *,
    trajectories_=HEATMAP_TRAJECTORIES,
    speeds=STRESS_SPEEDS,
    gust: float = STRESS_GUST,
    mass_scales=STRESS_SCALES,
    drag_scales=STRESS_SCALES,
    plant=None,
    seconds=None,
    seed: int = 0,
    progress: bool = True,
) -> dict:
    """Every controller over trajectories x mean wind speeds x mass scales x drag scales, in
    Dryden gusts, the wind heading and gust seed drawn per episode from ``seed`` (the same
    draws for every controller). An episode *diverged* when its position error exceeded
    ``DIVERGED_ERROR`` or its state went non-finite; the sweep itself never raises on a
    diverging episode. Returns the diverged fraction per controller, overall and per speed,
    with the MPC fallback counts and the median RMSE of the episodes that held."""
    from piwan_jax import closed_loop
    from piwan_jax import plant as plant_lib
    from piwan_jax import wind as wind_lib

    plant = plant or plant_lib.make()
    cells = [
        (n, v, m, d)
        for n in trajectories_
        for v in speeds
        for m in mass_scales
        for d in drag_scales
    ]
    rng = np.random.default_rng(seed)
    headings = rng.uniform(0.0, 2.0 * np.pi, len(cells))
    winds = [
        wind_lib.dryden((v * np.cos(h), v * np.sin(h), 0.0), gust, seed=seed * 100_003 + i)
        for i, ((_, v, _, _), h) in enumerate(zip(cells, headings, strict=True))
    ]
    trajs = [trajectories.get(n) for n, _, _, _ in cells]
    speed_of = np.array([v for _, v, _, _ in cells])
    out = {
        "table": "stress_diverged_fraction",
        "diverged_when": f"position error > {DIVERGED_ERROR} m or a non-finite state",
        "trajectories": list(trajectories_),
        "speeds": list(speeds),
        "gust_sigma": gust,
        "mass_scales": list(mass_scales),
        "drag_scales": list(drag_scales),
        "episodes_per_controller": len(cells),
        "seed": seed,
        "controllers": {},
    }
    bar = data_lib.progress_bar(len(controllers), "stress", progress, unit="controller")
    for controller in controllers:
        result = closed_loop.track_many(
            controller,
            trajs,
            winds,
            plant=plant,
            seconds=seconds,
            mass_scales=[m for _, _, m, _ in cells],
            drag_scales=[d for _, _, _, d in cells],
        )
        finite = np.all(np.isfinite(np.asarray(result.states)), axis=(1, 2))
        max_error = np.asarray(result.max_error)
        diverged = ~finite | ~(max_error <= DIVERGED_ERROR)
        rmse = np.asarray(result.rmse)
        out["controllers"][controller] = {
            "diverged_fraction": float(diverged.mean()),
            "diverged_fraction_by_speed": {
                f"{v:g}": float(diverged[speed_of == v].mean()) for v in speeds
            },
            "non_finite_episodes": int((~finite).sum()),
            "mpc_fallback_steps": int(np.asarray(result.fallbacks).sum()),
            "median_rmse_held": float(np.median(rmse[~diverged])) if (~diverged).any() else None,
        }
        bar.update(1)
    bar.close()
    return out
