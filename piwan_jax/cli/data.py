"""``piwan collect`` and ``piwan import``: datasets, flown or read from flight logs."""

from __future__ import annotations

import argparse
import json
import time

from piwan_jax.base import defaults
from piwan_jax.cli.common import (
    _add_sensing_args,
    _emit,
    _floats,
    _names,
    _non_negative,
    _positive,
    _sensing_json,
)


def _setup_collect(sub) -> None:
    collect = sub.add_parser(
        "collect",
        help="fly Nom-MPC over a wind grid and save the training dataset",
        description="Nom-MPC flies the training trajectories on the plant over a wind grid in "
        "one vmapped sweep; writes NAME.npz and its NAME.json sidecar atomically.",
    )
    collect.add_argument("--out", default="data/train.npz")
    collect.add_argument("--wind-x", type=_floats, default=defaults.TRAIN_WIND_X, metavar="LIST")
    collect.add_argument("--wind-y", type=_floats, default=defaults.TRAIN_WIND_Y, metavar="LIST")
    collect.add_argument(
        "--trajectories",
        type=_names,
        default=defaults.TRAINING_TRAJECTORIES,
        metavar="LIST",
    )
    collect.add_argument("--gust", type=_non_negative, default=0.0, metavar="SIGMA")
    collect.add_argument("--seconds", type=_positive, default=defaults.EPISODE_SECONDS)
    collect.add_argument(
        "--backend", choices=defaults.PLANT_BACKENDS, default=defaults.DEFAULT_BACKEND
    )
    collect.add_argument("--seed", type=int, default=0)
    collect.add_argument("--json", action="store_true")
    _add_sensing_args(collect)
    collect.set_defaults(func=_cmd_collect)


def _cmd_collect(args) -> int:
    from piwan_jax.learn import collect, dataset

    cfg = collect.CollectConfig(
        wind_x=args.wind_x,
        wind_y=args.wind_y,
        trajectories=args.trajectories,
        gust=args.gust,
        seconds=args.seconds,
        backend=args.backend,
        aero=args.aero,
        rate_loop=args.rate_loop,
        seed=args.seed,
        sensing=args.sensing,
        sensing_set=args.sensing_set,
        sensing_seed=args.sensing_seed,
    )
    start = time.perf_counter()
    data = collect.collect(cfg, progress=not args.json)
    path = dataset.save(data, args.out)
    out = {
        "dataset": str(path),
        "episodes": data.num_episodes,
        "steps": data.steps,
        "wall_s": round(time.perf_counter() - start, 1),
        "nominal_rmse": float(((data.label_truth - data.nominal) ** 2).sum(-1).mean() ** 0.5),
        "sensing": _sensing_json(args),
    }
    return _emit(args, out, f"wrote {path}: {out}")


def _add_log_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--segment-seconds",
        type=_positive,
        default=5.0,
        help="length of the equal episodes a log's flights are cut into",
    )
    p.add_argument(
        "--hover-thrust", type=_positive, default=None,
        help="ULog, ROS bag: the normalised thrust (0..1) that hovers the vehicle; a ULog "
        "without hover_thrust_estimate or MPC_THR_HOVER, and every bag, needs it",
    )  # fmt: skip
    p.add_argument(
        "--topic", action="append", default=[], metavar="KEY=NAME",
        help="ULog: read KEY (position, attitude, rates, hover, landed, status, reference) "
        "from topic NAME; ROS bag: KEY (odometry, pose, twist, command, state, "
        "extended_state, accel, reference) from topic NAME",
    )  # fmt: skip


def _setup_import_csv(sub) -> None:
    imp = sub.add_parser(
        "import",
        aliases=["import-csv"],
        help="turn a flight log (CSV, PX4 ULog, ROS bag) into a training dataset",
        description="Read a flight log: a CSV with columns t, px, py, pz, qw, qx, qy, qz, vx, "
        "vy, vz, thrust (m/s^2, mass-normalised), wx, wy, wz (rad/s), optionally ax, ay, az "
        "(measured acceleration), wind_x, wind_y, wind_z, px_d, py_d, pz_d (the logged "
        "position set-point) and episode; a PX4 ULog (.ulg); or a ROS 1 / ROS 2 bag (.bag, "
        ".db3, .mcap or a bag directory: nav_msgs/Odometry and mavros_msgs/AttitudeTarget). "
        "ULog and bags need pip install 'piwan_jax[logs]'; their estimate, commanded rates "
        "and thrust are turned into ENU/FLU, armed and airborne rows only. "
        "Resample to the control period, derive acceleration labels by Savitzky-Golay "
        "differentiation when absent, cut into equal episodes and write DATASET.npz + .json "
        "like `piwan collect`. import-csv is the same command.",
    )
    imp.add_argument("file", help="the flight log (.csv, .ulg, .bag, .db3, .mcap, bag folder)")
    imp.add_argument("--out", required=True, help="dataset path (.npz)")
    imp.add_argument(
        "--dt", type=_positive, default=defaults.CONTROL_DT, help="control period to resample to"
    )
    imp.add_argument(
        "--smooth-window",
        type=int,
        default=9,
        help="samples of the Savitzky-Golay fit for derived labels (1: none)",
    )
    _add_log_args(imp)
    imp.add_argument("--json", action="store_true")
    imp.set_defaults(func=_cmd_import_csv)


def _cmd_import_csv(args) -> int:
    from piwan_jax import logs
    from piwan_jax.learn import dataset as dataset_lib

    dataset = logs.read_log(
        args.file, dt=args.dt, segment_seconds=args.segment_seconds,
        smooth_window=args.smooth_window, hover_thrust=args.hover_thrust, topics=args.topic,
    )  # fmt: skip
    path = dataset_lib.save(dataset, args.out)
    meta = json.loads(dataset.meta)
    out = {
        "dataset": str(path),
        "episodes": dataset.num_episodes,
        "steps": dataset.steps,
        "flights": meta["flights"],
        "labels": meta["config"]["labels"],
        "nominal_rmse": float(((dataset.accel - dataset.nominal) ** 2).sum(-1).mean() ** 0.5),
    }
    if "log" in meta:  # a ULog or a bag: what was read and how (a CSV's answer as it was)
        out["log"] = {k: v for k, v in meta["log"].items() if k != "sha256"}
    return _emit(args, out, f"wrote {path}: {out}")
