"""Where the seconds of a first answer go: ``piwan track`` split into its stages.

    python experiments/bench_first_answer.py --json

Runs, in a fresh Python process each (``--repeats`` times; the first may fill the persistent
compilation cache, later ones read it): import the stack, build the MJX plant, build the
controller (load its model), trace and lower the episode graph, compile it (a cache lookup
when warm), run it, and the wall time of the whole ``piwan track`` command beside it. Prints
one JSON object with every split in seconds.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

_CHILD = r"""
import json, sys, time
t = {}
t0 = time.perf_counter()
import jax
import piwan_jax as pw
from piwan_jax.base import io
from piwan_jax.control.controllers import mpc_controller
from piwan_jax.control.types import Hooks
from piwan_jax.loop import closed_loop as cl
from piwan_jax.loop.scenarios import scenario, stack_scenarios
io.enable_compilation_cache()
t["import_s"] = time.perf_counter() - t0
controller, backend, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
s = time.perf_counter(); plant = pw.plant.make(backend); t["plant_s"] = time.perf_counter() - s
s = time.perf_counter()
ctrl = mpc_controller(controller, plant)
sc = stack_scenarios([scenario("circle", (3.0, 1.0))])
t["controller_s"] = time.perf_counter() - s
steps = cl.episode_steps(20.0, plant.params.control_dt, seconds)
s = time.perf_counter()
lowered = pw.loop.episode._episode_typed_jit.lower(
    plant, ctrl, sc, steps=steps, hooks=Hooks(), controller_type=type(ctrl)
)
t["trace_lower_s"] = time.perf_counter() - s
s = time.perf_counter(); compiled = lowered.compile(); t["compile_s"] = time.perf_counter() - s
s = time.perf_counter()
out = compiled(plant, ctrl, sc)
jax.block_until_ready(out.rmse)
t["run_s"] = time.perf_counter() - s
t["rmse"] = float(out.rmse[0])
print(json.dumps(t))
"""


def _child(controller, backend, seconds):
    proc = subprocess.run(
        [sys.executable, "-c", _CHILD, controller, backend, str(seconds)],
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _command(controller, backend, seconds):
    # the command's own entry point, through this interpreter (no PATH lookup)
    argv = [sys.executable, "-m", "piwan_jax.cli", "track", "--controller", controller]
    argv += ["--trajectory", "circle"]
    argv += ["--wind", "3,1", "--backend", backend, "--seconds", str(seconds), "--json"]
    start = time.perf_counter()
    subprocess.run(argv, capture_output=True, text=True, check=True)
    return time.perf_counter() - start


def run(controller="pi-wan", backend="mjx", seconds=20.0, repeats=2):
    passes = []
    for _ in range(repeats):
        split = _child(controller, backend, seconds)
        split["command_wall_s"] = _command(controller, backend, seconds)
        passes.append({k: round(v, 4) for k, v in split.items()})
    return {
        "controller": controller,
        "backend": backend,
        "seconds": seconds,
        "passes": passes,
        "cpu_count": os.cpu_count(),
        "target_command_wall_s": 4.0,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object (default)")
    parser.add_argument("--controller", default="pi-wan")
    parser.add_argument("--backend", default="mjx", choices=("mjx", "jax", "nominal"))
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args(argv)
    print(json.dumps(run(args.controller, args.backend, args.seconds, args.repeats)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
