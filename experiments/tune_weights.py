"""Tune the MPC weights through the loop per controller family, with the actuator model off
and on, and ship them with each controller's better setting.

    python experiments/tune_weights.py --json --write

For each family of ``registry.term_of`` (``held``: the estimate held or staged over the
horizon, tuned on DOB-MPC; ``physics``: the drag law, tuned on physics-dob; ``oracle``: the
plant's law) and each setting of the actuator model, runs ``piwan_jax.learn.tuning.tune``
on ``Q`` and ``R`` (log scales on the paper's, ``learn_weights`` only: every estimator keeps
its own shipped settings) from the paper's weights, on windows of the five training
trajectories in the training winds under the sensing profile (``mocap``) on the default
plant (the PID rate loop), then flies full episodes of the training trajectories in three
training-grid winds with the paper's and the learned weights (the same sensing seeds). The
learned weights are kept only where they fly those cells no worse.

Then each controller of ``--compare`` flies the same cells with its family's kept weights,
the actuator model off and on, on each plant law of ``--compare-aero`` (the weights are the
basic plant's for both): its better setting per law is recorded (what ``--actuator-model
best`` and ``controllers.resolve`` read), and whether every controller is no worse
with the model on. ``--write`` stores all of it, with this command, in the checkpoint
root's ``weights.json`` (atomic), which ``controllers.mpc_controller(weights="tuned")``
reads. Prints one JSON object (``--json``). The shipped ``weights.json`` is
``search_weights.py``'s (the global search read for robustness); ``--write`` here replaces
it with the local tuning's, the weights of before (docs/history.md).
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
import jax.numpy as jnp
import numpy as np

import piwan_jax as pw
from piwan_jax.base import defaults, io
from piwan_jax.control import controllers, layout, registry, settings_files
from piwan_jax.learn import tuning
from piwan_jax.model import trajectories

FAMILIES = {"held": "dob", "physics": "physics-dob", "oracle": "oracle"}  # tuned on
COMPARE = ("nom", "dob", "physics-dob", "pi-wan-physics", "pi-wan-adaptive", "oracle")
EVAL_WINDS = ((2.0, -3.0), (4.0, 0.0), (6.0, 3.0))  # on the training grid
SETTINGS = {"off": False, "on": True}


def _params_with(est, scales) -> tuning.LoopParams:
    """The hand-set loop of ``est`` flying the weights ``scales`` (``(q, r)`` or ``None``)."""
    params = tuning.hand_set(est)
    if scales is None:
        return params
    q, r = scales
    return params.replace(log_q=jnp.log(jnp.asarray(q)), log_r=jnp.log(jnp.asarray(r)))


def tables(record: dict) -> dict:
    """The docs' two tables of a ``weights.json``-shaped record: the weights per family and
    setting (``columns``/``rows``) and each controller's flights off and on
    (``actuator``)."""
    weights = {
        "columns": ["family (tuned on)", "actuator model", "Q scale x, y, z / vel", "R scale "
                    "T, wx, wy, wz", "training cells, paper -> learned [m]", "flies"],
        "rows": [],
    }  # fmt: skip
    for family, entries in record.get("families", {}).items():
        for setting in ("off", "on"):
            if setting not in entries:
                continue
            e = entries[setting]
            q, r = e["learned"]["q_scale"], e["learned"]["r_scale"]
            before, after = e["rmse_training_paper_learned"]
            weights["rows"].append([
                f"{family} ({e['tuned_on']})", setting,
                f"{q[0]:.2f}, {q[1]:.2f}, {q[2]:.2f} / {q[7]:.2f}, {q[8]:.2f}, {q[9]:.2f}",
                ", ".join(f"{v:.2f}" for v in r), f"{before:.4f} -> {after:.4f}",
                "learned" if e["kept"] == "learned" else "paper's",
            ])  # fmt: skip
    actuator = {
        "columns": ["aero", "controller", "off [m]", "on [m]", "better"],
        "rows": [
            [aero, name, f"{row['off']:.4f}", f"{row['on']:.4f}", row["best"]]
            for aero, rows in record.get("actuator_model", {}).items()
            for name, row in rows.items()
        ],
    }
    return {**weights, "actuator": actuator}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--families", default=",".join(FAMILIES))
    parser.add_argument("--settings", default="off,on", help="actuator model: off, on")
    parser.add_argument("--compare", default=",".join(COMPARE))
    parser.add_argument(
        "--compare-aero", default="basic,full",
        help="the plant laws whose training cells choose each controller's actuator setting",
    )  # fmt: skip
    parser.add_argument("--steps", type=int, default=30, help="gradient steps")
    parser.add_argument("--batch", type=int, default=8, help="episodes per step")
    parser.add_argument("--window-seconds", type=float, default=3.0)
    parser.add_argument("--learning-rate", type=float, default=0.05)
    parser.add_argument("--sensing", choices=defaults.SENSING_PROFILES, default="mocap")
    parser.add_argument("--backend", choices=defaults.PLANT_BACKENDS, default="jax")
    parser.add_argument(
        "--rate-loop", choices=pw.model.vehicle.RATE_LOOPS, default=defaults.DEFAULT_RATE_LOOP
    )
    parser.add_argument("--eval-seconds", type=float, default=None, help="default: 20 s")
    parser.add_argument("--trajectories", default=",".join(trajectories.TRAINING))
    parser.add_argument("--models", default=None, help="checkpoint root (read and written)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--write", action="store_true", help="ship weights.json")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    families = [f for f in args.families.split(",") if f]
    settings = [s for s in args.settings.split(",") if s]
    compare = [c for c in args.compare.split(",") if c]
    compare_aero = [a for a in args.compare_aero.split(",") if a]
    if not set(compare_aero) <= set(pw.model.vehicle.AERO):
        parser.error(f"--compare-aero takes {', '.join(pw.model.vehicle.AERO)}")
    if not set(families) <= set(FAMILIES):
        parser.error(f"--families takes {', '.join(FAMILIES)}")
    if not set(settings) <= set(SETTINGS):
        parser.error("--settings takes off, on")
    for name in compare:
        registry.check(name)
    trajs = tuple(t for t in args.trajectories.split(",") if t)
    if not set(trajs) <= set(trajectories.TRAINING):
        parser.error("--trajectories must be training trajectories (the rest are for reporting)")
    plant = pw.plant.make(args.backend, rate_loop=args.rate_loop)
    mpc = pw.control.mpc_controller.default_mpc(plant)
    cells = [(n, w) for n in trajs for w in EVAL_WINDS]
    keys = layout.plant_keys(plant.params)
    command = "python experiments/tune_weights.py " + shlex.join(
        sys.argv[1:] if argv is None else list(argv)
    )
    machine = f"{platform.machine()}, {os.cpu_count()} cores, jax {jax.__version__}"
    start_all = time.perf_counter()

    def rmse(name, scales, actuator_model, on=plant) -> np.ndarray:
        est = controllers.make_estimator(
            name, models_dir=args.models, profile=args.sensing, **layout.plant_keys(on.params)
        )
        return tuning.flown_rmse(
            name, _params_with(est, scales), cells, plant=on, mpc=mpc, estimator=est,
            seconds=args.eval_seconds, sensing=args.sensing, sensing_seeds=[0] * len(cells),
            actuator_model=actuator_model,
        )  # fmt: skip

    path = settings_files.weights_file(args.models)
    record = {"format": 1, "families": {}, "actuator_model": {}}
    if path.is_file():
        record.update(json.loads(path.read_text()))
    out = {"command": command, "machine": machine, "families": {}, "actuator_model": {}}
    for family in families:
        name = FAMILIES[family]
        for setting in settings:
            am = SETTINGS[setting]
            cfg = tuning.TuneConfig(
                steps=args.steps, batch=args.batch, window_seconds=args.window_seconds,
                learning_rate=args.learning_rate, learn_weights=True, learn_gain=False,
                trajectories=trajs, seed=args.seed, sensing=args.sensing, actuator_model=am,
            )  # fmt: skip
            est = controllers.make_estimator(
                name, models_dir=args.models, profile=args.sensing, **keys
            )
            t0 = time.perf_counter()
            params, history = tuning.tune(
                name, cfg, plant=plant, mpc=mpc, estimator=est, progress=not args.json
            )
            tune_s = time.perf_counter() - t0
            learned = tuning.describe(params)
            scales = (learned["q_scale"], learned["r_scale"])
            before = float(rmse(name, None, am).mean())
            after = float(rmse(name, scales, am).mean())
            kept = after <= before
            entry = {
                "tuned_on": name,
                "params": {"q_scale": learned["q_scale"], "r_scale": learned["r_scale"]}
                if kept
                else {"q_scale": [1.0] * 10, "r_scale": [1.0] * 4},
                "learned": {"q_scale": learned["q_scale"], "r_scale": learned["r_scale"]},
                "kept": "learned" if kept else "paper",
                "rmse_training_paper_learned": [before, after],
                "loss_first_last_m2": [history[0]["loss_m2"], history[-1]["loss_m2"]]
                if history
                else [],
                "tune_wall_s": round(tune_s, 1),
                "config": cfg.to_dict(),
                "command": command,
            }
            out["families"].setdefault(family, {})[setting] = entry
            record["families"].setdefault(family, {})[setting] = entry
            if not args.json:
                print(f"{family} ({name}) actuator model {setting}: {before:.4f} -> "
                      f"{after:.4f} m, kept {entry['kept']}", flush=True)  # fmt: skip

    def family_scales(name, setting):
        entry = record["families"].get(registry.term_of(name), {}).get(setting)
        return None if entry is None else (entry["params"]["q_scale"], entry["params"]["r_scale"])

    # the actuator model's better setting per plant law (the weights are the basic plant's)
    for aero in compare_aero:
        on = pw.plant.make(args.backend, aero=aero, rate_loop=args.rate_loop)
        table = record["actuator_model"].setdefault(aero, {})
        for name in compare:
            row = {}
            for setting, am in SETTINGS.items():
                row[setting] = float(rmse(name, family_scales(name, setting), am, on).mean())
            row["best"] = "on" if row["on"] <= row["off"] else "off"
            row["command"] = command
            out["actuator_model"].setdefault(aero, {})[name] = row
            table[name] = row
            if not args.json:
                print(f"{aero} {name}: off {row['off']:.4f}, on {row['on']:.4f} -> {row['best']}")
    no_worse = {
        aero: all(r["on"] <= r["off"] for r in rows.values())
        for aero, rows in record["actuator_model"].items()
    }
    record["actuator_model_no_worse_for_all"] = no_worse
    out["actuator_model_no_worse_for_all"] = no_worse
    record.update(
        cells=[[n, list(w)] for n, w in cells], sensing=args.sensing, backend=args.backend,
        rate_loop=args.rate_loop, machine=machine,
    )  # fmt: skip
    out["wall_s"] = round(time.perf_counter() - start_all, 1)
    out.update(tables(record))
    if args.write:
        io.write_text(str(path), json.dumps(record, indent=1, sort_keys=True) + "\n")
        out["written"] = str(path)
    if args.json:
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
