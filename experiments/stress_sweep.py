"""Stress sweep: every controller up to 12 m/s mean wind in Dryden gusts with +-30 % mass
and drag; the fraction of episodes that diverged (position error > 2 m or non-finite).

    python experiments/stress_sweep.py --json [--aero full] [--actuator-model best]

Prints one JSON object (``tracking.stress_sweep``) plus the wall time and the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax

import piwan_jax as pw
from piwan_jax.base import defaults
from piwan_jax.evaluation import tracking as evaluate
from piwan_jax.sim import sensing


def table(out: dict) -> dict:
    """The docs' table of a sweep: per controller, the episodes that diverged (of all, and
    at the highest speed), the MPC's fallback steps and the median RMSE of those that held."""
    top = f"{max(out['speeds']):g}"
    rows = []
    for name, row in out["controllers"].items():
        held = row["median_rmse_held"]
        n = out["episodes_per_controller"]
        rows.append([
            name, "on" if _setting(out, name) else "off",
            f"{round(row['diverged_fraction'] * n)} of {n}",
            f"{100 * row['diverged_fraction_by_speed'][top]:.0f} %",
            str(row["mpc_fallback_steps"]), "-" if held is None else f"{held:.3f}",
        ])  # fmt: skip
    columns = ["controller", "actuator model", "diverged", f"diverged at {top} m/s",
               "MPC fallback steps", "median RMSE held [m]"]  # fmt: skip
    return {"columns": columns, "rows": rows}


def _setting(out: dict, name: str) -> bool:
    am = out.get("actuator_model")
    return bool(am.get(name) if isinstance(am, dict) else am)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--controllers", default=",".join(defaults.CONTROLLERS))
    parser.add_argument("--trajectories", default=",".join(evaluate.HEATMAP_TRAJECTORIES))
    parser.add_argument("--speeds", default=",".join(f"{v:g}" for v in evaluate.STRESS_SPEEDS))
    parser.add_argument("--scales", default=",".join(f"{v:g}" for v in evaluate.STRESS_SCALES))
    parser.add_argument("--gust", type=float, default=evaluate.STRESS_GUST)
    parser.add_argument(
        "--reference", choices=defaults.REFERENCES, default=defaults.DEFAULT_REFERENCE
    )
    parser.add_argument("--backend", choices=("mjx", "jax"), default="mjx")
    parser.add_argument("--aero", choices=pw.model.vehicle.AERO, default="basic")
    parser.add_argument(
        "--rate-loop", choices=pw.model.vehicle.RATE_LOOPS, default=defaults.DEFAULT_RATE_LOOP
    )
    parser.add_argument(
        "--actuator-model", nargs="?", const="on", default="off",
        choices=defaults.ACTUATOR_MODELS,
        help="every MPC predicts through the actuators (the rotors' lag and the rate loop); "
        "best: each controller with its better setting (checkpoints/weights.json)",
    )  # fmt: skip
    parser.add_argument("--weights", choices=defaults.WEIGHTS, default="tuned")
    parser.add_argument("--seconds", type=float, default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sensing", choices=defaults.SENSING_PROFILES, default="ideal")
    parser.add_argument("--sensing-set", default="", metavar="K=V,...")
    parser.add_argument("--sensing-seed", type=int, default=0)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    scales = tuple(float(v) for v in args.scales.split(","))
    start = time.perf_counter()
    out = evaluate.stress_sweep(
        tuple(args.controllers.split(",")),
        trajectory_names=tuple(args.trajectories.split(",")),
        speeds=tuple(float(v) for v in args.speeds.split(",")),
        gust=args.gust,
        mass_scales=scales,
        drag_scales=scales,
        plant=pw.plant.make(args.backend, aero=args.aero, rate_loop=args.rate_loop),
        actuator_model=args.actuator_model,
        weights=args.weights,
        seconds=args.seconds,
        seed=args.seed,
        progress=not args.json,
        reference=args.reference,
        sensing=sensing.resolve(args.sensing, args.sensing_set),
        sensing_seed=args.sensing_seed,
    )
    out.update(
        backend=args.backend,
        aero=args.aero,
        rate_loop=args.rate_loop,
        seconds=args.seconds or 20.0,
        wall_s=round(time.perf_counter() - start, 1),
        machine=f"{platform.machine()}, {os.cpu_count()} cores, jax {jax.__version__}",
    )
    out.update(table(out))
    if args.json:
        print(json.dumps(out))
    else:
        for c, row in out["controllers"].items():
            print(
                f"{c:8s} diverged {100 * row['diverged_fraction']:5.1f} %  by speed "
                f"{row['diverged_fraction_by_speed']}"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
