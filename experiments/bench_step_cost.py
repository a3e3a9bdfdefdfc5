"""What one closed-loop control step costs per controller: steps per second and the cost
relative to PI-WAN-MPC's (issue 28: pi-wan-physics at most 2x).

    python experiments/bench_step_cost.py --json

Each controller flies ``experiments/bench_mpc.py``'s fixed workload (the paper's references,
ideal sensing, the training trajectories in winds of 0-8 m/s) on the twin plant, at each
batch size, the controllers interleaved per repeat so a drifting machine moves them
together; the best of ``--repeats`` after one compiling run. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import sys

import jax

import piwan_jax as pw

try:  # imported as experiments.bench_step_cost (tests) or run as a script
    from experiments import bench_mpc
except ImportError:
    import bench_mpc


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--controllers", default="pi-wan,physics-dob,pi-wan-physics")
    parser.add_argument("--aero", default="full", choices=("basic", "full"))
    parser.add_argument("--rate-loop", default="p", choices=("p", "pid"))
    parser.add_argument(
        "--actuator-model", action="store_true",
        help="every MPC predicts through the actuators (17 states, 23 under the PID)",
    )  # fmt: skip
    parser.add_argument("--batches", default="1,64")
    parser.add_argument("--seconds", type=float, default=2.0)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    names = [n for n in args.controllers.split(",") if n]
    for n in names:
        pw.control.registry.check(n)
    if "pi-wan" not in names:
        parser.error("--controllers must include pi-wan (the costs are relative to it)")
    plant = pw.plant.make("jax", aero=args.aero, rate_loop=args.rate_loop)
    batches = [int(b) for b in args.batches.split(",") if b]
    rows = {}
    for batch in batches:
        best = dict.fromkeys(names, 0.0)
        for _ in range(args.repeats):
            for n in names:
                per_s, _ = bench_mpc._throughput(
                    plant, batch, args.seconds, 1, controller=n, actuator_model=args.actuator_model
                )
                best[n] = max(best[n], per_s)
        rows[str(batch)] = {
            n: {"steps_per_s": best[n], "cost_vs_pi_wan": best["pi-wan"] / best[n]} for n in names
        }
    out = {
        "command": "python experiments/bench_step_cost.py "
        + shlex.join(sys.argv[1:] if argv is None else list(argv)),
        "aero": args.aero,
        "rate_loop": args.rate_loop,
        "actuator_model": args.actuator_model,
        "seconds": args.seconds,
        "repeats": args.repeats,
        "batches": rows,
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, jax {jax.__version__}",
        # the table of docs/results.md (experiments/check_docs.py, kind=rows)
        "columns": ["batch", *(f"{n} [steps/s]" for n in names), *(f"{n} cost" for n in names)],
        "rows": [
            [
                b,
                *(f"{r[n]['steps_per_s']:.0f}" for n in names),
                *(f"{r[n]['cost_vs_pi_wan']:.2f}x" for n in names),
            ]
            for b, r in rows.items()
        ],  # fmt: skip
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
