"""``piwan reproduce``: the paper's pipeline end to end, into one report.

Stages: collect the training set, train the four variants, Table I, Table II, the wind-sweep
heat maps; everything is written under ``out`` (``data/``, ``checkpoints/``, ``*.json``,
``*.md``, ``heatmap.png``) and summarised in ``report.md`` with the exact configuration and
wall time of each stage. A stage whose output already exists is reused, so an interrupted run
picks up where it stopped (training itself resumes from its last epoch).
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import time
from pathlib import Path

import jax
import numpy as np

from piwan_jax.base import defaults
from piwan_jax.base import io as io_lib
from piwan_jax.control import mpc_controller
from piwan_jax.control.config import spelled
from piwan_jax.evaluation import plots, prediction
from piwan_jax.evaluation import tracking as evaluate
from piwan_jax.learn import collect, train
from piwan_jax.learn import dataset as data_lib
from piwan_jax.loop import closed_loop
from piwan_jax.model import checkpoint
from piwan_jax.model import wind as wind_lib
from piwan_jax.sim import plant as plant_lib
from piwan_jax.sim import sensing as sensing_lib

VERSION = defaults.VERSION

PROFILES = {
    # About 10 minutes on a 2-core CPU from a fresh clone (compilation included).
    "quick": dict(seeds=(0, 1), epochs=8, steps_per_epoch=100, sweep_seconds=10.0),
    # The shipped checkpoints' protocol, with the paper's wind-free MPC reference.
    # The shipped checkpoints' protocol.
    "paper": dict(
        seeds=(0, 1, 2), epochs=20, steps_per_epoch=150, sweep_seconds=None, reference="paper"
    ),
    # A smoke check of every stage in about a minute (the test suite runs it): tiny data,
    # tiny models, sub-second episodes. Its numbers mean nothing.
    # Every closed loop here is 7 or 3 episodes of 1 s, so the few graphs compile once.
    "tiny": dict(
        seeds=(0,),
        epochs=1,
        steps_per_epoch=5,
        variants=("pi-wan",),
        # a smoke check: the paper's controllers and the oracle (the derived ones have
        # their own tests, and two more compiled loops would double its time)
        derived=False,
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


FIGURE_TRAJECTORIES = defaults.HEATMAP_TRAJECTORIES


def figures(
    out,
    *,
    plant,
    test,
    trained: dict,
    seconds=None,
    how: str = "",
    models_dir=None,
    reference: str = defaults.DEFAULT_REFERENCE,
    sensing=defaults.DEFAULT_SENSING,
    actuator_model: bool = False,
    weights: str = "paper",
):
    """The paper's figures into ``out``: ``tracks.png`` (3-D tracks and projections of
    Nom-MPC against PI-WAN-MPC on spiral, warped_ellipse and lemniscate_e at 5 m/s),
    ``prediction.png`` (predicted against true v' on warped_ellipse at 5 m/s, every
    variant's seed-0 model) and ``prediction_rmse.png`` (Table I as bars, from
    ``out/table1.json``). Named controllers resolve to the models under ``models_dir``
    (``layout.checkpoint_root``), flying ``reference`` MPC references; ``how`` is
    prepended to every caption."""
    out = Path(out)
    wind = wind_lib.constant(*defaults.PAPER_WIND)
    flight = dict(
        plant=plant, seconds=seconds, models_dir=models_dir, reference=reference,
        actuator_model=spelled(actuator_model), sensing=sensing, weights=weights,
    )  # fmt: skip
    runs = {
        c: closed_loop.track_many(c, list(FIGURE_TRAJECTORIES), [wind] * 3, **flight)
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
        f"Nom-MPC against PI-WAN-MPC, wind {list(defaults.PAPER_WIND)} m/s",
        f"{how}; {plant.backend.upper()} plant, PI-WAN seed 0, {reference} references; "
        f"piwan_jax {VERSION}",
    )
    names = np.asarray(test.names)
    wind_x = np.asarray(test.episode_wind)[:, 0]
    picks = np.flatnonzero((names == "warped_ellipse") & np.isclose(wind_x, defaults.PAPER_WIND[0]))
    if picks.size:
        episode = test.select([int(picks[0])])
        window = max(m.spec.window for m in trained.values())
        wins, labels_true, nom, _ = data_lib.all_windows(episode, window)
        preds = {"nominal": np.asarray(nom)}
        for variant, model in trained.items():
            preds[variant] = np.asarray(model.predict(wins[:, -model.spec.window :], seed=0))
        times = episode.control_dt * np.arange(window - 1, episode.steps)
        paths["prediction"] = plots.prediction_figure(
            out / "prediction.png",
            times,
            np.asarray(labels_true),
            preds,
            "warped_ellipse (unseen), wind 5 m/s: predicted against true v'",
            f"{how}; test episode flown by Nom-MPC, seed-0 models; piwan_jax {VERSION}",
        )
    table_path = out / "table1.json"
    if table_path.is_file():
        paths["prediction_rmse"] = plots.rmse_bars_figure(
            out / "prediction_rmse.png",
            json.loads(table_path.read_text()),
            f"{how}; mean ± std over the training seeds; piwan_jax {VERSION}",
        )
    return paths


@dataclasses.dataclass
class _Run:
    """One ``reproduce`` run: where it writes, what it flies, and the stages done so far."""

    profile: str
    prof: dict
    out: Path
    backend: str
    plant: plant_lib.Plant
    log: object
    reference: str = defaults.DEFAULT_REFERENCE
    sensing: sensing_lib.Sensing = sensing_lib.PROFILES[defaults.DEFAULT_SENSING]
    sensing_seeds: tuple[int, ...] = (0,)
    stages: list = dataclasses.field(default_factory=list)
    actuator_model: bool = False  # every MPC predicts through the actuators
    # the paper's MPC weights, as the paper sets its tables up (tuned ones: weights.json)
    weights: str = "paper"

    @property
    def ckpt(self) -> Path:
        return self.out / "checkpoints"

    def model_dir(self, variant: str) -> Path:
        """Where a variant trained on this run's data goes: the first level of the registry's
        lookup rule for this run's sensing profile, aerodynamics and rate loop
        (``layout.model_path``: ``checkpoints[/<aero>][/pid][/<profile>]/<variant>``)."""
        from piwan_jax.control import layout

        return layout.model_path(
            self.ckpt, variant, self.sensing.profile, **layout.plant_keys(self.plant.params)
        )

    def provenance(self, dataset: data_lib.Dataset) -> dict:
        """What this run's files record of the training data and of the command."""
        command = f"piwan reproduce --profile {self.profile} --out {self.out}"
        return data_lib.provenance(dataset, self.out / "data" / "train.npz", command)

    @property
    def variants(self) -> tuple[str, ...]:
        return tuple(self.prof.get("variants", train.VARIANTS))

    @property
    def controllers(self) -> tuple[str, ...]:
        derived = ()
        if self.prof.get("derived", True):
            derived = tuple(d for d, base in defaults.DERIVED.items() if base in self.variants)
        physics = ("physics-dob", defaults.PHYSICS_VARIANT) if derived else ("physics-dob",)
        return ("nom", *self.variants, *derived, "dob", *physics, "oracle")

    @property
    def how(self) -> str:
        return (
            f"piwan reproduce --profile {self.profile} --out {self.out} --backend {self.backend}"
            f" --reference {self.reference}"
            + (" --actuator-model" if self.actuator_model else "")
            + (f" --aero {self.aero}" if self.aero != "basic" else "")
            + (
                f" --rate-loop {self.rate_loop}"
                if self.rate_loop != defaults.DEFAULT_RATE_LOOP
                else ""
            )
            + f" --sensing {self.sensing.profile}"
            + (f" --sensing-set {self.sensing_set}" if self.sensing_set else "")
            + f" --sensing-seeds {','.join(map(str, self.sensing_seeds))}"
        )

    @property
    def aero(self) -> str:
        return self.plant.params.aero

    @property
    def rate_loop(self) -> str:
        return self.plant.params.rate_loop

    @property
    def sensing_set(self) -> str:
        return sensing_lib.overrides_of(self.sensing)

    @property
    def sensing_kw(self) -> dict:
        return dict(sensing=self.sensing.profile, sensing_set=self.sensing_set)

    def stage(self, name, fn, config):
        """Run one stage, logging its configuration and wall time into the report."""
        self.log(f"[{name}] {json.dumps(config, default=str)}")
        start = time.perf_counter()
        result = fn()
        wall = time.perf_counter() - start
        self.stages.append({"stage": name, "wall_s": round(wall, 1), "config": config})
        self.log(f"[{name}] done in {wall:.0f} s")
        return result


def _collect_stage(run: _Run) -> data_lib.Dataset:
    cfg = collect.CollectConfig(
        backend=run.backend,
        aero=run.aero,
        rate_loop=run.rate_loop,
        **run.prof.get("collect", {}),
        **run.sensing_kw,
    )
    path = run.out / "data" / "train.npz"

    def fn():
        if path.is_file():
            return data_lib.load(path)
        dataset = collect.collect(cfg, plant=run.plant)
        data_lib.save(dataset, path)
        return dataset

    return run.stage("collect", fn, cfg.to_dict())


def _train_stage(run: _Run, dataset: data_lib.Dataset, variant: str) -> None:
    prof = run.prof
    cfg = train.TrainConfig(
        variant=variant,
        epochs=prof["epochs"],
        steps_per_epoch=prof["steps_per_epoch"],
        **prof.get("train", {}),
    )

    def fn():
        target = run.model_dir(cfg.variant)
        if (target / "model.json").is_file():
            return
        state, history, norm = train.fit(
            cfg, dataset, seeds=prof["seeds"], workdir=run.out / "work" / cfg.variant
        )
        meta = {
            "seeds": len(prof["seeds"]),
            "seed_values": list(prof["seeds"]),
            **run.provenance(dataset),
            "best_val_rmse": [float(v) for v in state.best_val],
            "history": history,
        }
        train.save_model(target, cfg, state.best_params, norm, meta)

    run.stage(f"train {variant}", fn, {**cfg.to_dict(), "seeds": list(prof["seeds"])})


def _identify_stage(run: _Run, dataset: data_lib.Dataset) -> None:
    """physics-dob's coefficients fitted to this run's training data, into the run's
    checkpoint root; the filter settings tuned per sensing profile are the shipped ones (as
    DOB-MPC flies the shipped ``dob.json``)."""
    from piwan_jax.control import layout
    from piwan_jax.estimators import identify

    target = run.ckpt / identify.FILE

    def fn():
        if target.is_file() and identify.read(target).get("identified"):
            return
        entry = identify.report(identify.identify(dataset), dataset)
        entry.update(identify.provenance(run.provenance(dataset)))
        shipped = identify.read(layout.shipped_root() / identify.FILE)
        for profile, tuned in shipped.get("profiles", {}).items():
            identify.write(target, profile=profile, entry=tuned)
        identify.write(target, identified=entry)

    run.stage("identify physics-dob", fn, {"dataset": str(run.out / "data" / "train.npz")})


def _remainder_stage(run: _Run, dataset: data_lib.Dataset) -> None:
    """pi-wan-physics' remainder, learned on this run's training data against the
    coefficients the identify stage fitted to it (the paper profile: the shipped model's
    protocol; the others: their epochs)."""
    from piwan_jax.control import controllers
    from piwan_jax.estimators import identify
    from piwan_jax.estimators import remainder as remainder_lib
    from piwan_jax.learn import train_remainder

    target = run.model_dir(defaults.PHYSICS_VARIANT)
    if run.profile == "paper":
        cfg = train_remainder.RemainderConfig()
    else:
        cfg = train_remainder.RemainderConfig(
            epochs=run.prof["epochs"], steps_per_epoch=run.prof["steps_per_epoch"]
        )

    def fn():
        if (target / remainder_lib.FILE).is_file():
            return
        prior, prior_file = controllers.identified_prior(run.ckpt / identify.FILE)
        model, report = train_remainder.fit(dataset, prior, cfg)
        meta = {**run.provenance(dataset), "prior_file": str(prior_file), "report": report}
        remainder_lib.save(target, model, prior, meta)

    run.stage(f"train {defaults.PHYSICS_VARIANT}", fn, cfg.describe())


def _test_data(run: _Run) -> data_lib.Dataset:
    path = run.out / "data" / "test.npz"
    if path.is_file():
        return data_lib.load(path)
    test = collect.collect_test(
        plant=run.plant, backend=run.backend, seconds=run.prof.get("test_seconds", 20.0),
        aero=run.aero, **run.sensing_kw,
    )  # fmt: skip
    data_lib.save(test, path)
    return test


def _trained(run: _Run) -> dict:
    return {v: checkpoint.load_model(run.model_dir(v)) for v in run.variants}


def _table1_stage(run: _Run) -> dict:
    def fn():
        test, trained = _test_data(run), _trained(run)
        window = max(m.spec.window for m in trained.values())
        online = prediction.online_estimators(trained, models_dir=run.ckpt)
        table = prediction.prediction_table(test, trained, window, online)
        io_lib.write_text(run.out / "table1.json", json.dumps(table))
        return table

    config = {"winds": defaults.TEST_WINDS, "paper_wind": defaults.PAPER_WIND}
    return run.stage("table I", fn, config)


def _table2_stage(run: _Run) -> dict:
    seconds = run.prof.get("track_seconds")

    def fn():
        table = evaluate.tracking_table(
            run.controllers, plant=run.plant, seconds=seconds, models_dir=run.ckpt.resolve(),
            reference=run.reference, actuator_model=spelled(run.actuator_model),
            sensing=run.sensing,
            weights=run.weights,
            sensing_seeds=run.sensing_seeds,
        )  # fmt: skip
        io_lib.write_text(run.out / "table2.json", json.dumps(table))
        return table

    config = {
        "wind": defaults.PAPER_WIND, "backend": run.backend, "seconds": seconds or 20.0,
        "reference": run.reference,
        "actuator_model": run.actuator_model,
    }  # fmt: skip
    return run.stage("table II", fn, config)


def _heatmap_stage(run: _Run) -> dict:
    prof = run.prof
    grid = prof.get(
        "sweep_grid", dict(wind_x=defaults.HEATMAP_WIND_X, wind_y=defaults.HEATMAP_WIND_Y)
    )
    seconds = prof["sweep_seconds"]

    def fn():
        sweep = evaluate.wind_sweep(
            run.controllers, plant=run.plant, seconds=seconds, models_dir=run.ckpt.resolve(),
            reference=run.reference, actuator_model=spelled(run.actuator_model),
            sensing=run.sensing,
            weights=run.weights,
            sensing_seed=run.sensing_seeds[0],
            **grid,
        )  # fmt: skip
        io_lib.write_text(run.out / "sweep.json", json.dumps(sweep))
        plots.heatmap_figure(
            run.out / "heatmap.png",
            np.array([sweep["rmse"][c] for c in run.controllers]),
            list(run.controllers),
            sweep["trajectories"],
            sweep["wind_x"],
            sweep["wind_y"],
            f"piwan reproduce --profile {run.profile}: one {seconds or 20.0:g} s episode "
            f"per cell, seed-0 models, {run.backend.upper()} plant, {run.reference} "
            f"references, {run.sensing.profile} sensing; piwan_jax {VERSION}",
        )
        return sweep

    config = {
        "trajectories": defaults.HEATMAP_TRAJECTORIES, **grid, "seconds": seconds or 20.0,
        "reference": run.reference,
        "actuator_model": run.actuator_model,
    }  # fmt: skip
    return run.stage("heat maps", fn, config)


def _figures_stage(run: _Run) -> None:
    seconds = run.prof.get("track_seconds")

    def fn():
        return figures(
            run.out, plant=run.plant, test=_test_data(run), trained=_trained(run),
            seconds=seconds, how=run.how, models_dir=run.ckpt.resolve(),
            reference=run.reference, actuator_model=spelled(run.actuator_model),
            sensing=run.sensing,
            weights=run.weights,
        )  # fmt: skip

    config = {
        "trajectories": FIGURE_TRAJECTORIES, "seconds": seconds or 20.0,
        "reference": run.reference, "actuator_model": run.actuator_model,
    }  # fmt: skip
    run.stage("figures", fn, config)


def _report(run: _Run, t1: dict, t2: dict) -> Path:
    total = sum(s["wall_s"] for s in run.stages)
    lines = [
        f"# piwan reproduce --profile {run.profile}",
        "",
        f"piwan_jax {VERSION}, jax {jax.__version__}, {os.cpu_count()} CPU cores "
        f"({platform.processor() or platform.machine()}), plant {run.backend}; "
        f"total {total:.0f} s. Profile: `{json.dumps(run.prof)}`.",
        "",
        f"## Table I: prediction RMSE of v' [m/s^2], wind {t1['wind']} m/s, "
        f"mean ± std over {t1['seeds']} seeds",
        "",
        prediction.markdown(t1),
        "",
        f"Averaged over the winds {t1['winds_averaged']}:",
        "",
        prediction.markdown(t1, "rows_wind_average"),
        "",
        f"## Table II: tracking RMSE [m], wind {t2['wind']} m/s, over {t2['seeds']} runs "
        f"(model seeds x sensing seeds), {t2['reference']} references, "
        f"{t2['sensing']['profile']} sensing",
        "",
        prediction.markdown(t2),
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
    for s in run.stages:
        lines.append(f"| {s['stage']} | {s['wall_s']} | `{json.dumps(s['config'], default=str)}` |")
    report = run.out / "report.md"
    io_lib.write_text(report, "\n".join(lines) + "\n")
    run.log(f"wrote {report}")
    return report


def run(
    profile: str = "quick",
    out="runs/reproduce",
    *,
    backend: str = "mjx",
    log=print,
    reference: str | None = None,
    sensing=defaults.DEFAULT_SENSING,
    sensing_seeds=(0,),
    actuator_model: bool = False,
    aero: str = "basic",
    rate_loop: str = defaults.DEFAULT_RATE_LOOP,
):
    """Run every stage of ``profile``; returns the path of ``report.md``. ``reference`` is the
    MPC's reference of every closed loop (default: the profile's, ``paper`` for the paper
    profile, else ``aware``); ``actuator_model``: every MPC predicts through the actuators
    (``dynamics.ActuatedDynamics``); ``aero`` and ``rate_loop``: the plant's aerodynamics
    and body-rate loop (``plant.make``)."""
    if profile not in PROFILES:
        raise ValueError(f"unknown profile {profile!r}: choose one of {', '.join(PROFILES)}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    prof = PROFILES[profile]
    reference = reference or prof.get("reference", defaults.DEFAULT_REFERENCE)
    mpc_controller.check_reference(reference)
    sensing = sensing_lib.resolve(sensing)
    sensing_seeds = tuple(closed_loop.check_seed(s) for s in sensing_seeds)
    job = _Run(
        profile, prof, out, backend, plant_lib.make(backend, aero=aero, rate_loop=rate_loop),
        log, reference, sensing, sensing_seeds, actuator_model=bool(actuator_model),
    )  # fmt: skip
    dataset = _collect_stage(job)
    for variant in job.variants:
        _train_stage(job, dataset, variant)
    _identify_stage(job, dataset)
    _remainder_stage(job, dataset)
    t1 = _table1_stage(job)
    t2 = _table2_stage(job)
    _heatmap_stage(job)
    _figures_stage(job)
    return _report(job, t1, t2)


__all__ = ["PROFILES", "figures", "run"]
