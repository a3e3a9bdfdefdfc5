"""Sweep throughput against batch size and device count.

    python experiments/bench_scaling.py --json

For each device count (default 1, 2 and 4 forced host devices on CPU, via
``XLA_FLAGS=--xla_force_host_platform_device_count=N`` in a child process; on a GPU machine
the child reports the devices it really has) and each batch
size (default 1 to 4096 episodes), one warm ``closed_loop.track_many`` of Nom-MPC on the
pure-JAX twin: closed-loop control steps per second and episodes per second. Prints one JSON
object. Forced host devices share the same physical cores, so on a 2-core CPU more devices
cannot add throughput; the numbers show what the partitioning costs.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time


def _child(batches, seconds: float, repeats: int) -> dict:
    import jax

    import piwan_jax as pw

    plant = pw.plant.make("jax")
    names = pw.trajectories.TRAINING
    out = {"devices": jax.device_count(), "platform": jax.default_backend(), "batches": {}}
    steps = int(round(seconds / plant.params.control_dt))
    for b in batches:
        trajs = [names[i % len(names)] for i in range(b)]
        winds = [pw.wind.constant(8.0 * i / max(b, 1), 1.0) for i in range(b)]

        def run(trajs=trajs, winds=winds):
            result = pw.closed_loop.track_many(
                "nom", trajs, winds, plant=plant, seconds=seconds,
                actuator_model="off",  # the recorded workload: the plain Nom-MPC
            )  # fmt: skip
            jax.block_until_ready(result.rmse)

        start = time.perf_counter()
        run()
        first = time.perf_counter() - start
        best = float("inf")
        for _ in range(repeats):
            start = time.perf_counter()
            run()
            best = min(best, time.perf_counter() - start)
        out["batches"][str(b)] = {
            "steps_per_s": round(b * steps / best),
            "episodes_per_s": round(b / best, 2),
            "compile_s": round(first - best, 2),
        }
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--devices", default="1,2,4", help="device counts (forced on CPU)")
    parser.add_argument("--batches", default="1,16,256,1024,4096")
    parser.add_argument("--seconds", type=float, default=1.0, help="episode length")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    batches = tuple(int(b) for b in args.batches.split(","))
    if args.child:
        print(json.dumps(_child(batches, args.seconds, args.repeats)))
        return 0
    results = {}
    for n in (int(d) for d in args.devices.split(",")):
        env = dict(os.environ)
        env["XLA_FLAGS"] = (
            env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={n}"
        ).strip()
        cmd = [sys.executable, os.path.abspath(__file__), "--child", "--batches", args.batches]
        cmd += ["--seconds", str(args.seconds), "--repeats", str(args.repeats)]
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if proc.returncode != 0:
            results[str(n)] = {"error": proc.stderr.strip().splitlines()[-1:]}
            continue
        results[str(n)] = json.loads(proc.stdout.strip().splitlines()[-1])
    out = {
        "benchmark": "track_many Nom-MPC, twin plant, warm",
        "episode_s": args.seconds,
        "by_device_count": results,
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
    }
    if args.json:
        print(json.dumps(out))
    else:
        for n, r in results.items():
            rates = {b: v["steps_per_s"] for b, v in r.get("batches", {}).items()}
            print(f"{n} device(s) [{r.get('platform', '?')}]: steps/s by batch {rates}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
