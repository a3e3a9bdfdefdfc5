"""The README's first command, timed: ``piwan demo`` from an empty compilation cache, then
again once cached.

    python experiments/bench_demo.py --json > docs/records/demo_times.json

Each run is a fresh process (``python -m piwan_jax.cli demo --json``); each of the ``--cold``
rounds has its own compilation cache and stored graphs in a new temporary directory
(``PIWAN_JAX_CACHE``): its first run is cold, the ``--repeats`` after it read what the first
wrote. Prints one JSON object with the wall time of each run in seconds and the machine
(this machine's speed moves from hour to hour: several rounds show by how much).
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


def machine() -> str:
    """The architecture, cores, CPU model and whether it has AVX-512 (XLA:CPU's speed on
    these tests moves about twofold with it)."""
    model, avx512 = "", False
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        text = ""
    for line in text.splitlines():
        if line.startswith("model name") and not model:
            model = line.split(":", 1)[1].strip()
        if line.startswith("flags") and " avx512f" in line:
            avx512 = True
    parts = [platform.machine(), f"{os.cpu_count()} cores", model or platform.processor()]
    return ", ".join(p for p in parts if p) + (", AVX-512" if avx512 else ", no AVX-512")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=2, help="warm runs after each cold one")
    parser.add_argument("--cold", type=int, default=2, help="rounds, each from an empty cache")
    parser.add_argument("--json", action="store_true", help="one JSON object (else a line)")
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.cold < 1:
        parser.error("--repeats and --cold must be at least 1")
    cold, warm = [], []
    for _ in range(args.cold):
        with tempfile.TemporaryDirectory() as tmp:
            cache = Path(tmp) / "xla"
            seconds, demo = timed_demo(cache, Path(tmp) / "demo.png")
            cold.append(seconds)
            warm += [timed_demo(cache, Path(tmp) / "demo.png")[0] for _ in range(args.repeats)]
    out = {
        "command": "python experiments/bench_demo.py --json",
        "cold_s": [round(c, 1) for c in cold],
        "warm_s": [round(w, 1) for w in warm],
        "rmse": demo["rmse"],
        "machine": machine(),
    }
    if args.json:
        print(json.dumps(out))
    else:
        print(f"piwan demo: {out['cold_s']} s cold, {out['warm_s']} s warm ({out['machine']})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
