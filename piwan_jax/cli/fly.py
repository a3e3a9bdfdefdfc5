"""``piwan demo``, ``piwan fly`` and ``piwan track``: single flights."""

from __future__ import annotations

import time

from piwan_jax.base import defaults
from piwan_jax.cli.common import (
    _actuator_flag,
    _actuator_json,
    _actuator_words,
    _add_flight_args,
    _add_models_arg,
    _add_reference_arg,
    _add_sensing_args,
    _aero_flag,
    _emit,
    _make_wind,
    _plant,
    _positive,
    _sensing,
    _sensing_json,
)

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
    from piwan_jax.evaluation import plots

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
            weights=args.weights,
            moment_estimate=args.moment_estimate,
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
        "actuator_model": _actuator_json(args),
        "weights": args.weights,
        "sensing": _sensing_json(args, plant),
        "wall_s": round(time.perf_counter() - start, 1),
        "checkpoints": str(pw.control.layout.checkpoint_root(args.models)),
        "spec": {c: r.spec.record() for c, r in results.items()},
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
    from piwan_jax.evaluation import plots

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
    from piwan_jax.evaluation import plots

    traj = pw.trajectories.resolve(args.trajectory)
    wind = _make_wind(args)
    plant = _plant(args)
    sensing = _sensing(args)
    start = time.perf_counter()
    result = pw.closed_loop.track(
        args.controller, traj, wind, plant=plant, mass_scale=args.mass_scale,
        drag_scale=args.drag_scale, seconds=args.seconds, models_dir=args.models,
        reference=args.reference, actuator_model=args.actuator_model, sensing=sensing,
        sensing_seed=args.sensing_seed, weights=args.weights,
        moment_estimate=args.moment_estimate,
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
        "actuator_model": result.spec.actuator_model,
        "moment_estimate": result.spec.moment_estimate,
        "weights": args.weights,
        "sensing": _sensing_json(args, plant),
        "rmse": rmse,
        "max_error": float(result.max_error),
        "cost": float(result.cost),
        "mpc_fallbacks": int(result.fallbacks),
        "seconds": float(np.asarray(result.times)[-1] + plant.params.control_dt),
        "wall_s": round(wall, 2),
        "spec": result.spec.record(),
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
