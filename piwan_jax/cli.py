"""The ``piwan`` command. Nothing in the library imports this module."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from piwan_jax import defaults


class _Parser(argparse.ArgumentParser):
    """Bad arguments exit 2 with one line that says what to fix (argparse prints usage too)."""

    def error(self, message: str):  # noqa: D401 - argparse's hook
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _emit(args, out: dict, text) -> int:
    """Print ``out`` as one JSON object with ``--json``, else the human-readable ``text`` (a
    string or a list of lines), followed by the figure written, if any."""
    from piwan_jax import hosts

    lines = [text] if isinstance(text, str) else list(text)
    if "figure" in out:
        lines.append(f"  figure: {out['figure']}")
    if getattr(args, "aero", None) is not None:
        out.setdefault("aero", args.aero)  # every answer says which plant flew
    if hosts.is_main():  # over several processes, one copy of the answer
        print(json.dumps(out) if getattr(args, "json", False) else "\n".join(lines))
    return 0


def _parse_wind(text: str) -> tuple[float, float, float]:
    try:
        parts = [float(p) for p in text.split(",")]
    except ValueError:
        parts = []
    if len(parts) not in (2, 3) or not all(abs(p) < float("inf") for p in parts):
        raise argparse.ArgumentTypeError(
            f"--wind takes VX,VY or VX,VY,VZ in m/s (e.g. 5,0), got {text!r}"
        )
    return (parts[0], parts[1], parts[2] if len(parts) == 3 else 0.0)


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def _non_negative(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not value >= 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return value


_MODELS_HELP = (
    f"directory of VARIANT/ models (default ${defaults.CHECKPOINTS_ENV}, else the shipped "
    "checkpoints)"
)


def _add_models_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--models", default=None, metavar="DIR", help=_MODELS_HELP)


def _add_reference_arg(p: argparse.ArgumentParser, default=defaults.DEFAULT_REFERENCE) -> None:
    p.add_argument(
        "--reference",
        choices=defaults.REFERENCES,
        default=default,
        help="the MPC's reference: aware (flies the trajectory in the disturbance the MPC is "
        "given; default) or paper (the wind-free flatness reference)",
    )
    _add_actuator_arg(p)


def _actuator_flag(args) -> str:
    """`` --actuator-model`` when it was given (for the commands a caption repeats)."""
    return " --actuator-model" if args.actuator_model else ""


def _actuator_words(args) -> str:
    """``, the actuator model`` when it was given (for the captions that describe a run)."""
    return ", the actuator model" if args.actuator_model else ""


def _add_actuator_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--actuator-model",
        action="store_true",
        help="every MPC predicts through the plant's actuators (the rotors' 30 ms lag and "
        "the body-rate loop; piwan_jax.mpc.ActuatedDynamics); off by default",
    )


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 0, got {text!r}")
    return value


def _seeds(text: str) -> tuple[int, ...]:
    values = tuple(_seed(v) for v in text.split(","))
    return values


def _add_sensing_args(p: argparse.ArgumentParser, *, many: bool = False) -> None:
    p.add_argument(
        "--sensing",
        choices=defaults.SENSING_PROFILES,
        default=defaults.DEFAULT_SENSING,
        help="what the controller sees: ideal (the true state, the paper's simulation; "
        "default), mocap (motion capture + IMU + estimator, 20 ms latency), onboard (mocap "
        "at the paper's onboard rates: MPC 16.7 Hz, estimators 5 Hz, 10 ms serial link), "
        "outdoor (GNSS/VIO-class position)",
    )
    p.add_argument(
        "--sensing-set",
        default="",
        metavar="K=V,...",
        help="override single sensing parameters, e.g. mocap_latency=0.04,pos_sigma=0.002 "
        "(seconds, metres, radians, Hz; see piwan_jax.sensing)",
    )
    if many:
        p.add_argument(
            "--sensing-seeds", type=_seeds, default=(0,), metavar="LIST",
            help="seeds of the sensor noise, each flown in the same batch (default 0)",
        )  # fmt: skip
    else:
        p.add_argument(
            "--sensing-seed", type=_seed, default=0, metavar="N", help="seed of the sensor noise"
        )


def _sensing(args):
    """The profile the arguments ask for (a ValueError, exit 2, names what is wrong)."""
    from piwan_jax import sensing

    return sensing.resolve(args.sensing, args.sensing_set)


def _flights(args, plant, *, seconds, models_dir):
    """The ``closed_loop.FlightSettings`` of a command that flies evaluation episodes."""
    from piwan_jax import closed_loop

    seeds = getattr(args, "sensing_seeds", None) or (getattr(args, "sensing_seed", 0),)
    return closed_loop.FlightSettings(
        plant=plant, seconds=seconds, models_dir=models_dir, progress=not args.json,
        reference=args.reference, actuator_model=args.actuator_model, sensing=_sensing(args),
        sensing_seeds=tuple(seeds),
    )  # fmt: skip


def _plant(args):
    """The plant a command flies: ``--backend`` with ``--aero``."""
    from piwan_jax import plant

    return plant.make(args.backend, aero=getattr(args, "aero", None))


def _aero_flag(args) -> str:
    """`` --aero full`` for a caption when the plant is not the default one."""
    aero = getattr(args, "aero", "basic")
    return "" if aero == "basic" else f" --aero {aero}"


def _add_aero_args(sub) -> None:
    """``--aero`` beside ``--backend`` on every command that flies (``sub``: the parser's
    subcommands)."""
    from piwan_jax.plant.params import AERO

    for p in sub.choices.values():
        if p.get_default("backend") is not None:
            p.add_argument(
                "--aero", choices=AERO, default="basic",
                help="the plant's aerodynamics: basic (rotor and parasitic drag; the shipped "
                "models' plant) or full (adds translational lift, induced inflow and the "
                "rotors' moments, per rotor; see docs/architecture.md)",
            )  # fmt: skip


def _sensing_json(args, plant=None) -> dict:
    from piwan_jax import evaluate

    seeds = getattr(args, "sensing_seeds", None) or (getattr(args, "sensing_seed", 0),)
    return evaluate.sensing_record(_sensing(args), seeds, plant)


def _add_flight_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--trajectory",
        default="circle",
        help=f"a named trajectory ({', '.join(defaults.TRAJECTORIES)}) or "
        "package.module:function returning p(t) -> (3,) or a trajectory",
    )
    p.add_argument("--wind", type=_parse_wind, default=(0.0, 0.0, 0.0), metavar="VX,VY[,VZ]")
    p.add_argument(
        "--gust",
        type=_non_negative,
        default=0.0,
        metavar="SIGMA",
        help="Dryden gust standard deviation in m/s (0: steady wind)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the gust noise")
    p.add_argument("--mass-scale", type=_positive, default=1.0, metavar="S")
    p.add_argument("--drag-scale", type=_positive, default=1.0, metavar="S")
    p.add_argument(
        "--seconds",
        type=_positive,
        default=None,
        metavar="S",
        help="episode length (default: the trajectory's, 20 s)",
    )
    p.add_argument(
        "--backend",
        choices=defaults.PLANT_BACKENDS,
        default=defaults.DEFAULT_BACKEND,
        help="plant backend: MuJoCo MJX (default), the pure-JAX twin, or the nominal model",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _make_wind(args):
    from piwan_jax import wind

    vx, vy, vz = args.wind
    if args.gust > 0:
        return wind.dryden((vx, vy, vz), sigma=args.gust, seed=args.seed)
    return wind.constant(vx, vy, vz)


def _floats(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if not values or not all(abs(v) < float("inf") for v in values):
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}")
    return values


def _ints(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(","))
    except ValueError:
        values = ()
    if not values:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}")
    return values


def _names(text: str) -> tuple[str, ...]:
    return tuple(n.strip() for n in text.split(",") if n.strip())


# --- the commands, each beside its parser ---------------------------------------------------


def _setup_demo(sub) -> None:
    demo = sub.add_parser(
        "demo",
        help="Nom-MPC against PI-WAN-MPC on an unseen trajectory in 5 m/s wind (shipped models)",
        description="Fly Nom-MPC and PI-WAN-MPC (from the shipped checkpoints) on an unseen "
        "trajectory in 5 m/s x-wind; print both RMSEs and write a figure.",
    )
    demo.add_argument("--trajectory", default="lemniscate_e", choices=defaults.UNSEEN_TRAJECTORIES)
    demo.add_argument(
        "--backend", choices=defaults.PLANT_BACKENDS, default=defaults.DEFAULT_BACKEND
    )
    demo.add_argument("--seconds", type=_positive, default=None)
    demo.add_argument("--out", default="demo.png", help="figure path (PNG); '' for none")
    demo.add_argument("--json", action="store_true")
    _add_models_arg(demo)
    _add_reference_arg(demo)
    _add_sensing_args(demo)
    demo.set_defaults(func=_cmd_demo)


def _cmd_demo(args) -> int:
    import piwan_jax as pw
    from piwan_jax import plots

    traj = pw.trajectories.get(args.trajectory)
    wind = pw.wind.constant(5.0, 0.0)
    plant = _plant(args)
    sensing = _sensing(args)
    start = time.perf_counter()
    results = {
        c: pw.closed_loop.track(
            c,
            traj,
            wind,
            plant=plant,
            seconds=args.seconds,
            models_dir=args.models,
            reference=args.reference,
            actuator_model=args.actuator_model,
            sensing=sensing,
            sensing_seed=args.sensing_seed,
        )  # fmt: skip
        for c in ("nom", "pi-wan")
    }
    rmse = {c: float(r.rmse) for c, r in results.items()}
    out = {
        "trajectory": traj.name,
        "backend": args.backend,
        "wind": [5.0, 0.0, 0.0],
        "rmse": rmse,
        "reduction_percent": 100.0 * (1.0 - rmse["pi-wan"] / rmse["nom"]),
        "reference": args.reference,
        "actuator_model": args.actuator_model,
        "sensing": _sensing_json(args, plant),
        "wall_s": round(time.perf_counter() - start, 1),
        "checkpoints": str(pw.disturbance_registry.checkpoint_root(args.models)),
    }
    if args.out:
        caption = (
            f"piwan demo --trajectory {args.trajectory} --backend {args.backend}"
            f"{_aero_flag(args)}: Nom-MPC and "
            f"PI-WAN-MPC (shipped checkpoint, seed 0) on the {args.backend.upper()} plant in "
            f"5 m/s x-wind, {args.reference} references{_actuator_words(args)}, "
            f"{args.sensing} sensing (seed {args.sensing_seed}); piwan_jax {pw.__version__}"
        )
        plots.flight_figure(
            args.out,
            results["nom"].references,
            {
                f"Nom-MPC ({rmse['nom']:.3f} m)": (results["nom"].positions, results["nom"].times),
                f"PI-WAN-MPC ({rmse['pi-wan']:.3f} m)": (
                    results["pi-wan"].positions,
                    results["pi-wan"].times,
                ),
            },
            title=f"{traj.name} (unseen), wind 5 m/s along x",
            caption=caption,
        )
        out["figure"] = str(args.out)
    return _emit(args, out, demo_lines(out))


def demo_lines(out: dict) -> list[str]:
    """What ``piwan demo`` prints, from its JSON object."""
    rmse = out["rmse"]
    return [
        f"{out['trajectory']} (unseen trajectory) in 5 m/s x-wind, on the {out['backend']} "
        f"plant, {out['reference']} references, {out['sensing']['profile']} sensing:",
        f"  Nom-MPC     RMSE {rmse['nom']:.3f} m",
        f"  PI-WAN-MPC  RMSE {rmse['pi-wan']:.3f} m  ({out['reduction_percent']:.0f} % lower)",
    ]


def _setup_fly(sub) -> None:
    fly = sub.add_parser(
        "fly",
        help="fly the plant on a trajectory with flatness feed-forward and PD feedback",
        description="Fly the simulated quadrotor on a trajectory's differential-flatness "
        "feed-forward with a simple position feedback, in still air and in the given wind, "
        "and report how far the wind pushes it off.",
    )
    _add_flight_args(fly)
    fly.add_argument("--out", default="fly.png", help="figure path (PNG); '' for none")
    fly.set_defaults(func=_cmd_fly)


def _cmd_fly(args) -> int:
    import piwan_jax as pw
    from piwan_jax import plots

    traj = pw.trajectories.resolve(args.trajectory)
    wind = _make_wind(args)
    plant = _plant(args)
    kw = dict(
        plant=plant, mass_scale=args.mass_scale, drag_scale=args.drag_scale, seconds=args.seconds
    )
    start = time.perf_counter()
    still = pw.closed_loop.fly(traj, pw.wind.still(), **kw)
    windy = pw.closed_loop.fly(traj, wind, **kw)
    wall = time.perf_counter() - start
    out = {
        "trajectory": traj.name,
        "wind": list(args.wind),
        "gust": args.gust,
        "backend": args.backend,
        "rmse": float(windy.rmse),
        "rmse_still_air": float(still.rmse),
        "max_error": float(windy.max_error),
        # Mean position error vector: the steady push of the wind, in m (world frame).
        "mean_offset": [float(v) for v in (windy.positions - windy.references).mean(axis=0)],
        "seconds": float(windy.times[-1] + plant.params.control_dt),
        "wall_s": round(wall, 2),
    }
    if args.out:
        caption = (
            f"piwan fly --trajectory {args.trajectory} --wind {','.join(map(str, args.wind))}"
            f" --gust {args.gust} --backend {args.backend}{_aero_flag(args)}; flatness "
            "feed-forward + PD "
            f"position feedback on the plant; piwan_jax {pw.__version__}"
        )
        times = windy.times
        plots.flight_figure(
            args.out,
            windy.references,
            {
                "feedback, still air": (still.positions, times),
                "feedback, wind": (windy.positions, times),
            },
            title=f"{traj.name}: wind {args.wind} m/s",
            caption=caption,
        )
        out["figure"] = str(args.out)
    off = ", ".join(f"{v:+.3f}" for v in out["mean_offset"])
    lines = [
        f"trajectory {traj.name}, wind {args.wind} m/s, gust sigma {args.gust} m/s",
        f"  feedback RMSE in still air   {out['rmse_still_air']:.3f} m",
        f"  feedback RMSE in wind        {out['rmse']:.3f} m (max {out['max_error']:.3f} m)",
        f"  mean offset in wind          ({off}) m: how far the wind pushes it off",
    ]
    return _emit(args, out, lines)


def _setup_track(sub) -> None:
    track = sub.add_parser(
        "track",
        help="one closed-loop run of an MPC controller on the plant",
        description="Fly one episode of a controller (nom: Nom-MPC) on the simulated "
        "quadrotor in wind and report the position RMSE.",
    )
    track.add_argument(
        "--controller", default="nom", help="controller name (nom) or a checkpoint directory"
    )
    _add_flight_args(track)
    track.add_argument("--out", default="", help="figure path (PNG); none by default")
    _add_models_arg(track)
    _add_reference_arg(track)
    _add_sensing_args(track)
    track.set_defaults(func=_cmd_track)


def _cmd_track(args) -> int:
    import numpy as np

    import piwan_jax as pw
    from piwan_jax import plots

    traj = pw.trajectories.resolve(args.trajectory)
    pw.disturbance_registry.check(args.controller)
    wind = _make_wind(args)
    plant = _plant(args)
    sensing = _sensing(args)
    start = time.perf_counter()
    result = pw.closed_loop.track(
        args.controller, traj, wind, plant=plant, mass_scale=args.mass_scale,
        drag_scale=args.drag_scale, seconds=args.seconds, models_dir=args.models,
        reference=args.reference, actuator_model=args.actuator_model, sensing=sensing,
        sensing_seed=args.sensing_seed,
    )  # fmt: skip
    rmse = float(result.rmse)
    wall = time.perf_counter() - start
    out = {
        "controller": args.controller,
        "trajectory": traj.name,
        "wind": list(args.wind),
        "gust": args.gust,
        "seed": args.seed,
        "mass_scale": args.mass_scale,
        "drag_scale": args.drag_scale,
        "backend": args.backend,
        "reference": args.reference,
        "actuator_model": args.actuator_model,
        "sensing": _sensing_json(args, plant),
        "rmse": rmse,
        "max_error": float(result.max_error),
        "cost": float(result.cost),
        "mpc_fallbacks": int(result.fallbacks),
        "seconds": float(np.asarray(result.times)[-1] + plant.params.control_dt),
        "wall_s": round(wall, 2),
    }
    if args.out:
        caption = (
            f"piwan track --controller {args.controller} --trajectory {args.trajectory} "
            f"--wind {','.join(map(str, args.wind))} --gust {args.gust} --seed {args.seed} "
            f"--backend {args.backend}{_aero_flag(args)} --reference {args.reference}"
            f"{_actuator_flag(args)} "
            f"--sensing {args.sensing} --sensing-seed {args.sensing_seed}; "
            f"piwan_jax {pw.__version__}"
        )
        plots.flight_figure(
            args.out,
            result.references,
            {f"{args.controller}-MPC": (result.positions, result.times)},
            title=f"{traj.name}: wind {args.wind} m/s, RMSE {rmse:.3f} m",
            caption=caption,
        )
        out["figure"] = str(args.out)
    text = (
        f"{args.controller}-MPC on {traj.name}, wind {args.wind} m/s, gust sigma "
        f"{args.gust} m/s: RMSE {rmse:.3f} m (max {out['max_error']:.3f} m)"
    )
    return _emit(args, out, text)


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
    from piwan_jax import collect, dataset

    cfg = collect.CollectConfig(
        wind_x=args.wind_x,
        wind_y=args.wind_y,
        trajectories=args.trajectories,
        gust=args.gust,
        seconds=args.seconds,
        backend=args.backend,
        aero=args.aero,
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
    from piwan_jax import dataset as dataset_lib
    from piwan_jax import logs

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


def _setup_train(sub) -> None:
    train = sub.add_parser(
        "train",
        help="train one variant (tcn, pi-mlp, pi-tcn, pi-wan, pi-wan-physics) on a dataset",
        description="Train a variant for several seeds at once; checkpoints every epoch in "
        "--workdir (a rerun resumes) and writes the best-validation model to --out. "
        "pi-wan-physics trains one remainder model (the first of --seeds; seconds, so no "
        "workdir) against the coefficients of --prior.",
    )
    train.add_argument(
        "--variant", required=True, choices=(*defaults.VARIANTS, defaults.PHYSICS_VARIANT)
    )
    train.add_argument("--data", default="data/train.npz")
    train.add_argument("--out", default=None, help="model directory (default checkpoints/VARIANT)")
    train.add_argument("--workdir", default=None, help="training checkpoints (default OUT.work)")
    train.add_argument("--seeds", type=_ints, default=(0, 1, 2))
    train.add_argument("--epochs", type=int, default=None)
    train.add_argument("--steps-per-epoch", type=int, default=None)
    train.add_argument("--batch-size", type=int, default=None)
    train.add_argument("--lam", type=float, default=None, help="λ, the weight of L_PI")
    train.add_argument("--channels", type=int, default=None)
    train.add_argument("--window", type=int, default=None)
    train.add_argument(
        "--prior", default=None,
        help="pi-wan-physics: the physics-dob.json whose coefficients the remainder is "
        "learned against (default: the shipped checkpoints/physics-dob.json)",
    )  # fmt: skip
    train.add_argument(
        "--bound", default=None, choices=("clip", "none"),
        help="pi-wan-physics: clip to the training envelope (default) or not",
    )  # fmt: skip
    train.add_argument(
        "--inputs", action="store_true", default=None,
        help="pi-wan-physics: the remainder reads the rotor-speed ratio and the commanded "
        "rates besides the airspeed",
    )  # fmt: skip
    train.add_argument(
        "--no-rates", dest="rates", action="store_false", default=None,
        help="pi-wan-physics: learn the acceleration only, not the body-rate offset",
    )  # fmt: skip
    train.add_argument("--json", action="store_true")
    train.set_defaults(func=_cmd_train)


def _cmd_train_remainder(args) -> int:
    import shlex

    import piwan_jax as pw
    from piwan_jax import aero_filter, identify, remainder
    from piwan_jax import dataset as data
    from piwan_jax import disturbance_registry as registry

    unused = [f"--{k}" for k in ("channels", "window") if getattr(args, k) is not None]
    if unused:
        raise ValueError(
            f"{', '.join(unused)} do not apply to pi-wan-physics (an MLP of the state)"
        )
    prior_file = Path(args.prior) if args.prior else registry.shipped_root() / identify.FILE
    found = identify.read(prior_file).get("identified")
    if not found:
        raise ValueError(
            f"{prior_file} holds no identified coefficients: run `piwan identify --data "
            "DATASET --out DIR` and pass --prior DIR/physics-dob.json"
        )
    prior = aero_filter.Coefficients.of(found["rotor_drag"], found["cda"])
    overrides = {"seed": int(args.seeds[0])}
    for name in ("epochs", "steps_per_epoch", "batch_size", "lam", "bound", "inputs", "rates"):
        value = getattr(args, name)
        if value is not None:
            overrides[name] = value
    cfg = remainder.RemainderConfig(**overrides)
    dataset = data.load(args.data)
    start = time.perf_counter()
    model, report = remainder.fit(dataset, prior, cfg)
    meta = {
        "dataset": str(args.data),
        "dataset_sha256": data.digest(dataset),
        "aero": dataset.aero,
        "prior_file": str(args.prior or "checkpoints/physics-dob.json (the shipped one)"),
        "version": pw.__version__,
        "command": "piwan " + " ".join(shlex.quote(a) for a in sys.argv[1:]),
        "report": report,
        "train_wall_s": round(time.perf_counter() - start, 1),
    }
    path = remainder.save(args.out, model, prior, meta)
    out = {
        "variant": defaults.PHYSICS_VARIANT,
        "model": str(path),
        "val_rmse_law": report["val_rmse_law"],
        "val_rmse_with_remainder": report["val_rmse_with_remainder"],
        "wall_s": meta["train_wall_s"],
    }
    return _emit(args, out, f"wrote {path}: {out}")


def _cmd_train(args) -> int:
    import shlex

    import piwan_jax as pw
    from piwan_jax import dataset as data
    from piwan_jax import train

    if args.variant == defaults.PHYSICS_VARIANT:
        return _cmd_train_remainder(args)
    only = ("prior", "bound", "inputs", "rates")
    unused = [f"--{k}" for k in only if getattr(args, k) is not None]
    if unused:
        raise ValueError(f"{', '.join(unused)} apply to pi-wan-physics only")
    overrides = {}
    for name in ("epochs", "steps_per_epoch", "batch_size", "lam", "channels", "window"):
        value = getattr(args, name)
        if value is not None:
            overrides[name] = value
    cfg = train.TrainConfig(variant=args.variant, **overrides)
    dataset = data.load(args.data)
    workdir = args.workdir or f"{args.out}.work"
    start = time.perf_counter()
    state, history, norm = train.fit(
        cfg, dataset, seeds=args.seeds, workdir=workdir, progress=not args.json
    )
    meta = {
        "seeds": len(args.seeds),
        "seed_values": list(args.seeds),
        "dataset": str(args.data),
        "dataset_sha256": data.digest(dataset),
        "aero": dataset.aero,  # the plant the data came from
        "version": pw.__version__,
        "command": "piwan " + " ".join(shlex.quote(a) for a in sys.argv[1:]),
        "best_val_rmse": [float(v) for v in state.best_val],
        "history": history,
        "train_wall_s": round(time.perf_counter() - start, 1),
    }
    path = train.save_model(args.out, cfg, state.best_params, norm, meta)
    out = {
        "variant": cfg.variant,
        "model": str(path),
        "seeds": len(args.seeds),
        "best_val_rmse": meta["best_val_rmse"],
        "wall_s": meta["train_wall_s"],
    }
    return _emit(args, out, f"wrote {path}: {out}")


def _setup_identify(sub) -> None:
    ident = sub.add_parser(
        "identify",
        help="fit physics-dob's drag coefficients to a dataset -> DIR/physics-dob.json",
        description="Least squares of the basic drag law (rotor drag and three parasitic "
        "areas, one unknown constant wind per episode) on a dataset's acceleration residuals; "
        "writes the coefficients, the command and the dataset's checksum into "
        "DIR/physics-dob.json (tuned filter settings already there are kept). Fly them with "
        "`--controller physics-dob --models DIR`.",
    )
    ident.add_argument("--data", default="data/train.npz", help="dataset (.npz)")
    ident.add_argument("--out", default="checkpoints", help="checkpoint root to write into")
    ident.add_argument("--iterations", type=int, default=30, help="Gauss-Newton steps")
    ident.add_argument("--json", action="store_true")
    ident.set_defaults(func=_cmd_identify)


def _cmd_identify(args) -> int:
    import shlex

    from piwan_jax import dataset as data
    from piwan_jax import identify

    dataset = data.load(args.data)
    start = time.perf_counter()
    found = identify.identify(dataset, iterations=args.iterations)
    entry = identify.report(found, dataset)
    entry.update(
        command="piwan " + " ".join(shlex.quote(a) for a in sys.argv[1:]),
        dataset=str(args.data),
        dataset_sha256=data.digest(dataset),
        wall_s=round(time.perf_counter() - start, 1),
    )
    path = identify.write(Path(args.out) / identify.FILE, identified=entry)
    out = {"file": str(path), **entry}
    return _emit(args, out, f"wrote {path}: {out}")


def _setup_reproduce(sub) -> None:
    rep = sub.add_parser(
        "reproduce",
        help="collect, train all variants, Tables I and II, heat maps -> DIR/report.md",
        description="The paper's pipeline end to end. quick (default): 2 seeds, short "
        "training, about 10 minutes on 2 CPU cores; paper: the shipped checkpoints' protocol; "
        "tiny: every stage in about a minute, a smoke check whose numbers mean nothing. "
        "Stages whose outputs exist in DIR are reused, so a rerun resumes.",
    )
    rep.add_argument("--profile", choices=("quick", "paper", "tiny"), default="quick")
    rep.add_argument("--out", default="runs/reproduce")
    rep.add_argument("--backend", choices=defaults.PLANT_BACKENDS, default=defaults.DEFAULT_BACKEND)
    rep.add_argument(
        "--reference",
        choices=defaults.REFERENCES,
        default=None,
        help="the MPC's reference (default: the profile's; paper for --profile paper, else aware)",
    )
    _add_actuator_arg(rep)
    _add_sensing_args(rep, many=True)
    rep.set_defaults(func=_cmd_reproduce)


def _cmd_reproduce(args) -> int:
    from piwan_jax import reproduce

    report = reproduce.run(
        args.profile, args.out, backend=args.backend, reference=args.reference,
        sensing=_sensing(args), sensing_seeds=args.sensing_seeds,
        actuator_model=args.actuator_model, aero=args.aero,
    )  # fmt: skip
    from piwan_jax import hosts

    if hosts.is_main():
        print(f"report: {report}")
    return 0


def _setup_sweep(sub) -> None:
    sweep = sub.add_parser(
        "sweep",
        help="tracking RMSE over a wind grid for several controllers (heat maps)",
        description="One vmapped closed-loop sweep per controller over trajectories x wind "
        "grid; writes OUT/sweep.json and OUT/heatmap.png.",
    )
    sweep.add_argument("--controllers", type=_names, default=defaults.CONTROLLERS)
    sweep.add_argument("--trajectories", type=_names, default=defaults.HEATMAP_TRAJECTORIES)
    sweep.add_argument("--wind-x", type=_floats, default=defaults.HEATMAP_WIND_X)
    sweep.add_argument("--wind-y", type=_floats, default=defaults.HEATMAP_WIND_Y)
    sweep.add_argument(
        "--backend", choices=defaults.PLANT_BACKENDS, default=defaults.DEFAULT_BACKEND
    )
    sweep.add_argument("--seconds", type=_positive, default=None)
    sweep.add_argument("--out", default="runs/sweep")
    sweep.add_argument("--json", action="store_true")
    _add_models_arg(sweep)
    _add_reference_arg(sweep)
    _add_sensing_args(sweep)
    sweep.set_defaults(func=_cmd_sweep)


def _cmd_sweep(args) -> int:
    import numpy as np

    import piwan_jax as pw
    from piwan_jax import evaluate, io, plots

    for name in args.trajectories:
        pw.trajectories.get(name)
    for controller in args.controllers:
        pw.disturbance_registry.check(controller)
    start = time.perf_counter()
    flights = _flights(args, _plant(args), seconds=args.seconds, models_dir=args.models)
    sweep = evaluate.wind_sweep(
        args.controllers,
        trajectory_names=args.trajectories,
        wind_x=args.wind_x,
        wind_y=args.wind_y,
        settings=flights,
    )
    sweep["wall_s"] = round(time.perf_counter() - start, 1)
    sweep["backend"] = args.backend
    sweep["aero"] = args.aero
    out_dir = Path(args.out)
    io.write_text(out_dir / "sweep.json", json.dumps(sweep))
    caption = (
        f"piwan sweep --backend {args.backend}{_aero_flag(args)} "
        f"--controllers {','.join(args.controllers)}: "
        f"RMSE of one {args.seconds or 20.0:g} s episode per cell, constant wind, learned "
        f"controllers from their seed-0 checkpoint, {args.reference} references"
        f"{_actuator_words(args)}, "
        f"{args.sensing} sensing (seed {args.sensing_seed}); "
        f"piwan_jax {pw.__version__}"
    )
    rmse = np.array([sweep["rmse"][c] for c in args.controllers])
    plots.heatmap_figure(
        out_dir / "heatmap.png",
        rmse,
        args.controllers,
        args.trajectories,
        args.wind_x,
        args.wind_y,
        caption,
    )
    summary = {
        "out": str(out_dir),
        "mean_rmse": {c: float(np.mean(sweep["rmse"][c])) for c in args.controllers},
        "episodes": int(rmse.size),
        "reference": args.reference,
        "actuator_model": args.actuator_model,
        "sensing": sweep["sensing"],
        "wall_s": sweep["wall_s"],
    }
    return _emit(args, summary, f"wrote {out_dir}/heatmap.png: {summary}")


def _setup_evaluate(sub) -> None:
    ev = sub.add_parser(
        "evaluate",
        help="Table I (prediction RMSE), Table II (tracking RMSE), the disturbance matrix",
        description="Table I: prediction RMSE of v' for Nom and every variant found under "
        "--models on all seven trajectories, at 5 m/s x-wind and averaged over unseen winds, "
        "with one-step rows for PI-WAN + online correction, the observer and physics-dob. "
        "Table II: tracking RMSE of every controller at 5 m/s x-wind. "
        "--matrix: disturbances x sensing profiles x controllers. "
        "--flight LOG: the controller that flew a log, against the log's set-point.",
    )
    ev.add_argument("--prediction", action="store_true", help="Table I")
    ev.add_argument("--tracking", action="store_true", help="Table II (closed loop)")
    ev.add_argument(
        "--matrix",
        action="store_true",
        help="the disturbance matrix: steady wind, Dryden gusts, a 1 Hz sinusoid, a payload "
        "and more drag x sensing profiles x controllers, on the unseen trajectories and "
        "fast_circle (MJX plant by default)",
    )
    ev.add_argument("--matrix-sensing", type=_names, default=None, help="profiles of the matrix")
    ev.add_argument("--controllers", type=_names, default=None, help="of the matrix")
    ev.add_argument(
        "--matrix-trajectories", type=_names, default=None, help="trajectories of the matrix"
    )
    ev.add_argument("--figure", default=None, help="the matrix figure (PNG)")
    ev.add_argument(
        "--backend",
        choices=defaults.PLANT_BACKENDS,
        default=defaults.DEFAULT_BACKEND,
        help="plant, Table II",
    )
    ev.add_argument("--track-seconds", type=_positive, default=None, help="episode, Table II")
    ev.add_argument("--models", default=None, help=_MODELS_HELP)
    ev.add_argument(
        "--test-data", default=None,
        help="collected when missing (default data/test.npz, under --aero full data/full/test.npz)",
    )  # fmt: skip
    ev.add_argument(
        "--flight", default=None, metavar="LOG_OR_DATASET",
        help="the logged controller's tracking RMSE against the log's position set-point, "
        "per segment: a dataset `piwan import` wrote (.npz) or a log (imported as `piwan "
        "import` does, with --hover-thrust and --topic)",
    )  # fmt: skip
    _add_log_args(ev)
    ev.add_argument("--seconds", type=_positive, default=defaults.EPISODE_SECONDS)
    ev.add_argument("--json", action="store_true")
    _add_reference_arg(ev)
    _add_sensing_args(ev, many=True)
    ev.set_defaults(func=_cmd_evaluate)


def _cmd_evaluate(args) -> int:
    from piwan_jax import disturbance_registry as registry

    if not (args.prediction or args.tracking or args.matrix or args.flight):
        raise ValueError(
            "choose what to evaluate: --prediction (Table I), --tracking (II), --matrix or "
            "--flight LOG"
        )
    if args.flight:  # no model needed: scored first, so a missing model cannot hide it
        _evaluate_flight(args)
        if not (args.prediction or args.tracking or args.matrix):
            return 0
    root = registry.checkpoint_root(args.models)
    if args.matrix:
        _evaluate_matrix(args, root)
    if args.tracking:
        _evaluate_tracking(args, root)
    if args.prediction:
        _evaluate_prediction(args, root)
    return 0


def _evaluate_flight(args) -> None:
    from piwan_jax import dataset, flight_log, logs

    path = Path(args.flight)
    if path.suffix == ".npz":
        if args.topic or args.hover_thrust is not None:
            raise ValueError("--topic and --hover-thrust are for a log, not a dataset (.npz)")
        data = dataset.load(path)
    else:
        data = logs.read_log(
            path, segment_seconds=args.segment_seconds, hover_thrust=args.hover_thrust,
            topics=args.topic,
        )  # fmt: skip
    table = flight_log.logged_tracking(data)
    table["flight"] = str(path)
    text = (
        f"The logged controller's tracking error against its position set-point, per "
        f"segment of {path} [m]\n" + flight_log.tracking_markdown(table)
    )
    _emit(args, table, text)


def _evaluate_tracking(args, root: Path) -> None:
    from piwan_jax import evaluate

    flights = _flights(args, _plant(args), seconds=args.track_seconds, models_dir=root)
    table = evaluate.tracking_table(settings=flights)
    text = (
        f"Table II: tracking RMSE [m], wind {table['wind']} m/s, mean ± std over "
        f"{table['seeds']} runs (model seeds x sensing seeds {list(args.sensing_seeds)}), "
        f"Δ against Nom-MPC, {table['reference']} references, {args.sensing} sensing "
        f"(models: {root})\n" + evaluate.markdown(table)
    )
    _emit(args, table, text)


def _evaluate_matrix(args, root: Path) -> None:
    from piwan_jax import disturbance_registry as registry
    from piwan_jax import evaluate, plots

    names = tuple(args.controllers or evaluate.MATRIX_CONTROLLERS)
    for name in names:
        registry.check(name)
    sensings = tuple(args.matrix_sensing or evaluate.MATRIX_SENSING)
    for profile in sensings:
        if profile not in defaults.SENSING_PROFILES:
            raise ValueError(
                f"unknown sensing profile {profile!r} in --matrix-sensing: choose of "
                + ", ".join(defaults.SENSING_PROFILES)
            )
    trajs = tuple(args.matrix_trajectories or evaluate.MATRIX_TRAJECTORIES)
    table = evaluate.disturbance_matrix(
        names, sensings=sensings, trajectory_names=trajs, plant=_plant(args),
        seconds=args.track_seconds, models_dir=root, progress=not args.json,
        reference=args.reference, actuator_model=args.actuator_model,
        sensing_seeds=args.sensing_seeds,
    )  # fmt: skip
    chosen = ""
    if args.matrix_sensing:
        chosen += f" --matrix-sensing {','.join(sensings)}"
    if args.controllers:
        chosen += f" --controllers {','.join(names)}"
    how = (
        f"piwan evaluate --matrix{chosen} --backend {args.backend}{_aero_flag(args)}"
        f"{_actuator_flag(args)} "
        f"--sensing-seeds {','.join(map(str, args.sensing_seeds))} (models: {root})"
    )
    table["command"] = how
    if args.figure:
        table["figure"] = str(plots.matrix_figure(args.figure, table, how))
    text = f"Disturbance matrix, {table['reference']} references; {how}\n" + (
        evaluate.matrix_markdown(table)
    )
    _emit(args, table, text)


def _evaluate_prediction(args, root: Path) -> None:
    from piwan_jax import dataset, evaluate, train
    from piwan_jax import disturbance_registry as registry

    asked = getattr(args, "aero", "basic")
    default = "data/full/test.npz" if asked == "full" else "data/test.npz"
    test_path = Path(args.test_data or default)
    test = dataset.load(test_path) if test_path.is_file() else None
    if test is not None and asked == "full" and test.aero != "full":
        raise ValueError(
            f"{test_path} was flown under {test.aero} aerodynamics, not the --aero full asked "
            "for: give --test-data a dataset flown under full (collected when missing, e.g. "
            "--test-data data/full/test.npz)"
        )
    aero = test.aero if test is not None else asked
    # The models of the profile the test data are sensed with and of the aerodynamics they
    # were flown under (the one lookup rule), found before any test data is collected.
    dirs = {v: registry.model_directory(v, root, args.sensing, aero) for v in defaults.VARIANTS}
    trained = {v: train.load_model(d) for v, d in dirs.items() if d.is_dir()}
    if not trained:
        raise ValueError(f"no trained variants under {root}: run `piwan train` or give --models")
    if test is None:
        test = evaluate.collect_test(
            seconds=args.seconds, progress=not args.json, sensing=args.sensing,
            sensing_set=args.sensing_set, aero=aero,
        )  # fmt: skip
        dataset.save(test, test_path)
    window = max(m.spec.window for m in trained.values())
    if test.steps < window:
        raise ValueError(
            f"{test_path} has episodes of {test.steps} steps, shorter than the models' window "
            f"of {window}: nothing to score (import with a longer --segment-seconds)"
        )
    online = evaluate.online_estimators(trained, models_dir=root, aero=test.aero)
    table = evaluate.prediction_table(test, trained, window, online)
    table["aero"] = test.aero
    table["sensing"] = json.loads(test.meta).get("sensing", {"profile": "ideal"})
    head = (
        f"Table I: prediction RMSE of v' [m/s^2] against the true acceleration, mean ± std "
        f"over {table['seeds']} seeds, data sensed {table['sensing']['profile']}"
    )
    if evaluate.has_paper_rows(table):
        text = "\n".join(
            [
                f"{head}, wind {table['wind']} m/s",
                evaluate.markdown(table),
                f"\nAveraged over winds {table['winds_averaged']}",
                evaluate.markdown(table, "rows_wind_average"),
            ]
        )
    else:  # a user's dataset: score its own flights
        text = (
            f"{head}, per flight of {test_path} ({table['episodes']} episodes)\n"
            + evaluate.markdown_by_flight(table)
        )
    _emit(args, table, text)


_SEVERAL_PROCESSES = """\
several processes:
  Start the same command in every process, each with its own --process-id, e.g. two on
  this machine:
    piwan --coordinator 127.0.0.1:4321 --processes 2 --process-id 0 sweep --out runs/s &
    piwan --coordinator 127.0.0.1:4321 --processes 2 --process-id 1 sweep --out runs/s
  Sweeps and training split their batch over every process's devices; orbax checkpoints
  are saved collectively (a folder every process can reach); every other file (datasets,
  JSON, figures, reports), the printed answer and the progress bars come from process 0
  only. Processes that disagree about --processes or --process-id, or that do not all join
  within --join-timeout seconds, end with one error line."""


def _env_int(name: str, default: int) -> int:
    text = os.environ.get(name)
    try:
        return default if text in (None, "") else int(text)
    except ValueError:
        raise SystemExit(f"piwan: error: {name} must be a whole number, got {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="piwan",
        description="PI-WAN in JAX: learned quadrotor dynamics under wind.",
        epilog=_SEVERAL_PROCESSES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    hosts_group = parser.add_argument_group(
        "several processes", "join a run over several processes before COMMAND (see below)"
    )
    hosts_group.add_argument(
        "--coordinator", metavar="HOST:PORT", default=os.environ.get("PIWAN_COORDINATOR"),
        help="process 0's address, reachable from every process (env PIWAN_COORDINATOR)",
    )  # fmt: skip
    hosts_group.add_argument(
        "--processes", type=int, metavar="N", default=_env_int("PIWAN_PROCESSES", 1),
        help="how many processes the run has (env PIWAN_PROCESSES; default 1)",
    )  # fmt: skip
    hosts_group.add_argument(
        "--process-id", type=int, metavar="I", default=_env_int("PIWAN_PROCESS_ID", 0),
        help="this process's id, 0 to N-1; 0 is the coordinator (env PIWAN_PROCESS_ID)",
    )  # fmt: skip
    hosts_group.add_argument(
        "--join-timeout", type=_positive, metavar="S", default=defaults.JOIN_TIMEOUT_S,
        help="seconds for every process to join before the run is refused (default "
        f"{defaults.JOIN_TIMEOUT_S:g})",
    )  # fmt: skip
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for setup in (
        _setup_demo,
        _setup_fly,
        _setup_track,
        _setup_collect,
        _setup_import_csv,
        _setup_train,
        _setup_identify,
        _setup_reproduce,
        _setup_sweep,
        _setup_evaluate,
    ):
        setup(sub)
    _add_aero_args(sub)
    return parser


def _interrupt(signum, frame):
    # SIGTERM (a scheduler's kill, `timeout`) unwinds like Ctrl-C, so checkpoints already
    # written stay valid and the message below says how to resume.
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    import signal

    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    if args.command == "train" and args.out is None:
        args.out = f"checkpoints/{args.variant}"
    from piwan_jax import graphs, hosts, io

    if os.environ.get("PIWAN_XLA_DEFAULTS", "0") != "1":
        try:
            io.fast_compile_cpu()  # compiles in 0.8-0.9x the time, runs as fast
        except ValueError:
            pass  # main() called in a process whose JAX backend runs already: its flags stay
    if args.processes != 1 or args.coordinator is not None:
        try:
            if args.processes > 1 and args.coordinator is None:
                raise hosts.SetupError("--processes above 1 needs --coordinator HOST:PORT")
            hosts.join(
                args.coordinator, args.processes, args.process_id, timeout_s=args.join_timeout
            )
        except hosts.SetupError as err:
            print(f"piwan: error: {err}", file=sys.stderr)
            return 2
    cache = io.enable_compilation_cache()  # here, not on import: no side effects there
    previous_graphs = graphs.directory()
    # Stored graphs are one process's: over several, every process traces its own.
    several = hosts.count() > 1
    if cache is not None and os.environ.get("PIWAN_EXPORTED", "1") != "0" and not several:
        graphs.enable(cache.parent / "exported")  # traced episode graphs, beside the cache
    previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        return args.func(args)
    except ValueError as err:
        # The library's boundary checks raise ValueError with the fix in the message.
        message = " ".join(str(err).split())  # one line, whatever the cause's formatting
        print(f"piwan {args.command}: error: {message}", file=sys.stderr)
        return 2
    except FloatingPointError as err:
        print(f"piwan {args.command}: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        hint = {
            "train": "rerun the same command to resume from the last finished epoch",
            "reproduce": "rerun the same command: finished stages are reused",
        }.get(args.command, "nothing was written")
        print(f"piwan {args.command}: interrupted; {hint}", file=sys.stderr)
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)
        graphs.enable(previous_graphs)  # a command's setting ends with it


if __name__ == "__main__":
    sys.exit(main())
