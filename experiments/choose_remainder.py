"""pi-wan-physics' size, λ and epochs, chosen on held-out training episodes only.

    python experiments/choose_remainder.py --data data/full/train.npz --json

Trains the remainder (``piwan_jax.learn.train_remainder.fit``) against the shipped coefficients
for each hidden size x λ of the grid, on the training episodes of the dataset, and reports what
each
leaves on the held-out ones (the acceleration in m/s^2, the roll/pitch/yaw rate offsets in
rad/s) and the epoch of its best validation loss. The test trajectories and winds are never
read. Also the shipped models' largest output per component at 1-3x their envelope's
largest airspeed, bounded and unbounded (what the bound does). Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time

from piwan_jax.base import defaults
from piwan_jax.control import controllers, layout
from piwan_jax.estimators import aero_filter, identify, remainder
from piwan_jax.learn import dataset as data_lib
from piwan_jax.learn import train_remainder


def _sizes(text: str) -> list[tuple[int, ...]]:
    return [tuple(int(w) for w in part.split("x")) for part in text.split(",") if part]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="data/full/train.npz")
    parser.add_argument("--sizes", default="16x16,32x32,64x64", help="hidden widths, WxW,...")
    parser.add_argument("--lams", default="0,0.1,1", help="λ values")
    parser.add_argument("--epochs", type=int, default=30)
    parser.add_argument("--steps-per-epoch", type=int, default=200)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    dataset = data_lib.load(args.data)
    found = identify.read(layout.shipped_root() / identify.FILE)["identified"]
    prior = aero_filter.Coefficients.from_record(found)
    rows, results = [], []
    for hidden in _sizes(args.sizes):
        for lam in (float(v) for v in args.lams.split(",") if v):
            cfg = train_remainder.RemainderConfig(
                hidden=hidden, lam=lam, epochs=args.epochs, steps_per_epoch=args.steps_per_epoch
            )
            start = time.perf_counter()
            _, report = train_remainder.fit(dataset, prior, cfg)
            val = report["history"]["val"]
            entry = {
                "hidden": list(hidden),
                "lam": lam,
                "val_rmse_accel": report["val_rmse_with_remainder"],
                "val_rmse_per_output": report["val_rmse_with_remainder_per_output"],
                "best_epoch": int(min(range(len(val)), key=val.__getitem__)) + 1,
                "wall_s": round(time.perf_counter() - start, 1),
            }
            results.append(entry)
            per = entry["val_rmse_per_output"]
            rows.append([
                "x".join(map(str, hidden)), f"{lam:g}", f"{entry['val_rmse_accel']:.4f}",
                " / ".join(f"{v:.4f}" for v in per[3:]) if len(per) > 3 else "-",
                str(entry["best_epoch"]),
            ])  # fmt: skip
    shipped = {}
    for aero in ("basic", "full"):
        where = controllers.model_directory(defaults.PHYSICS_VARIANT, aero=aero)
        model, _, record = remainder.load(where)
        speed = record["report"]["largest_airspeed"]
        shipped[aero] = {
            "model": str(where.relative_to(layout.shipped_root().parent)),
            "largest_airspeed": speed,
            "limit": record["report"]["limit"],
            "beyond_envelope": remainder.beyond_envelope(model, speed),
        }
    out = {
        "command": "python experiments/choose_remainder.py "
        + shlex.join(sys.argv[1:] if argv is None else list(argv)),
        "dataset": args.data,
        "aero": dataset.aero,
        "law_val_rmse_per_output": report["val_rmse_law_per_output"],
        "results": results,
        # the shipped models' largest |g| per output at 1-3x their training envelope's
        # largest airspeed, with the bound (clip) and without it (none)
        "shipped": shipped,
        # the table of docs/results.md (experiments/check_docs.py, kind=rows)
        "columns": ["hidden", "λ", "accel left [m/s^2]", "rate offsets left [rad/s]", "best epoch"],
        "rows": rows,
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
