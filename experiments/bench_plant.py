"""Physics throughput of the MJX plant, its pure-JAX twin and plain MuJoCo C, in one run.

    python experiments/bench_plant.py --json

Prints one JSON object. ``*_steps_per_s`` map batch size to physics steps (2 ms each) per
second of wall time. The JAX plants run the whole pipeline of a physics step (inner rate
loop, mixer, drag, rigid body); MuJoCo C runs ``mj_step`` on the same MJCF with the rotor
set-points held, as a Python loop over the batch (``mujoco_c_steps_per_s``) and through
``mujoco.rollout`` in C threads with no Python in the loop (``mujoco_rollout_steps_per_s``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

import piwan_jax as pw
from piwan_jax.sim import plant as core


def _jax_throughput(plant, batch: int, control_steps: int, repeats: int) -> tuple[float, float]:
    """(physics steps/s, compile s) of ``batch`` vmapped episodes of ``control_steps``."""
    x0 = pw.nominal.hover_state((0.0, 0.0, 1.5))
    winds = pw.wind.stack(
        [pw.wind.dryden((4.0 * i / max(batch, 1), 1.0, 0.0), 0.5, seed=i) for i in range(batch)]
    )
    controls = jnp.tile(jnp.array([10.0, 0.2, -0.1, 0.05]), (control_steps, 1))
    run = jax.jit(jax.vmap(lambda w: core._rollout(plant, x0, controls, w, 1.0, 1.0).states[-1]))
    start = time.perf_counter()
    jax.block_until_ready(run(winds))
    compile_s = time.perf_counter() - start
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(run(winds))
        best = min(best, time.perf_counter() - start)
    steps = batch * control_steps * plant.params.substeps
    return steps / best, compile_s


def _mujoco_c_loop(params, batch: int, steps: int) -> float:
    model = pw.plant.mj_model(params)
    datas = [mujoco.MjData(model) for _ in range(batch)]
    for d in datas:
        d.qpos[:3] = (0.0, 0.0, 1.5)
        d.act[:] = params.rotor_hover
        d.ctrl[:] = params.rotor_hover
    start = time.perf_counter()
    for _ in range(steps):
        for d in datas:
            mujoco.mj_step(model, d)
    return batch * steps / (time.perf_counter() - start)


def _mujoco_rollout(params, batch: int, steps: int, threads: int) -> float:
    model = pw.plant.mj_model(params)
    data = mujoco.MjData(model)
    data.qpos[:3] = (0.0, 0.0, 1.5)
    data.act[:] = params.rotor_hover
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state = np.zeros(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, state, spec)
    initial = np.tile(state, (batch, 1))
    control = np.full((batch, steps, model.nu), params.rotor_hover)
    datas = [mujoco.MjData(model) for _ in range(threads)]
    mj_rollout.rollout(model, datas, initial, control[:, :2])  # warm the pool
    start = time.perf_counter()
    mj_rollout.rollout(model, datas, initial, control)
    return batch * steps / (time.perf_counter() - start)


def run(batches=(1, 16, 256, 1024), control_steps: int = 50, repeats: int = 3) -> dict:
    """Measure everything; returns the JSON object."""
    params = pw.model.vehicle.QuadParams()
    mjx_plant = pw.plant.make("mjx", params)
    twin = pw.plant.make("jax", params)
    threads = os.cpu_count() or 1
    result = {
        "mjx_steps_per_s": {},
        "twin_steps_per_s": {},
        "mujoco_c_steps_per_s": {},
        "mujoco_rollout_steps_per_s": {},
        "compile_s": {"mjx": {}, "twin": {}},
    }
    for b in batches:
        rate, comp = _jax_throughput(mjx_plant, b, control_steps, repeats)
        result["mjx_steps_per_s"][str(b)] = round(rate)
        result["compile_s"]["mjx"][str(b)] = round(comp, 2)
        rate, comp = _jax_throughput(twin, b, control_steps, repeats)
        result["twin_steps_per_s"][str(b)] = round(rate)
        result["compile_s"]["twin"][str(b)] = round(comp, 2)
        c_steps = max(20, 20_000 // b)
        result["mujoco_c_steps_per_s"][str(b)] = round(_mujoco_c_loop(params, b, c_steps))
        result["mujoco_rollout_steps_per_s"][str(b)] = round(
            _mujoco_rollout(params, b, max(50, 200_000 // b), threads)
        )
    result["twin_over_mjx"] = {
        b: round(result["twin_steps_per_s"][b] / result["mjx_steps_per_s"][b], 1)
        for b in result["mjx_steps_per_s"]
    }
    result["machine"] = {
        "cpu_count": os.cpu_count(),
        "processor": platform.processor() or platform.machine(),
        "jax": jax.__version__,
        "mujoco": mujoco.__version__,
        "backend": jax.default_backend(),
        "rollout_threads": threads,
    }
    result["setup"] = {"control_steps": control_steps, "substeps": params.substeps}
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object (default)")
    parser.add_argument("--batches", default="1,16,256,1024", help="comma-separated batch sizes")
    parser.add_argument("--control-steps", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    batches = tuple(int(b) for b in args.batches.split(","))
    print(json.dumps(run(batches, args.control_steps, args.repeats)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
