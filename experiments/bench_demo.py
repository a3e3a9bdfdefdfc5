"""The README's first command, timed: ``piwan demo`` from an empty compilation cache, then
again once cached.

    python experiments/bench_demo.py --json > docs/records/demo_times.json

Each run is a fresh process (``python -m piwan_jax.cli demo --json``) with its own
compilation cache and stored graphs in a new temporary directory (``PIWAN_JAX_CACHE``): the
first is cold, the ``--repeats`` after it read what the first wrote. Prints one JSON object
with the wall time of each run in seconds and the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def timed_demo(cache: Path, out: Path) -> tuple[float, dict]:
    """``(wall seconds, the demo's JSON)`` of one ``piwan demo`` in a fresh process."""
    env = dict(os.environ, PIWAN_JAX_CACHE=str(cache))
    argv = [sys.executable, "-m", "piwan_jax.cli", "demo", "--json", "--out", str(out)]
    start = time.perf_counter()
    done = subprocess.run(argv, env=env, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"piwan demo failed ({done.returncode}): {done.stderr.strip()}")
    return wall, json.loads(done.stdout)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=2, help="warm runs after the cold one")
    parser.add_argument("--json", action="store_true", help="one JSON object (else a line)")
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error("--repeats must be at least 1")
    with tempfile.TemporaryDirectory() as tmp:
        cache = Path(tmp) / "xla"
        cold, demo = timed_demo(cache, Path(tmp) / "demo.png")
        warm = [timed_demo(cache, Path(tmp) / "demo.png")[0] for _ in range(args.repeats)]
    out = {
        "command": "python experiments/bench_demo.py --json",
        "cold_s": round(cold, 1),
        "warm_s": [round(w, 1) for w in warm],
        "rmse": demo["rmse"],
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
    }
    if args.json:
        print(json.dumps(out))
    else:
        print(f"piwan demo: {out['cold_s']} s cold, {out['warm_s']} s warm ({out['machine']})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
