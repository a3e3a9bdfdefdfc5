"""Learn the estimators' own parameters through the closed loop, fairly, and ship them.

    python experiments/tune_adaptation.py --json --write

For each controller (``pi-wan-adaptive``: Λ, β on the model's change along the horizon and
the low-pass bandwidth of its adaptation; ``pi-wan-horizon``: Λ and β; ``dob``: Λ and the
weights of its window) runs ``piwan_jax.learn.tuning.tune`` from the untuned defaults under the
sensing profile (``mocap``) on windows of the five training trajectories in the training
winds only, on the same batches for every controller, then flies full episodes of the
training trajectories in three training-grid winds before and after (the same sensing
seeds). ``physics-dob`` (Λ and its filter's noises) first gets the observer's window by
the grid the DOB's was chosen by (N_T 1, 2, 3, 5, 10 on the same cells), and is tuned per
sensing profile (``--sensing``). The MPC weights are the paper's for all. ``--write``
stores the learned values with this command in the PI-WAN model directory's
``adaptation.json`` (the derived controllers; one file for every sensing profile, learned
with the model the profile flies) and in
``checkpoints/dob.json`` (the observer), and physics-dob's under its profile in
``checkpoints/physics-dob.json``, which ``controllers.make_estimator`` reads.
Prints one JSON object per run (``--json``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import sys
import time

import jax

import piwan_jax as pw
from piwan_jax.base import defaults
from piwan_jax.control import controllers, layout, registry, settings_files
from piwan_jax.estimators import identify
from piwan_jax.learn import tuning
from piwan_jax.model import trajectories

LEARN = {"pi-wan-adaptive": ("gain", "adapt"), "pi-wan-horizon": ("gain", "adapt"),
         "dob": ("gain", "window"), "physics-dob": ("gain", "adapt")}  # fmt: skip
# what make_estimator reads ("filter": physics-dob's noises)
KEYS = {"gain", "window_weights", "horizon_gain", "bandwidth", "filter"}
WINDOW_GRID = (1, 2, 3, 5, 10)  # the observer's N_T, as the DOB's was chosen
EVAL_WINDS = ((2.0, -3.0), (4.0, 0.0), (6.0, 3.0))  # on the training grid


def _sidecar(name: str, models_dir) -> str:
    if name == "physics-dob":
        return str(settings_files.physics_file(models_dir))
    if name == "dob":  # the root's own file, which the registry reads before the shipped one
        return str(layout.checkpoint_root(models_dir) / defaults.OBSERVER_FILE)
    return str(settings_files.adaptation_file(registry.entry(name).model, models_dir))


def _write(path: str, name: str, entry: dict) -> None:
    """Merge ``entry`` for ``name`` into the sidecar at ``path`` (atomic)."""
    settings_files.write_controller(path, name, entry)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--controllers", default=",".join(LEARN))
    parser.add_argument("--steps", type=int, default=30, help="gradient steps")
    parser.add_argument("--batch", type=int, default=8, help="episodes per step")
    parser.add_argument("--window-seconds", type=float, default=3.0)
    parser.add_argument("--learning-rate", type=float, default=0.05)
    parser.add_argument("--sensing", choices=defaults.SENSING_PROFILES, default="mocap")
    parser.add_argument("--backend", choices=defaults.PLANT_BACKENDS, default="jax")
    parser.add_argument("--eval-seconds", type=float, default=None, help="default: 20 s")
    parser.add_argument("--trajectories", default=",".join(trajectories.TRAINING))
    parser.add_argument("--models", default=None, help="model directory root")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--dob-window",
        type=int,
        default=2,
        help="the observer's N_T (a grid on the training trajectories under mocap: 1, 2, 3, "
        "5, 10 -> 0.136, 0.036, 0.037, 0.039, 0.047 m)",
    )
    parser.add_argument("--write", action="store_true", help="ship the learned values")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    names = [c for c in args.controllers.split(",") if c]
    unknown = [c for c in names if c not in LEARN]
    if unknown:
        parser.error(f"--controllers takes {', '.join(LEARN)}; got {', '.join(unknown)}")
    trajs = tuple(t for t in args.trajectories.split(",") if t)
    if not set(trajs) <= set(trajectories.TRAINING):
        parser.error("--trajectories must be training trajectories (the rest are for reporting)")
    plant = pw.plant.make(args.backend)
    mpc = pw.control.mpc_controller.default_mpc(plant)
    cells = [(n, w) for n in trajs for w in EVAL_WINDS]
    command = "python experiments/tune_adaptation.py " + shlex.join(
        sys.argv[1:] if argv is None else list(argv)
    )
    results = {}
    for name in names:
        learn = LEARN[name]
        cfg = tuning.TuneConfig(
            steps=args.steps, batch=args.batch, window_seconds=args.window_seconds,
            learning_rate=args.learning_rate, learn_weights=False,
            learn_gain="gain" in learn, learn_window="window" in learn,
            learn_adapt="adapt" in learn, trajectories=trajs, seed=args.seed,
            sensing=args.sensing,
        )  # fmt: skip
        # the model this sensing profile flies (checkpoints/<profile>/ where trained there)
        window = {"n_t": args.dob_window} if name == "dob" else {}
        grid = {}
        if name == "physics-dob":  # its observer's window: the DOB's grid, under this profile
            for n_t in WINDOW_GRID:
                trial = controllers.make_estimator(
                    name, models_dir=args.models, profile=args.sensing, tuned={"n_t": n_t}
                )
                grid[n_t] = float(
                    tuning.flown_rmse(
                        name, None, cells, plant=plant, mpc=mpc, estimator=trial,
                        seconds=args.eval_seconds, sensing=args.sensing,
                        sensing_seeds=[0] * len(cells),
                    ).mean()
                )  # fmt: skip
            window = {"n_t": min(grid, key=grid.get)}
        spec = controllers.resolve(
            name, models_dir=args.models, sensing=args.sensing, tuned=dict(window), weights="paper"
        )
        est = spec.estimator()
        start = time.perf_counter()
        params, history = tuning.tune(
            name, cfg, plant=plant, mpc=mpc, estimator=est, progress=not args.json
        )
        tune_s = time.perf_counter() - start

        def rmse(p, name=name, est=est):
            values = tuning.flown_rmse(
                name, p, cells, plant=plant, mpc=mpc, estimator=est,
                seconds=args.eval_seconds, sensing=args.sensing, sensing_seeds=[0] * len(cells),
            )  # fmt: skip
            return float(values.mean())

        before, after = rmse(None), rmse(params)
        learned = {k: v for k, v in tuning.describe(params).items() if k in KEYS}
        if "window" not in learn:
            learned.pop("window_weights", None)
        learned.update(window)
        out = {
            "controller": name,
            "learned": learned,
            "rmse_training_before": before,
            "rmse_training_after": after,
            "kept": "learned" if after <= before else "defaults",
            "eval_cells": [[n, list(w)] for n, w in cells],
            "config": cfg.to_dict(),
            "loss_first_last_m2": [history[0]["loss_m2"], history[-1]["loss_m2"]]
            if history
            else [],
            "tune_wall_s": round(tune_s, 1),
            **({"window_grid_rmse": grid} if grid else {}),
            "machine": f"{platform.machine()}, {os.cpu_count()} cores, jax {jax.__version__}",
            "spec": spec.record(),
        }
        if args.write:
            # The learned values ship only where they fly the training cells no worse.
            entry = {
                "params": learned if after <= before else dict(window),
                "command": command,
                "rmse_training_before_after": [before, after],
                "config": cfg.to_dict(),
                "spec": spec.record(),
            }
            if grid:
                entry["window_grid_rmse"] = {str(k): v for k, v in grid.items()}
            if name == "physics-dob":  # one entry per sensing profile, beside the coefficients
                identify.write(_sidecar(name, args.models), profile=args.sensing, entry=entry)
            else:
                _write(_sidecar(name, args.models), name, entry)
            out["written"] = _sidecar(name, args.models)
        results[name] = out
        if args.json:
            print(json.dumps(out), flush=True)
        else:
            print(f"{name}: training {before:.4f} -> {after:.4f} m; {json.dumps(learned)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
