"""Check that the shipped adaptation parameters reproduce the README's disturbance matrix.

    python experiments/check_adaptation.py --json

Re-flies cells of the disturbance matrix (``piwan_jax.evaluation.tracking.disturbance_matrix``; by
default ``pi-wan-adaptive`` and ``dob`` under ``mocap``, every disturbance and trajectory,
3 sensing seeds, the MJX plant, 20 s) with the parameters shipped in ``checkpoints/`` and
compares each cell's mean RMSE with the record the README quotes (``docs/records/matrix.json``,
written by ``piwan evaluate --matrix --json``). Prints one JSON object: the cells compared,
the largest relative difference and ``ok`` (within ``--tolerance``); exit status 1 when not.
``--write-record`` stores this run as the record instead (for a new record or a test).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import piwan_jax as pw
from piwan_jax.base import defaults, io
from piwan_jax.evaluation import tracking as evaluate

DEFAULT_RECORD = Path(__file__).resolve().parents[1] / "docs" / "records" / "matrix.json"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--record", default=str(DEFAULT_RECORD))
    parser.add_argument("--sensing", choices=defaults.SENSING_PROFILES, default="mocap")
    parser.add_argument("--controllers", default="pi-wan-adaptive,dob")
    parser.add_argument("--trajectories", default=",".join(evaluate.MATRIX_TRAJECTORIES))
    parser.add_argument("--disturbances", default=",".join(evaluate.matrix_disturbances()))
    parser.add_argument("--sensing-seeds", default="0,1,2")
    parser.add_argument("--backend", choices=defaults.PLANT_BACKENDS, default="mjx")
    parser.add_argument("--seconds", type=float, default=None, help="default: 20 s")
    parser.add_argument("--tolerance", type=float, default=0.02, help="relative, per cell")
    parser.add_argument("--write-record", action="store_true")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    names = tuple(c for c in args.controllers.split(",") if c)
    trajs = tuple(t for t in args.trajectories.split(",") if t)
    wanted = [d for d in args.disturbances.split(",") if d]
    unknown = set(wanted) - set(evaluate.matrix_disturbances())
    if unknown:
        parser.error(f"unknown disturbances {sorted(unknown)}")
    seeds = tuple(int(s) for s in args.sensing_seeds.split(","))
    start = time.perf_counter()
    table = evaluate.disturbance_matrix(
        names, sensings=(args.sensing,), trajectory_names=trajs,
        plant=pw.plant.make(args.backend), seconds=args.seconds, progress=False,
        sensing_seeds=seeds,
    )  # fmt: skip
    rows = table["rows"][args.sensing]
    out = {"record": args.record, "sensing": args.sensing, "compared": 0, "cells": []}
    if args.write_record:
        io.write_text(args.record, json.dumps(table) + "\n")
    else:
        with open(args.record) as f:
            recorded = json.load(f)["rows"].get(args.sensing, {})
        for name in names:
            for d in wanted:
                for t in trajs:
                    want = recorded.get(name, {}).get(d, {}).get(t)
                    if want is None:
                        continue
                    got = rows[name][d][t]["mean"]
                    rel = abs(got - want["mean"]) / max(want["mean"], 1e-12)
                    out["cells"].append([name, d, t, want["mean"], got, rel])
        out["compared"] = len(out["cells"])
    rels = [c[-1] for c in out["cells"]]
    out["max_relative_difference"] = max(rels) if rels else 0.0
    out["ok"] = bool(out["max_relative_difference"] <= args.tolerance)
    out["wall_s"] = round(time.perf_counter() - start, 1)
    verdict = "ok" if out["ok"] else "DIFFERENT"
    text = f"{out['compared']} cells, max rel. diff {out['max_relative_difference']:.4f}: {verdict}"
    print(json.dumps(out) if args.json else text)
    return 0 if out["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
