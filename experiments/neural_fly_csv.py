"""Neural-Fly's flight logs to ``piwan import``'s CSV.

    python experiments/neural_fly_csv.py FLIGHT.csv [FLIGHT.csv ...] --out flights.csv --json
    piwan import flights.csv --out data/nf/train.npz

Neural-Fly (O'Connell et al., "Neural-Fly enables rapid learning for agile flight in strong
winds", Science Robotics 7(66), 2022; github.com/aerorobotics/neural-fly) logs its figure-8
flights at 50 Hz in a CSV whose cells hold lists: ``t, p, p_d, v, v_d, q, R, w, T_sp, q_sp,
hover_throttle, fa, pwm``. Its world frame is z up and ``R`` is the body-to-world rotation, the
frames of ``piwan import``; the mapping:

* position ``p``, velocity ``v``, the set-point ``p_d`` (``px_d, py_d, pz_d``) as they are;
* the attitude from ``R`` (its quaternion ``q`` is the same rotation, scalar last);
* the mass-normalised thrust ``g * T_sp / hover_throttle`` (m/s^2): the throttle set-point over
  the throttle that hovers the vehicle, times gravity;
* the body rates from the measured ``w`` (rad/s): these logs have no rate set-point;
* ``fa`` (the residual force Neural-Fly learns) is neither a label nor a feature: the importer
  derives the acceleration from the velocity, as for any log without one.

Every input file is one flight (``episode`` 0, 1, ... in the order given); the JSON answer
names them. The data's licence allows personal and educational use only: convert it on your
machine, do not commit or ship it.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

from piwan_jax.logs import rows as rows_lib
from piwan_jax.model import nominal

COLUMNS = ("t", "p", "p_d", "v", "R", "w", "T_sp", "hover_throttle")


def _cells(text: str) -> np.ndarray:
    try:
        return np.asarray(json.loads(text), dtype=float).reshape(-1)
    except (TypeError, ValueError) as err:
        raise ValueError(f"a cell is not a number or a list of numbers: {text[:40]!r}") from err


def quaternion_of(rot: np.ndarray) -> np.ndarray:
    """``(w, x, y, z)`` ``(N, 4)`` of rotation matrices ``rot (N, 3, 3)``, ``w >= 0`` (the
    largest of the four candidates' square roots first, for accuracy at every angle: a log's
    yaw may be anywhere, where ``nominal.rot_to_quat``'s trace branch, kept smooth for the
    flight's Jacobians, is not accurate)."""
    rot = np.asarray(rot, dtype=float)
    tr = np.trace(rot, axis1=1, axis2=2)
    cand = np.stack(
        [1 + tr, 1 + 2 * rot[:, 0, 0] - tr, 1 + 2 * rot[:, 1, 1] - tr, 1 + 2 * rot[:, 2, 2] - tr],
        axis=1,
    )
    best = np.argmax(cand, axis=1)
    q = np.zeros((len(rot), 4))
    for i, k in enumerate(best):
        r = rot[i]
        s = 2.0 * np.sqrt(max(cand[i, k], 1e-12))
        if k == 0:
            q[i] = [
                s / 4,
                (r[2, 1] - r[1, 2]) / s,
                (r[0, 2] - r[2, 0]) / s,
                (r[1, 0] - r[0, 1]) / s,
            ]
        elif k == 1:
            q[i] = [
                (r[2, 1] - r[1, 2]) / s,
                s / 4,
                (r[0, 1] + r[1, 0]) / s,
                (r[0, 2] + r[2, 0]) / s,
            ]
        elif k == 2:
            q[i] = [
                (r[0, 2] - r[2, 0]) / s,
                (r[0, 1] + r[1, 0]) / s,
                s / 4,
                (r[1, 2] + r[2, 1]) / s,
            ]
        else:
            q[i] = [
                (r[1, 0] - r[0, 1]) / s,
                (r[0, 2] + r[2, 0]) / s,
                (r[1, 2] + r[2, 1]) / s,
                s / 4,
            ]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return np.where(q[:, :1] < 0, -q, q)


def read_flight(path) -> dict:
    """One Neural-Fly log as arrays: ``t (N,)``, ``states (N, 10)``, ``inputs (N, 4)``,
    ``setpoint (N, 3)``."""
    path = Path(path)
    with path.open(newline="") as f:
        table = list(csv.DictReader(f))
    if not table:
        raise ValueError(f"{path}: no rows")
    missing = [c for c in COLUMNS if c not in table[0]]
    if missing:
        raise ValueError(f"{path}: not a Neural-Fly log, missing the columns {missing}")

    def col(name, width):
        out = np.stack([_cells(r[name]) for r in table])
        if out.shape[1] != width:
            raise ValueError(f"{path}: column {name} has {out.shape[1]} numbers, not {width}")
        return out

    rot = col("R", 9).reshape(-1, 3, 3)
    hover = col("hover_throttle", 1)[:, 0]
    if not np.all(hover > 0):
        raise ValueError(f"{path}: hover_throttle must be positive")
    thrust = nominal.GRAVITY * col("T_sp", 1)[:, 0] / hover
    states = np.concatenate([col("p", 3), quaternion_of(rot), col("v", 3)], axis=1)
    inputs = np.concatenate([thrust[:, None], col("w", 3)], axis=1)
    return {"t": col("t", 1)[:, 0], "states": states, "inputs": inputs,
            "setpoint": col("p_d", 3)}  # fmt: skip


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("logs", nargs="+", help="Neural-Fly flight CSVs, one flight each")
    parser.add_argument("--out", required=True, help="the CSV piwan import reads")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    flights = [read_flight(p) for p in args.logs]
    episode = np.concatenate([np.full(len(f["t"]), i) for i, f in enumerate(flights)])
    path = rows_lib.write_csv(
        args.out,
        np.concatenate([f["t"] for f in flights]),
        np.concatenate([f["states"] for f in flights]),
        np.concatenate([f["inputs"] for f in flights]),
        setpoint=np.concatenate([f["setpoint"] for f in flights]),
        episode=episode,
    )
    out = {
        "csv": str(path),
        "flights": {str(i): Path(p).name for i, p in enumerate(args.logs)},
        "rows": int(len(episode)),
        "seconds": [round(float(f["t"][-1] - f["t"][0]), 2) for f in flights],
    }
    print(json.dumps(out) if args.json else "\n".join(f"{k}: {v}" for k, v in out.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
