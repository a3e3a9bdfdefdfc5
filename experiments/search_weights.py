"""The MPC weights searched globally per controller family, with the actuator model off and on.

    python experiments/search_weights.py --json [--out docs/records/weight_search.json]

For each family (``held`` on DOB-MPC, ``physics`` on physics-dob, ``oracle``) and each setting
of the actuator model, flies every candidate of ``learn.weight_search.Grid`` (scales on the
paper's ``R`` from 1 to 1/100 and on ``Q``'s position and velocity entries) over the training
cells (``tune_weights.py``'s: the five training trajectories in three training-grid winds,
20 s, twin, PID, ``mocap``), and scores each for tracking (mean RMSE) and robustness (the
largest position error, the fraction of steps with an input on its bound, divergence); the
shipped weights (``weights.json``) are scored beside them. ``choose`` takes the lowest RMSE
that holds; ``--tune-steps N`` then runs the gradient tuning from it and scores that too.
Nothing is written to the checkpoints: what the choice changes is issue 61's to ship.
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
import numpy as np

import piwan_jax as pw
from piwan_jax.base import defaults, io
from piwan_jax.control import controllers
from piwan_jax.learn import tuning, weight_search
from piwan_jax.model import trajectories

FAMILIES = {"held": "dob", "physics": "physics-dob", "oracle": "oracle"}  # searched on
EVAL_WINDS = ((2.0, -3.0), (4.0, 0.0), (6.0, 3.0))  # tune_weights.py's training cells


def _floats(text: str) -> tuple[float, ...]:
    return tuple(float(v) for v in text.split(",") if v)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--families", default=",".join(FAMILIES))
    parser.add_argument("--settings", default="off,on", help="actuator model: off, on")
    parser.add_argument("--r-scales", type=_floats, default=weight_search.R_SCALES)
    parser.add_argument("--position-scales", type=_floats, default=weight_search.POSITION_SCALES)
    parser.add_argument("--velocity-scales", type=_floats, default=weight_search.VELOCITY_SCALES)
    parser.add_argument("--sensing", choices=defaults.SENSING_PROFILES, default="mocap")
    parser.add_argument("--aero", choices=pw.model.vehicle.AERO, default=defaults.DEFAULT_AERO)
    parser.add_argument("--seconds", type=float, default=None, help="default: 20 s")
    parser.add_argument("--trajectories", default=",".join(trajectories.TRAINING))
    parser.add_argument("--tune-steps", type=int, default=0, help="gradient steps from the choice")
    parser.add_argument("--models", default=None, help="checkpoint root (read only)")
    parser.add_argument("--out", default=None, help="also write the record here (atomic)")
    parser.add_argument("--json", action="store_true", help="print the record as JSON")
    args = parser.parse_args(argv)
    families = [f for f in args.families.split(",") if f]
    settings = [s for s in args.settings.split(",") if s]
    if not set(families) <= set(FAMILIES) or not set(settings) <= {"off", "on"}:
        parser.error(f"--families takes {', '.join(FAMILIES)}; --settings off, on")
    trajs = tuple(t for t in args.trajectories.split(",") if t)
    if not set(trajs) <= set(trajectories.TRAINING):
        parser.error("--trajectories must be training trajectories (the rest are for reporting)")
    try:
        grid = weight_search.Grid(args.r_scales, args.position_scales, args.velocity_scales)
    except ValueError as err:
        parser.error(str(err))
    plant = pw.plant.make("jax", aero=args.aero)
    cells = [(n, w) for n in trajs for w in EVAL_WINDS]
    command = "python experiments/search_weights.py " + shlex.join(
        sys.argv[1:] if argv is None else list(argv)
    )
    record = {
        "table": "weight_search",
        "command": command,
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, jax {jax.__version__}",
        "cells": [[n, list(w)] for n, w in cells],
        "sensing": args.sensing,
        "aero": args.aero,
        "grid": {
            "r_scales": list(grid.r_scales),
            "position_scales": list(grid.position_scales),
            "velocity_scales": list(grid.velocity_scales),
        },  # fmt: skip
        "holds_when": (
            f"no episode beyond {weight_search.DIVERGED_ERROR} m and at most "
            f"{weight_search.SATURATED_MAX:.0%} of steps with an input on its bound"
        ),
        "families": {},
    }
    start_all = time.perf_counter()
    for family in families:
        name = FAMILIES[family]
        for setting in settings:
            spec = controllers.resolve(
                name, plant, models_dir=args.models, sensing=args.sensing, actuator_model=setting
            )
            est = spec.estimator()
            mpc = pw.control.mpc_controller.default_mpc(plant)

            def fly(weights, name=name, setting=setting, est=est, mpc=mpc):
                return pw.closed_loop.track_many(
                    name, [n for n, _ in cells], [w for _, w in cells], plant=plant,
                    mpc=mpc.replace(weights=weights), estimator=est, seconds=args.seconds,
                    sensing=args.sensing, sensing_seeds=[0] * len(cells), actuator_model=setting,
                )  # fmt: skip

            t0 = time.perf_counter()
            rows = weight_search.search(fly, grid, mpc.bounds)
            entry = {"rows": rows, "search_wall_s": round(time.perf_counter() - t0, 1)}
            if spec.scales is not None:  # what ships today, scored on the same cells
                q, r = spec.scales
                shipped = fly(pw.control.mpc.Weights.scaled(np.asarray(q), np.asarray(r)))
                entry["shipped"] = {"q_scale": list(q), "r_scale": list(r),
                                    **weight_search.score(shipped, mpc.bounds)}  # fmt: skip
            try:
                entry["choice"] = weight_search.choose(rows)
            except ValueError as err:
                entry["choice"] = None
                entry["no_choice"] = str(err)
            if entry["choice"] is not None and args.tune_steps > 0:
                cfg = tuning.TuneConfig(
                    steps=args.tune_steps, learn_weights=True, learn_gain=False,
                    trajectories=trajs, sensing=args.sensing, actuator_model=setting == "on",
                )  # fmt: skip
                begin = tuning.with_weights(
                    tuning.hand_set(est), entry["choice"]["q_scale"], entry["choice"]["r_scale"]
                )
                params, _ = tuning.tune(
                    name, cfg, plant=plant, mpc=mpc, estimator=est, progress=False, start=begin
                )
                learned = tuning.describe(params)
                q, r = learned["q_scale"], learned["r_scale"]
                tuned = fly(pw.control.mpc.Weights.scaled(np.asarray(q), np.asarray(r)))
                entry["tuned"] = {"q_scale": q, "r_scale": r, "steps": args.tune_steps,
                                  **weight_search.score(tuned, mpc.bounds)}  # fmt: skip
            record["families"].setdefault(family, {})[setting] = entry
            if not args.json:
                best = entry["choice"]
                said = (
                    "none holds"
                    if best is None
                    else (
                        f"R x {best['r_scale'][0]:g}, pos x {best['q_scale'][0]:g}, vel x "
                        f"{best['q_scale'][7]:g}: {best['rmse']:.4f} m"
                    )
                )
                print(f"{family} ({name}), actuator model {setting}: {said}", flush=True)
    record["wall_s"] = round(time.perf_counter() - start_all, 1)
    if args.out:
        io.write_text(args.out, json.dumps(record, indent=1) + "\n")
    if args.json:
        print(json.dumps(record))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
