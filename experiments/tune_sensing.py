"""Choose the acceleration estimate's low-pass cutoff on the training trajectories only.

    python experiments/tune_sensing.py --json

The observer (DOB-MPC) reads the sensing profile's acceleration estimate: the IMU's specific
force rotated to the world frame plus gravity, low-pass filtered at ``accel_cutoff`` Hz (0: no
filter, the plain mean over the control step). This flies DOB-MPC on the five training
trajectories at training-grid winds under ``--sensing`` for each cutoff and sensing seed and
prints one JSON object with the mean RMSE per cutoff and the best one. The unseen
trajectories and the test winds never enter.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

import piwan_jax as pw
from piwan_jax.sim import sensing as sensing_lib

WINDS = ((4.0, 0.0), (2.0, -3.0), (6.0, 3.0))  # on the training grid


def run(cutoffs=(0.0, 5.0, 10.0, 20.0, 40.0), seeds=(0, 1), seconds=10.0, backend="jax",
        sensing="mocap", controller="dob"):  # fmt: skip
    plant = pw.plant.make(backend)
    names = pw.trajectories.TRAINING
    cells = [(n, w) for n in names for w in WINDS]
    trajs = [pw.trajectories.get(n) for n, _ in cells for _ in seeds]
    winds = [pw.wind.constant(*w) for _, w in cells for _ in seeds]
    sensing_seeds = [s for _ in cells for s in seeds]
    out = {
        "controller": controller,
        "sensing": sensing,
        "winds": [list(w) for w in WINDS],
        "trajectories": list(names),
        "sensing_seeds": list(seeds),
        "seconds": seconds,
        "backend": backend,
    }
    start = time.perf_counter()
    grid = {}
    for cutoff in cutoffs:
        profile = sensing_lib.resolve(sensing, {"accel_cutoff": cutoff})
        r = pw.closed_loop.track_many(
            controller, trajs, winds, plant=plant, seconds=seconds, sensing=profile,
            sensing_seeds=sensing_seeds,
        )  # fmt: skip
        grid[f"{cutoff:g}"] = float(np.mean(np.asarray(r.rmse)))
    best = min(grid, key=grid.get)
    out.update(rmse_m=grid, best_cutoff_hz=float(best), best_rmse_m=grid[best])
    out["wall_s"] = round(time.perf_counter() - start, 1)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object (default)")
    parser.add_argument("--cutoffs", default="0,5,10,20,40", help="Hz, 0 for no filter")
    parser.add_argument("--seeds", default="0,1", help="sensing seeds")
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--backend", default="jax", choices=pw.base.defaults.PLANT_BACKENDS)
    parser.add_argument("--sensing", default="mocap", choices=pw.base.defaults.SENSING_PROFILES)
    args = parser.parse_args(argv)
    cutoffs = tuple(float(v) for v in args.cutoffs.split(","))
    seeds = tuple(int(v) for v in args.seeds.split(","))
    print(json.dumps(run(cutoffs, seeds, args.seconds, args.backend, args.sensing)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
