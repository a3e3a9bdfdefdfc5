"""Choose the estimator's window N_T and gain Λ on the training trajectories only.

    python experiments/tune_estimator.py --json

Flies PI-WAN-MPC (the shipped checkpoint, seed 0) and DOB-MPC on the five training
trajectories in training-grid winds for every (N_T, Λ) pair and prints one JSON object with
the mean tracking RMSE of each pair and the best one per controller. The unseen trajectories
and the 5 m/s test wind never enter, so the defaults in ``closed_loop`` are not tuned on the
test set.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

import piwan_jax as pw
from piwan_jax.control import controllers
from piwan_jax.loop import closed_loop as cl

WINDS = ((4.0, 0.0), (2.0, -3.0), (6.0, 3.0))  # on the training grid


def run(
    windows=(1, 5, 10, 20, 40),
    gains=(0.5, 0.75, 1.0),
    seconds=10.0,
    backend="jax",
    reference=pw.base.defaults.DEFAULT_REFERENCE,
):
    plant = pw.plant.make(backend)
    names = pw.trajectories.TRAINING
    trajs = [pw.trajectories.get(n) for n in names for _ in WINDS]
    winds = [pw.wind.constant(*w) for _ in names for w in WINDS]
    out = {"winds": [list(w) for w in WINDS], "trajectories": list(names), "seconds": seconds}
    out["reference"] = reference
    start = time.perf_counter()
    for controller in ("pi-wan", "dob"):
        grid = {}
        for n_t in windows:
            for gain in gains:
                est = controllers.make_estimator(controller, n_t=n_t, gain=gain)
                r = cl.track_many(
                    controller, trajs, winds, plant=plant, seconds=seconds, estimator=est,
                    reference=reference,
                )  # fmt: skip
                grid[f"n_t={n_t},gain={gain}"] = float(np.mean(np.asarray(r.rmse)))
        best = min(grid, key=grid.get)
        out[controller] = {"rmse_m": grid, "best": best, "best_rmse_m": grid[best]}
    out["wall_s"] = round(time.perf_counter() - start, 1)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object (default)")
    parser.add_argument("--windows", default="1,5,10,20,40")
    parser.add_argument("--gains", default="0.5,0.75,1.0")
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--backend", default="jax", choices=("jax", "mjx"))
    parser.add_argument(
        "--reference",
        choices=pw.base.defaults.REFERENCES,
        default=pw.base.defaults.DEFAULT_REFERENCE,
    )
    args = parser.parse_args(argv)
    windows = tuple(int(v) for v in args.windows.split(","))
    gains = tuple(float(v) for v in args.gains.split(","))
    print(json.dumps(run(windows, gains, args.seconds, args.backend, args.reference)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
