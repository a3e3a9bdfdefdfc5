"""A simulated flight written as a ROS bag, MAVROS's topics, for trying `piwan import` and
`piwan evaluate --flight` on a bag whose truth is known.

    python experiments/write_sample_bag.py --out data/sim_bag --json

Nom-MPC flies a trajectory in a steady wind on the twin plant (``closed_loop.track``); the
flight is written by ``rosbag.write_bag`` (ROS 2, MCAP, or ROS 1 with ``--ros1``) with the
reference as ``/reference``. Prints the flight's own tracking RMSE, which ``piwan evaluate
--flight`` of the bag recovers over the steps its segments hold.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

import piwan_jax as pw
from piwan_jax.logs import rosbag

T0 = 1.7e9  # s: a ROS-like epoch stamp for the first message


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, help="the bag (a folder; a .bag file with --ros1)")
    parser.add_argument("--trajectory", default="lemniscate_e")
    parser.add_argument("--wind", default="4,1", help="x,y m/s")
    parser.add_argument("--seconds", type=float, default=12.0)
    parser.add_argument("--hover-thrust", type=float, default=0.45)
    parser.add_argument("--ros1", action="store_true")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    wx, wy = (float(v) for v in args.wind.split(","))
    flight = pw.closed_loop.track(
        "nom", pw.trajectories.get(args.trajectory), pw.wind.constant(wx, wy),
        plant=pw.plant.make("jax"), seconds=args.seconds,
    )  # fmt: skip
    path = rosbag.write_bag(
        args.out, T0 + np.asarray(flight.times, float), np.asarray(flight.states, float),
        np.asarray(flight.inputs, float), hover_thrust=args.hover_thrust,
        setpoint=np.asarray(flight.references, float), ros1=args.ros1,
    )  # fmt: skip
    out = {
        "bag": str(path),
        "format": "rosbag1" if args.ros1 else "rosbag2 (mcap)",
        "flight": {
            "controller": "nom",
            "plant": "jax",
            "trajectory": args.trajectory,
            "wind": [wx, wy],
            "seconds": args.seconds,
            "steps": int(flight.times.shape[0]),
            "rmse": float(flight.rmse),
            "max_error": float(flight.max_error),
        },  # fmt: skip
        "hover_thrust": args.hover_thrust,
        "import": f"piwan import {path} --hover-thrust {args.hover_thrust} "
        "--topic reference=/reference --out DATASET.npz",
    }
    print(json.dumps(out) if args.json else json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
