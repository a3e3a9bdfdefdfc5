"""Issue 45's table: three cases under ``full`` with the actuator model and ``mocap``
sensing, each controller on both body-rate loops (``--rate-loop p`` and ``pid``).

    python experiments/rate_loop_table.py --json > docs/records/rate_loop_table.json

Every cell is one ``piwan track`` run, in this process, exactly as the command line gives
it (``--controller C --trajectory T --wind W --gust G --seconds 20 --backend mjx --aero full
--rate-loop R --actuator-model --sensing mocap --json``); pi-wan-physics flies the model the
lookup rule finds for the rate loop (``checkpoints/full/pid/pi-wan-physics`` under the PID).
Prints one JSON object: every run's answer and the table (``columns``, ``rows``).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import platform
import shlex
import sys

import jax

from piwan_jax import cli

CASES = (("warped_ellipse", "5,0", 0.0), ("fast_circle", "5,0", 0.0), ("lemniscate_e", "3,1", 1.5))
CONTROLLERS = ("dob", "physics-dob", "pi-wan-physics", "oracle")


def track(controller, trajectory, wind, gust, loop, args) -> dict:
    argv = [
        "track", "--controller", controller, "--trajectory", trajectory, "--wind", wind,
        "--gust", str(gust), "--seconds", str(args.seconds), "--backend", args.backend,
        "--aero", "full", "--rate-loop", loop, "--actuator-model", "--sensing", "mocap",
        "--json",
    ]  # fmt: skip
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        cli.main(argv)
    answer = json.loads(out.getvalue().strip().splitlines()[-1])
    return {"command": "piwan " + shlex.join(argv), "rmse": answer["rmse"],
            "max_error": answer["max_error"], "fallbacks": answer["mpc_fallbacks"]}  # fmt: skip


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--backend", default="mjx", choices=("mjx", "jax"))
    parser.add_argument("--controllers", default=",".join(CONTROLLERS))
    parser.add_argument("--cases", type=int, default=len(CASES), help="the first N cases")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    names = [n for n in args.controllers.split(",") if n]
    runs, rows = [], []
    for trajectory, wind, gust in CASES[: args.cases]:
        for loop in ("p", "pid"):
            cells = {n: track(n, trajectory, wind, gust, loop, args) for n in names}
            runs += [{"trajectory": trajectory, "wind": wind, "gust": gust, "rate_loop": loop,
                      "controller": n, **c} for n, c in cells.items()]  # fmt: skip
            case = f"{trajectory}, wind ({wind})" + (f" + gusts {gust:g}" if gust else "")
            rows.append([case, loop, *(f"{cells[n]['rmse']:.3f}" for n in names)])
    out = {
        "command": "python experiments/rate_loop_table.py "
        + shlex.join(sys.argv[1:] if argv is None else list(argv)),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, jax {jax.__version__}",
        "runs": runs,
        # the table of docs/results.md (experiments/check_docs.py, kind=rows)
        "columns": ["case", "rate loop", *(f"{n} [m]" for n in names)],
        "rows": rows,
    }
    print(json.dumps(out) if args.json else "\n".join(" | ".join(r) for r in rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
