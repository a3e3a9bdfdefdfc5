"""What sensing costs: the batched Nom-MPC closed loop with and without a sensing profile.

    python experiments/bench_sensing.py --json

Flies a batch of Nom-MPC episodes on the twin plant (one device) under ``ideal`` sensing and
under each profile asked, warm (compiled first), and prints one JSON object: control steps
per second of each, and the sensing overhead (the extra time per step over ``ideal``, as a
fraction of the ideal step). The profile's controller settings (solve period, delays) are
left at the ideal loop's, so the difference is the sensors, the estimator and the buffers.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import time

import jax
import numpy as np

import piwan_jax as pw
from piwan_jax.control import controllers, types
from piwan_jax.loop import episode
from piwan_jax.loop import scenarios as scenarios_lib
from piwan_jax.sim import sensing as sensing_lib


def _timed(fn, repeats):
    jax.block_until_ready(fn())  # compile
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - start)
    return best


def run(batch=256, seconds=2.0, profiles=("mocap",), repeats=3, backend="jax"):
    plant = pw.plant.make(backend)
    ctrl = controllers.mpc_controller("nom", plant)
    names = pw.trajectories.names()
    scenarios = [
        scenarios_lib.scenario(names[i % len(names)], (3.0 + (i % 5), -1.0 + (i % 3)), seed=i)
        for i in range(batch)
    ]
    batch_sc = scenarios_lib.stack_scenarios(scenarios)
    steps = int(round(seconds / plant.params.control_dt))

    def loop(hooks):
        return lambda: episode.episode_jit(plant, ctrl, batch_sc, steps=steps, hooks=hooks).rmse

    ideal = _timed(loop(types.Hooks()), repeats)
    out = {
        "backend": backend,
        "batch": batch,
        "steps": steps,
        "controller": "nom",
        "devices": 1,
        "ideal": {"steps_per_s": round(batch * steps / ideal), "step_us": ideal / steps * 1e6},
    }
    for name in profiles:
        prof = sensing_lib.resolve(name)
        # Sensors and estimator only: the controller keeps the ideal loop's rates and delays.
        sensors = dataclasses.replace(prof, actuation_delay=0.0, mpc_every=1, estimator_period=0.0)
        t = _timed(loop(sensing_lib.hooks(sensors, plant.params)), repeats)
        out[name] = {
            "steps_per_s": round(batch * steps / t),
            "step_us": t / steps * 1e6,
            "overhead_fraction": round((t - ideal) / ideal, 3),
        }
    out["target_overhead_fraction"] = 0.2
    out["machine"] = {
        "cpu_count": os.cpu_count(),
        "processor": platform.processor() or platform.machine(),
        "jax": jax.__version__,
    }
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object (default)")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--seconds", type=float, default=2.0)
    parser.add_argument("--profiles", default="mocap,outdoor")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    profiles = tuple(p for p in args.profiles.split(",") if p)
    print(json.dumps(run(args.batch, args.seconds, profiles, args.repeats)))
    return 0


if __name__ == "__main__":
    np.seterr(all="ignore")
    raise SystemExit(main())
