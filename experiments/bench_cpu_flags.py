"""XLA:CPU's compile-speed flags in the ``piwan`` command: what each costs or saves.

For each setting (XLA's defaults, LLVM at ``-O0``, the older fusion emitters, both) and each
of ``--rounds`` alternating rounds, from an empty compilation cache of its own:
``piwan demo`` cold and warm, a ``piwan track`` of ``--track-seconds`` cold and warm, the
batched closed loop of ``bench_mpc`` (twin plant, Nom-MPC, ``--batch`` episodes: steps/s
and its compile) and ``bench_sweep`` on Nom-MPC (its first and warm pass). Each command runs
in a child process with ``PIWAN_XLA_DEFAULTS=1`` (the command then adds no flag of its own)
and the setting's ``XLA_FLAGS``, so the settings differ in their flags alone. A setting is
kept for the command where its run times (warm track, batched loop, the sweep's warm pass)
stay within the spread of the defaults' rounds. Prints one JSON object: every round's
figures and, per setting, their median.

    python experiments/bench_cpu_flags.py --json > docs/records/bench_cpu_flags.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from piwan_jax.base import io

HERE = Path(__file__).resolve().parent
_O0 = "--xla_backend_optimization_level=0"  # what the test suite adds (tests/conftest.py)
SETTINGS = {
    "default": (),
    "o0": (_O0,),
    "emitters": (io.FAST_COMPILE_XLA_FLAG,),  # what the command sets (io.fast_compile_cpu)
    "both": (_O0, io.FAST_COMPILE_XLA_FLAG),
}
_LOOP = """
import json, sys
sys.path.insert(0, {here!r})
import bench_mpc
import piwan_jax as pw
from piwan_jax.base import io
io.enable_compilation_cache()
rate, compile_s = bench_mpc._throughput(pw.plant.make("jax"), {batch}, {seconds}, 2)
print(json.dumps({{"steps_per_s": rate, "compile_s": compile_s}}))
"""


def _run(cmd: list[str], env: dict, cwd: str) -> tuple[float, str]:
    """Wall seconds and stdout of one child; a failure raises with its stderr's tail."""
    start = time.perf_counter()
    proc = subprocess.run(cmd, env=env, cwd=cwd, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[:4])} failed: {proc.stderr[-2000:]}")
    return wall, proc.stdout


def _last_json(text: str) -> dict:
    return json.loads(text.strip().splitlines()[-1])


def one_round(setting: str, args, work: Path) -> dict:
    """Every figure of one setting, from an empty cache."""
    cache = work / f"{setting}-{time.monotonic_ns()}"
    env = dict(os.environ, PIWAN_JAX_CACHE=str(cache / "xla"), PIWAN_XLA_DEFAULTS="1")
    env["XLA_FLAGS"] = " ".join(SETTINGS[setting])
    cli = [sys.executable, "-m", "piwan_jax.cli"]
    out: dict = {"setting": setting}
    if args.demo:
        demo = [*cli, "demo", "--json", "--out", ""]
        demo += [] if args.demo_seconds is None else ["--seconds", str(args.demo_seconds)]
        out["demo_cold_s"], _ = _run(demo, env, str(work))
        out["demo_warm_s"], text = _run(demo, env, str(work))
        out["demo"] = _last_json(text)
    track = [*cli, "track", "--controller", "pi-wan", "--trajectory", "warped_ellipse"]
    track += ["--wind", "5,0", "--seconds", str(args.track_seconds), "--json"]
    out["track_cold_s"], _ = _run(track, env, str(work))
    out["track_warm_s"], text = _run(track, env, str(work))
    out["track_rmse"] = _last_json(text)["rmse"]
    loop = _LOOP.format(here=str(HERE), batch=args.batch, seconds=args.loop_seconds)
    _, text = _run([sys.executable, "-c", loop], env, str(work))
    out["loop"] = _last_json(text)
    if not args.sweep:
        return out
    sweep = [sys.executable, str(HERE / "bench_sweep.py"), "--json", "--controllers", "nom"]
    sweep += ["--step-costs", "", "--seconds", str(args.sweep_seconds), "--repeats", "2"]
    _, text = _run(sweep, env, str(work))
    record = _last_json(text)
    out["sweep_first_wall_s"] = record["first_pass"]["wall_s"]
    out["sweep_warm_steps_per_s"] = record["warm_pass"]["steps_per_s"]
    return out


def _medians(rounds: list[dict]) -> dict:
    keys = ("demo_cold_s", "demo_warm_s", "track_cold_s", "track_warm_s")
    keys += ("sweep_first_wall_s", "sweep_warm_steps_per_s")
    out = {}
    for key in keys:
        values = [r[key] for r in rounds if key in r]
        if values:
            out[key] = round(statistics.median(values), 3)
    out["loop_steps_per_s"] = round(statistics.median(r["loop"]["steps_per_s"] for r in rounds))
    out["loop_compile_s"] = round(statistics.median(r["loop"]["compile_s"] for r in rounds), 2)
    return out


def run(args) -> dict:
    settings = [s for s in args.settings.split(",") if s]
    for s in settings:
        if s not in SETTINGS:
            raise ValueError(f"--settings: unknown setting {s!r}; choose from {sorted(SETTINGS)}")
    rounds: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        for index in range(args.rounds):
            for setting in settings:  # alternating: a drift of the machine hits every setting
                rounds.append({"round": index + 1, **one_round(setting, args, Path(tmp))})
    return {
        "rounds": rounds,
        "median": {s: _medians([r for r in rounds if r["setting"] == s]) for s in settings},
        "flags": {s: list(SETTINGS[s]) for s in settings},
        "setup": {
            "demo_seconds": args.demo_seconds if args.demo else None,
            "track_seconds": args.track_seconds,
            "loop_batch": args.batch,
            "loop_seconds": args.loop_seconds,
            "sweep_seconds": args.sweep_seconds if args.sweep else None,
        },
        "machine": {"cpu_count": os.cpu_count(), "processor": platform.machine()},
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object (default)")
    parser.add_argument("--settings", default=",".join(SETTINGS), help="comma-separated")
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds")
    parser.add_argument("--demo", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument("--demo-seconds", type=float, default=None, help="default: the demo's")
    parser.add_argument("--track-seconds", type=float, default=20.0)
    parser.add_argument("--batch", type=int, default=1024, help="episodes of the batched loop")
    parser.add_argument("--loop-seconds", type=float, default=2.0)
    parser.add_argument("--sweep", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument("--sweep-seconds", type=float, default=10.0)
    args = parser.parse_args(argv)
    if args.rounds < 1:
        parser.error("--rounds must be at least 1")
    print(json.dumps(run(args)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
