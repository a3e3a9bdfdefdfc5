"""``piwan reproduce``: the paper's pipeline end to end, into one report.

Stages: collect the training set, train the four variants, Table I, Table II, the wind-sweep
heat maps; everything is written under ``out`` (``data/``, ``checkpoints/``, ``*.json``,
``*.md``, ``heatmap.png``) and summarised in ``report.md`` with the exact configuration and
wall time of each stage. A stage whose output already exists is reused, so an interrupted run
picks up where it stopped (training itself resumes from its last epoch).
"""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

import jax
import numpy as np

PROFILES = {
    # About 10 minutes on a 2-core CPU from a fresh clone (compilation included).
    "quick": dict(seeds=(0, 1), epochs=8, steps_per_epoch=100, sweep_seconds=10.0),
    # The shipped checkpoints' protocol.
    "paper": dict(seeds=(0, 1, 2), epochs=20, steps_per_epoch=150, sweep_seconds=None),
    # A smoke check of every stage in about a minute (the test suite runs it): tiny data,
    # tiny models, sub-second episodes. Its numbers mean nothing.
    # Every closed loop here is 7 or 3 episodes of 1 s, so the few graphs compile once.
    "tiny": dict(
        seeds=(0,),
        epochs=1,
        steps_per_epoch=5,
        variants=("pi-wan",),
        sweep_seconds=1.0,
        track_seconds=1.0,
        test_seconds=1.0,
        collect=dict(
            wind_x=(0.0, 4.0),
            wind_y=(0.0,),
            trajectories=("circle", "lemniscate"),
            seconds=1.0,
            chunk=7,
        ),
        train=dict(
            window=8,
            channels=8,
            batch_size=32,
            pi_pool=64,
            pi_batch=16,
            pi_every=2,
            val_windows=64,
        ),
        sweep_grid=dict(wind_x=(6.0,), wind_y=(0.0,)),
    ),  # fmt: skip
}


FIGURE_TRAJECTORIES = ("spiral", "warped_ellipse", "lemniscate_e")


def figures(out, *, plant, test, trained: dict, seconds=None, how: str = "") -> dict:
    """The paper's figures into ``out``: ``tracks.png`` (3-D tracks and projections of
    Nom-MPC against PI-WAN-MPC on spiral, warped_ellipse and lemniscate_e at 5 m/s),
    ``prediction.png`` (predicted against true v' on warped_ellipse at 5 m/s, every
    variant's seed-0 model) and ``prediction_rmse.png`` (Table I as bars, from
    ``out/table1.json``). Named controllers resolve to the models under
    ``closed_loop.checkpoint_root()``; ``how`` is prepended to every caption."""
    import piwan_jax as pw
    from piwan_jax import data, evaluate, plots

    out = Path(out)
    wind = pw.wind.constant(*evaluate.PAPER_WIND)
    runs = {
        c: pw.closed_loop.track_many(
            c, list(FIGURE_TRAJECTORIES), [wind] * 3, plant=plant, seconds=seconds
        )
        for c in ("nom", "pi-wan")
    }
    labels = {"nom": "Nom-MPC", "pi-wan": "PI-WAN-MPC"}
    tracks = {
        name: (
            np.asarray(runs["nom"].references[i]),
            {labels[c]: np.asarray(r.positions[i]) for c, r in runs.items()},
        )
        for i, name in enumerate(FIGURE_TRAJECTORIES)
    }
    paths = {}
    paths["tracks"] = plots.tracks_figure(
        out / "tracks.png",
        tracks,
        f"Nom-MPC against PI-WAN-MPC, wind {list(evaluate.PAPER_WIND)} m/s",
        f"{how}; {plant.backend.upper()} plant, PI-WAN seed 0; piwan_jax {pw.__version__}",
    )
    names = np.asarray(test.names)
    wind_x = np.asarray(test.episode_wind)[:, 0]
    picks = np.flatnonzero((names == "warped_ellipse") & np.isclose(wind_x, evaluate.PAPER_WIND[0]))
    if picks.size:
        episode = test.select([int(picks[0])])
        window = max(m.spec.window for m in trained.values())
        wins, labels_true, nom, _ = data.all_windows(episode, window)
        preds = {"nominal": np.asarray(nom)}
        for variant, model in trained.items():
            preds[variant] = np.asarray(model.predict(wins[:, -model.spec.window :], seed=0))
        times = 0.02 * np.arange(window - 1, episode.steps)
        paths["prediction"] = plots.prediction_figure(
            out / "prediction.png",
            times,
            np.asarray(labels_true),
            preds,
            "warped_ellipse (unseen), wind 5 m/s: predicted against true v'",
            f"{how}; test episode flown by Nom-MPC, seed-0 models; piwan_jax {pw.__version__}",
        )
    table_path = out / "table1.json"
    if table_path.is_file():
        paths["prediction_rmse"] = plots.rmse_bars_figure(
            out / "prediction_rmse.png",
            json.loads(table_path.read_text()),
            f"{how}; mean ± std over the training seeds; piwan_jax {pw.__version__}",
        )
    return paths


def run(profile: str = "quick", out="runs/reproduce", *, backend: str = "mjx", log=print):
    """Run every stage of ``profile``; returns the path of ``report.md``."""
    import piwan_jax as pw
    from piwan_jax import data, evaluate, io, plots, train

    if profile not in PROFILES:
        raise ValueError(f"unknown profile {profile!r}: choose one of {', '.join(PROFILES)}")
    prof = PROFILES[profile]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    plant = pw.plant.make(backend)
    stages = []

    def stage(name, fn, config):
        log(f"[{name}] {json.dumps(config, default=str)}")
        start = time.perf_counter()
        result = fn()
        wall = time.perf_counter() - start
        stages.append({"stage": name, "wall_s": round(wall, 1), "config": config})
        log(f"[{name}] done in {wall:.0f} s")
        return result

    collect_cfg = data.CollectConfig(backend=backend, **prof.get("collect", {}))
    train_path = out / "data" / "train.npz"

    def collect():
        if train_path.is_file():
            return data.load(train_path)
        dataset = data.collect(collect_cfg, plant=plant)
        data.save(dataset, train_path)
        return dataset

    dataset = stage("collect", collect, collect_cfg.to_dict())
    ckpt = out / "checkpoints"
    variants = tuple(prof.get("variants", train.VARIANTS))
    controllers = ("nom", *variants, "dob")
    for variant in variants:
        cfg = train.TrainConfig(
            variant=variant,
            epochs=prof["epochs"],
            steps_per_epoch=prof["steps_per_epoch"],
            **prof.get("train", {}),
        )

        def fit(cfg=cfg):
            target = ckpt / cfg.variant
            if (target / "model.json").is_file():
                return
            state, history, norm = train.fit(
                cfg, dataset, seeds=prof["seeds"], workdir=out / "work" / cfg.variant
            )
            meta = {
                "seeds": len(prof["seeds"]),
                "seed_values": list(prof["seeds"]),
                "dataset": str(train_path),
                "dataset_sha256": data.digest(dataset),
                "version": pw.__version__,
                "command": f"piwan reproduce --profile {profile} --out {out}",
                "best_val_rmse": [float(v) for v in state.best_val],
                "history": history,
            }
            train.save_model(target, cfg, state.best_params, norm, meta)

        stage(f"train {variant}", fit, {**cfg.to_dict(), "seeds": list(prof["seeds"])})

    test_path = out / "data" / "test.npz"

    def table1():
        test = data.load(test_path) if test_path.is_file() else None
        if test is None:
            test = evaluate.collect_test(
                plant=plant, backend=backend, seconds=prof.get("test_seconds", 20.0)
            )
            data.save(test, test_path)
        trained = {v: train.load_model(ckpt / v) for v in variants}
        table = evaluate.prediction_table(
            test, trained, max(m.spec.window for m in trained.values())
        )
        io.write_text(out / "table1.json", json.dumps(table))
        return table

    t1 = stage("table I", table1, {"winds": evaluate.TEST_WINDS, "paper_wind": evaluate.PAPER_WIND})
    track_seconds = prof.get("track_seconds")
    grid = prof.get(
        "sweep_grid", dict(wind_x=evaluate.HEATMAP_WIND_X, wind_y=evaluate.HEATMAP_WIND_Y)
    )
    with pw.closed_loop.checkpoints_at(ckpt.resolve()):
        t2 = stage(
            "table II",
            lambda: evaluate.tracking_table(controllers, plant=plant, seconds=track_seconds),
            {"wind": evaluate.PAPER_WIND, "backend": backend, "seconds": track_seconds or 20.0},
        )
        io.write_text(out / "table2.json", json.dumps(t2))
        sweep = stage(
            "heat maps",
            lambda: evaluate.wind_sweep(
                controllers, plant=plant, seconds=prof["sweep_seconds"], **grid
            ),
            {
                "trajectories": evaluate.HEATMAP_TRAJECTORIES,
                **grid,
                "seconds": prof["sweep_seconds"] or 20.0,
            },
        )
        trained = {v: train.load_model(ckpt / v) for v in variants}
        test = data.load(test_path)
        stage(
            "figures",
            lambda: figures(
                out,
                plant=plant,
                test=test,
                trained=trained,
                seconds=track_seconds,
                how=f"piwan reproduce --profile {profile} --out {out} --backend {backend}",
            ),
            {"trajectories": FIGURE_TRAJECTORIES, "seconds": track_seconds or 20.0},
        )
    io.write_text(out / "sweep.json", json.dumps(sweep))
    plots.heatmap_figure(
        out / "heatmap.png",
        np.array([sweep["rmse"][c] for c in controllers]),
        list(controllers),
        sweep["trajectories"],
        sweep["wind_x"],
        sweep["wind_y"],
        f"piwan reproduce --profile {profile}: one {prof['sweep_seconds'] or 20.0:g} s episode "
        f"per cell, seed-0 models, {backend.upper()} plant; piwan_jax {pw.__version__}",
    )
    total = sum(s["wall_s"] for s in stages)
    lines = [
        f"# piwan reproduce --profile {profile}",
        "",
        f"piwan_jax {pw.__version__}, jax {jax.__version__}, {os.cpu_count()} CPU cores "
        f"({platform.processor() or platform.machine()}), plant {backend}; "
        f"total {total:.0f} s. Profile: `{json.dumps(prof)}`.",
        "",
        f"## Table I: prediction RMSE of v' [m/s^2], wind {t1['wind']} m/s, "
        f"mean ± std over {t1['seeds']} seeds",
        "",
        evaluate.markdown(t1),
        "",
        f"Averaged over the winds {t1['winds_averaged']}:",
        "",
        evaluate.markdown(t1, "rows_wind_average"),
        "",
        f"## Table II: tracking RMSE [m], wind {t2['wind']} m/s, over {t2['seeds']} seeds",
        "",
        evaluate.markdown(t2),
        "",
        "## Heat maps",
        "",
        "![heat maps](heatmap.png)",
        "",
        "## Figures",
        "",
        "![tracks](tracks.png)",
        "",
        "![predicted against true v'](prediction.png)",
        "",
        "![prediction RMSE](prediction_rmse.png)",
        "",
        "## Stages",
        "",
        "| stage | wall [s] | configuration |",
        "| --- | --- | --- |",
    ]
    for s in stages:
        lines.append(f"| {s['stage']} | {s['wall_s']} | `{json.dumps(s['config'], default=str)}` |")
    report = out / "report.md"
    io.write_text(report, "\n".join(lines) + "\n")
    log(f"wrote {report}")
    return report


__all__ = ["PROFILES", "run"]
