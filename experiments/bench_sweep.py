"""Throughput of the full evaluation sweep: Table II plus the three wind heat maps.

    python experiments/bench_sweep.py --json

Prints one JSON object: wall time, episodes per second and closed-loop control steps per
second of ``evaluate.tracking_table`` (six controllers, seven trajectories, every training
seed of the learned ones, 5 m/s) followed by ``evaluate.wind_sweep`` (six controllers, three
trajectories, 5 x 5 winds), with the shipped checkpoints. The first pass includes XLA
compilation; with ``--repeats 2`` the second, warm pass is reported too.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax

import piwan_jax as pw
from piwan_jax import controllers as controllers_lib
from piwan_jax import defaults, evaluate


def _episodes(controllers, seconds: float) -> tuple[int, int]:
    table2 = 0
    for c in controllers:
        seeds = 1
        if controllers_lib.is_learned(c):
            seeds = controllers_lib.load_model(c).seeds
        table2 += seeds * len(pw.trajectories.names())
    grid = len(evaluate.HEATMAP_TRAJECTORIES) * len(evaluate.HEATMAP_WIND_X)
    sweep = len(controllers) * grid * len(evaluate.HEATMAP_WIND_Y)
    return table2, sweep


def run(
    backend: str = "mjx",
    seconds: float = 20.0,
    repeats: int = 1,
    controllers=None,
    reference: str = defaults.DEFAULT_REFERENCE,
):
    controllers = tuple(controllers or list(defaults.PAPER_CONTROLLERS))
    plant = pw.plant.make(backend)
    n_table2, n_sweep = _episodes(controllers, seconds)
    steps_per_episode = int(round(seconds / plant.params.control_dt))
    passes = []
    for _ in range(repeats):
        start = time.perf_counter()
        kw = dict(plant=plant, seconds=seconds, progress=False, reference=reference)
        evaluate.tracking_table(controllers, **kw)
        mid = time.perf_counter()
        evaluate.wind_sweep(controllers, **kw)
        end = time.perf_counter()
        episodes = n_table2 + n_sweep
        passes.append(
            {
                "wall_s": round(end - start, 2),
                "table2_s": round(mid - start, 2),
                "heatmaps_s": round(end - mid, 2),
                "episodes_per_s": round(episodes / (end - start), 2),
                "steps_per_s": round(episodes * steps_per_episode / (end - start)),
            }
        )
    return {
        "backend": backend,
        "reference": reference,
        "episodes": n_table2 + n_sweep,
        "episodes_table2": n_table2,
        "episodes_heatmaps": n_sweep,
        "episode_s": seconds,
        "controllers": list(controllers),
        "first_pass": passes[0],
        "warm_pass": passes[-1] if repeats > 1 else None,
        "target_wall_s": 120,
        "machine": {
            "cpu_count": os.cpu_count(),
            "processor": platform.processor() or platform.machine(),
            "jax": jax.__version__,
        },
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object (default)")
    parser.add_argument("--backend", default="mjx", choices=("mjx", "jax"))
    parser.add_argument("--seconds", type=float, default=20.0, help="episode length")
    parser.add_argument("--repeats", type=int, default=1)
    # The paper's six (the oracle, a floor, is not part of the workload measured since 0.1).
    paper_six = list(defaults.PAPER_CONTROLLERS)
    parser.add_argument("--controllers", default=",".join(paper_six))
    parser.add_argument(
        "--reference", choices=defaults.REFERENCES, default=defaults.DEFAULT_REFERENCE
    )
    args = parser.parse_args(argv)
    controllers = tuple(c for c in args.controllers.split(",") if c)
    result = run(args.backend, args.seconds, args.repeats, controllers, args.reference)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
