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
}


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

    collect_cfg = data.CollectConfig(backend=backend)
    train_path = out / "data" / "train.npz"

    def collect():
        if train_path.is_file():
            return data.load(train_path)
        dataset = data.collect(collect_cfg, plant=plant)
        data.save(dataset, train_path)
        return dataset

    dataset = stage("collect", collect, collect_cfg.to_dict())
    ckpt = out / "checkpoints"
    for variant in train.VARIANTS:
        cfg = train.TrainConfig(
            variant=variant, epochs=prof["epochs"], steps_per_epoch=prof["steps_per_epoch"]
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
            test = evaluate.collect_test(plant=plant, backend=backend)
            data.save(test, test_path)
        trained = {v: train.load_model(ckpt / v) for v in train.VARIANTS}
        table = evaluate.prediction_table(
            test, trained, max(m.spec.window for m in trained.values())
        )
        io.write_text(out / "table1.json", json.dumps(table))
        return table

    t1 = stage("table I", table1, {"winds": evaluate.TEST_WINDS, "paper_wind": evaluate.PAPER_WIND})
    with pw.closed_loop.checkpoints_at(ckpt.resolve()):
        t2 = stage(
            "table II",
            lambda: evaluate.tracking_table(plant=plant),
            {"wind": evaluate.PAPER_WIND, "backend": backend},
        )
        io.write_text(out / "table2.json", json.dumps(t2))
        sweep = stage(
            "heat maps",
            lambda: evaluate.wind_sweep(plant=plant, seconds=prof["sweep_seconds"]),
            {
                "trajectories": evaluate.HEATMAP_TRAJECTORIES,
                "wind_x": evaluate.HEATMAP_WIND_X,
                "wind_y": evaluate.HEATMAP_WIND_Y,
                "seconds": prof["sweep_seconds"] or 20.0,
            },
        )
    io.write_text(out / "sweep.json", json.dumps(sweep))
    controllers = list(sweep["rmse"])
    plots.heatmap_figure(
        out / "heatmap.png",
        np.array([sweep["rmse"][c] for c in controllers]),
        controllers,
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
