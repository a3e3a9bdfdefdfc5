"""The ``piwan`` command. Nothing in the library imports this module."""

from __future__ import annotations

import argparse
import json
import sys
import time


class _Parser(argparse.ArgumentParser):
    """Bad arguments exit 2 with one line that says what to fix (argparse prints usage too)."""

    def error(self, message: str):  # noqa: D401 - argparse's hook
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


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


def _add_flight_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--trajectory",
        default="circle",
        help="a named trajectory (circle, ellipse, lemniscate, lemniscate_t, spiral, "
        "warped_ellipse, lemniscate_e) or package.module:function returning p(t) -> (3,)",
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
        choices=("mjx", "jax"),
        default="mjx",
        help="plant backend: MuJoCo MJX (default) or the pure-JAX twin",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _make_wind(args):
    from piwan_jax import wind

    vx, vy, vz = args.wind
    if args.gust > 0:
        return wind.dryden((vx, vy, vz), sigma=args.gust, seed=args.seed)
    return wind.constant(vx, vy, vz)


def _cmd_fly(args) -> int:
    import piwan_jax as pw
    from piwan_jax import plots

    traj = pw.trajectories.resolve(args.trajectory)
    wind = _make_wind(args)
    plant = pw.plant.make(args.backend)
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
            f" --gust {args.gust} --backend {args.backend}; flatness feed-forward + PD "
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
    if args.json:
        print(json.dumps(out))
    else:
        print(f"trajectory {traj.name}, wind {args.wind} m/s, gust sigma {args.gust} m/s")
        print(f"  feedback RMSE in still air   {out['rmse_still_air']:.3f} m")
        print(f"  feedback RMSE in wind        {out['rmse']:.3f} m (max {out['max_error']:.3f} m)")
        off = ", ".join(f"{v:+.3f}" for v in out["mean_offset"])
        print(f"  mean offset in wind          ({off}) m: how far the wind pushes it off")
        if args.out:
            print(f"  figure: {args.out}")
    return 0


def _cmd_track(args) -> int:
    import piwan_jax as pw
    from piwan_jax import plots

    traj = pw.trajectories.resolve(args.trajectory)
    pw.closed_loop.check_controller(args.controller)
    wind = _make_wind(args)
    plant = pw.plant.make(args.backend)
    start = time.perf_counter()
    result = pw.closed_loop.track(
        args.controller,
        traj,
        wind,
        plant=plant,
        mass_scale=args.mass_scale,
        drag_scale=args.drag_scale,
        seconds=args.seconds,
    )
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
        "rmse": rmse,
        "max_error": float(result.max_error),
        "cost": float(result.cost),
        "mpc_fallbacks": int(result.fallbacks),
        "seconds": float(result.times[-1] + plant.params.control_dt),
        "wall_s": round(wall, 2),
    }
    if args.out:
        caption = (
            f"piwan track --controller {args.controller} --trajectory {args.trajectory} "
            f"--wind {','.join(map(str, args.wind))} --gust {args.gust} --seed {args.seed} "
            f"--backend {args.backend}; piwan_jax {pw.__version__}"
        )
        plots.flight_figure(
            args.out,
            result.references,
            {f"{args.controller}-MPC": (result.positions, result.times)},
            title=f"{traj.name}: wind {args.wind} m/s, RMSE {rmse:.3f} m",
            caption=caption,
        )
        out["figure"] = str(args.out)
    if args.json:
        print(json.dumps(out))
    else:
        print(
            f"{args.controller}-MPC on {traj.name}, wind {args.wind} m/s, gust sigma "
            f"{args.gust} m/s: RMSE {rmse:.3f} m (max {out['max_error']:.3f} m)"
        )
        if args.out:
            print(f"  figure: {args.out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="piwan",
        description="PI-WAN in JAX: learned quadrotor dynamics under wind.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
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
    track.set_defaults(func=_cmd_track)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    try:
        return args.func(args)
    except ValueError as err:
        # The library's boundary checks raise ValueError with the fix in the message.
        print(f"piwan {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
