"""Throughput of the full evaluation sweep: Table II plus the three wind heat maps.

    python experiments/bench_sweep.py --json

Prints one JSON object: wall time, episodes per second and closed-loop control steps per
second of ``tracking.tracking_table`` (six controllers, seven trajectories, every training
seed of the learned ones, 5 m/s) followed by ``tracking.wind_sweep`` (six controllers, three
trajectories, 5 x 5 winds), with the shipped checkpoints. The first pass includes XLA
compilation; with ``--repeats 2`` the second, warm pass is reported too. ``step_cost_us``:
the warm cost of one control step of PI-WAN-MPC and the controllers beyond the paper
(``--step-costs``), and their ratio to PI-WAN-MPC's.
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
from piwan_jax.control import controllers, registry
from piwan_jax.evaluation import tracking as evaluate
from piwan_jax.loop import scenarios as scenarios_lib


def _episodes(controllers, seconds: float) -> tuple[int, int]:
    table2 = 0
    for c in controllers:
        seeds = 1
        if registry.is_learned(c):
            seeds = controllers.resolve(c).seeds
        table2 += seeds * len(pw.trajectories.names())
    grid = len(evaluate.HEATMAP_TRAJECTORIES) * len(evaluate.HEATMAP_WIND_X)
    sweep = len(controllers) * grid * len(evaluate.HEATMAP_WIND_Y)
    return table2, sweep


def step_costs(plant, names, seconds: float, repeats: int = 2) -> dict:
    """Warm cost of one closed-loop control step of each controller, in microseconds per
    episode-step: a batch of the seven trajectories at 5 m/s, the best of ``repeats``."""
    from piwan_jax.loop import closed_loop

    scenarios = [scenarios_lib.scenario(t, defaults.PAPER_WIND) for t in pw.trajectories.names()]
    steps = int(round(seconds / plant.params.control_dt))
    out = {}
    for name in names:
        ctrl = controllers.mpc_controller(name, plant)
        jax.block_until_ready(closed_loop.run(plant, ctrl, scenarios, seconds=seconds).states)
        best = float("inf")
        for _ in range(repeats):
            start = time.perf_counter()
            jax.block_until_ready(closed_loop.run(plant, ctrl, scenarios, seconds=seconds).states)
            best = min(best, time.perf_counter() - start)
        out[name] = round(1e6 * best / (steps * len(scenarios)), 2)
    return out


def run(
    backend: str = "mjx",
    seconds: float = 20.0,
    repeats: int = 1,
    controllers=None,
    reference: str = defaults.DEFAULT_REFERENCE,
    cost_of=("pi-wan", "pi-wan-horizon", "pi-wan-adaptive"),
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
                # a decimal kept: a slow machine flies a tiny sweep at tens of steps/s
                "steps_per_s": round(episodes * steps_per_episode / (end - start), 1),
            }
        )
    costs = step_costs(plant, cost_of, seconds) if cost_of else {}
    base = costs.get("pi-wan")
    return {
        "backend": backend,
        "reference": reference,
        "step_cost_us": costs,
        "step_cost_vs_pi_wan": {k: round(v / base, 3) for k, v in costs.items()} if base else {},
        "episodes": n_table2 + n_sweep,
        "episodes_table2": n_table2,
        "episodes_heatmaps": n_sweep,
        "episode_s": seconds,
        "controllers": list(controllers),
        "first_pass": passes[0],
        "warm_pass": passes[-1] if repeats > 1 else None,
        "target_wall_s": 40,
        "devices": jax.device_count(),
        "machine": {
            "cpu_count": os.cpu_count(),
            "processor": platform.processor() or platform.machine(),
            "jax": jax.__version__,
        },
    }


def _force_devices(n: int) -> None:
    """Ask XLA:CPU for ``n`` host devices; it reads the flag when its backend starts, so
    this works until the first computation (a flag already in ``XLA_FLAGS`` wins)."""
    flags = os.environ.get("XLA_FLAGS", "")
    if n > 1 and "xla_force_host_platform_device_count" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()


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
    parser.add_argument(
        "--step-costs",
        default="pi-wan,pi-wan-horizon,pi-wan-adaptive",
        help="controllers whose warm step cost is measured on its own ('' for none)",
    )
    parser.add_argument(
        "--devices",
        type=int,
        default=os.cpu_count() or 1,
        help="forced host devices on CPU, one per core by default (the sweeps shard their "
        "batch over them: how a CPU user gets every core); 1 for one device",
    )
    args = parser.parse_args(argv)
    _force_devices(args.devices)
    controllers = tuple(c for c in args.controllers.split(",") if c)
    cost_of = tuple(c for c in args.step_costs.split(",") if c)
    result = run(args.backend, args.seconds, args.repeats, controllers, args.reference, cost_of)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
