"""The moment estimate (``estimators.moment``): its design chosen on the training cells, then
what it buys each estimator on unseen cells, beside the oracle.

    python experiments/check_moment.py --json [--write] [--out docs/records/moment.json]

Every flight is on ``--aero`` (``full`` by default: the law with an aerodynamic moment),
the twin with the PID rate loop, ``--sensing`` (``mocap``), the actuator model on, each
controller at its searched weights (``checkpoints/weights.json``, ``weights="tuned"``).

1. **The choice** (training cells: the five training trajectories in
   ``search_weights.EVAL_WINDS``, 20 s): each ``--sigmas`` value of the observer's
   ``moment_sigma`` (its bandwidth) flown by every ``--controllers`` estimator with the
   moment estimate; the one with the lowest mean RMSE over them is chosen.
2. **The report** (unseen cells: every trajectory in ``defaults.TEST_WINDS``, winds off the
   training grid): each controller without and with the moment estimate at the chosen
   design, and the oracle (told the plant's moment, the floor): the ratio with / without
   and the fraction of the gap to the oracle the estimate closes.

``--write`` stores the choice as the root's ``moment.json`` (``--models``; the shipped
checkpoints by default), which ``moment_estimate="on"`` then flies, with each controller's
better setting on the training cells of this law (``"controllers"``), which
``moment_estimate="best"`` (the default) flies.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import sys
import time

import jax
import numpy as np

import piwan_jax as pw
from piwan_jax.base import defaults, io
from piwan_jax.control import settings_files
from piwan_jax.model import trajectories

try:  # imported as experiments.check_moment (tests) or run as a script
    from experiments import search_weights
except ImportError:
    import search_weights

SIGMAS = (0.3, 1.0, 3.0, 10.0)  # rad/s^2/sqrt(s), the moment's random walk


def _floats(text: str) -> tuple[float, ...]:
    return tuple(float(v) for v in text.split(",") if v)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--controllers", default="dob,physics-dob")
    parser.add_argument("--sigmas", type=_floats, default=SIGMAS)
    parser.add_argument("--aero", choices=pw.model.vehicle.AERO, default="full")
    parser.add_argument("--sensing", choices=defaults.SENSING_PROFILES, default="mocap")
    parser.add_argument("--seconds", type=float, default=None, help="default: 20 s")
    parser.add_argument("--trajectories", default=",".join(trajectories.TRAINING))
    parser.add_argument("--report-trajectories", default=",".join(trajectories.names()))
    parser.add_argument("--models", default=None, help="checkpoint root (read; --write's)")
    parser.add_argument("--write", action="store_true", help="write the choice to moment.json")
    parser.add_argument("--out", default=None, help="also write the record here (atomic)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    names = [c for c in args.controllers.split(",") if c]
    for n in names:
        pw.control.registry.check(n)
        if pw.control.registry.term_of(n) == "oracle":
            parser.error("--controllers: the oracle is flown as the floor, not with an estimate")
    if not args.sigmas or min(args.sigmas) <= 0:
        parser.error("--sigmas must be positive numbers")
    trajs = [t for t in args.trajectories.split(",") if t]
    if not set(trajs) <= set(trajectories.TRAINING):
        parser.error("--trajectories must be training trajectories (the rest are for reporting)")
    report_trajs = [t for t in args.report_trajectories.split(",") if t]
    plant = pw.plant.make("jax", aero=args.aero)
    train = [(n, w) for n in trajs for w in search_weights.EVAL_WINDS]
    report = [(n, w) for n in report_trajs for w in defaults.TEST_WINDS]
    start_all = time.perf_counter()

    def fly(name, cells, moment="off", observer=None):
        kw = dict(
            plant=plant, seconds=args.seconds, models_dir=args.models, sensing=args.sensing,
            sensing_seeds=[0] * len(cells), actuator_model="on",
        )  # fmt: skip
        if observer is None:
            result = pw.closed_loop.track_many(
                name, [n for n, _ in cells], [w for _, w in cells], moment_estimate=moment, **kw
            )
        else:  # a candidate design: the spec resolved, its observer replaced
            spec = pw.control.controllers.resolve(
                name, plant, models_dir=args.models, sensing=args.sensing,
                actuator_model="on", moment_estimate="on",
            )  # fmt: skip
            ctrl = pw.control.controllers.build(spec, plant).replace(moment=observer)
            scs = [pw.loop.scenarios.scenario(n, w) for n, w in cells]
            result = pw.closed_loop.run(
                plant, ctrl, scs, seconds=args.seconds, sensing=args.sensing
            )
        jax.clear_caches()  # each controller's graphs are its own: memory stays bounded
        return float(np.mean(np.asarray(result.rmse))), float(np.max(result.max_error))

    choice_rows = []
    for sigma in args.sigmas:
        observer = pw.estimators.moment.MomentObserver(moment_sigma=sigma)
        row = {"moment_sigma": sigma}
        for n in names:
            row[n] = fly(n, train, observer=observer)[0]
        row["mean"] = float(np.mean([row[n] for n in names]))
        choice_rows.append(row)
        if not args.json:
            print(f"moment_sigma {sigma:g}: " + ", ".join(f"{n} {row[n]:.4f}" for n in names))
    best = min(choice_rows, key=lambda r: r["mean"])
    observer = pw.estimators.moment.MomentObserver(moment_sigma=best["moment_sigma"])
    off_train = {n: fly(n, train)[0] for n in names}
    # each controller's better setting on the training cells, at the chosen design
    better = {
        n: {"off": off_train[n], "on": best[n], "best": "on" if best[n] <= off_train[n] else "off"}
        for n in names
    }

    report_rows = {}
    oracle, oracle_max = fly("oracle", report)
    for n in names:
        off, off_max = fly(n, report)
        on, on_max = fly(n, report, observer=observer)
        gap = off - oracle
        report_rows[n] = {
            "off": off, "on": on, "off_max": off_max, "on_max": on_max, "on_vs_off": on / off,
            "gap_closed": (off - on) / gap if gap > 0 else None,
        }  # fmt: skip
    command = "python experiments/check_moment.py " + shlex.join(
        sys.argv[1:] if argv is None else list(argv)
    )
    record = {
        "table": "moment",
        "command": command,
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, jax {jax.__version__}",
        "aero": args.aero,
        "sensing": args.sensing,
        "train_cells": [[n, list(w)] for n, w in train],
        "report_cells": [[n, list(w)] for n, w in report],
        "choice": {
            "rows": choice_rows,
            "moment_sigma": best["moment_sigma"],
            "training_off": off_train,
        },
        "controllers": {args.aero: better},  # fmt: skip
        "report": {"oracle": oracle, "oracle_max": oracle_max, "controllers": report_rows},
        "observer": {
            "moment_sigma": observer.moment_sigma,
            "gyro_sigma": observer.gyro_sigma,
            "integral_sigma": observer.integral_sigma,
            "torque_sigma": observer.torque_sigma,
        },  # fmt: skip
        "columns": [
            "controller",
            "without [m]",
            "with [m]",
            "with / without",
            "gap to the oracle closed",
            "oracle [m]",
        ],  # fmt: skip
        "rows": [
            [
                n,
                f"{r['off']:.4f}",
                f"{r['on']:.4f}",
                f"{r['on_vs_off']:.2f}",
                "-" if r["gap_closed"] is None else f"{r['gap_closed']:.0%}",
                f"{oracle:.4f}",
            ]
            for n, r in report_rows.items()
        ],  # fmt: skip
        "wall_s": round(time.perf_counter() - start_all, 1),
    }
    if args.write:
        path = pw.control.layout.checkpoint_root(args.models) / settings_files.MOMENT_FILE
        current = settings_files.read(path, "the moment observer's design")
        tables = {**current.get("controllers", {}), **record["controllers"]}
        kept = ("observer", "command", "machine", "choice")
        settings_files.write(path, {**{key: record[key] for key in kept}, "controllers": tables})
        record["written"] = str(path)
    if args.out:
        io.write_text(args.out, json.dumps(record, indent=1) + "\n")
    if args.json:
        print(json.dumps(record))
    else:
        for row in record["rows"]:
            print(" | ".join(row))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
