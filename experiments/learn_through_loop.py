"""Learn Λ and the MPC weights through the closed loop, and report what it buys.

    python experiments/learn_through_loop.py --json

Tunes ``controller`` (PI-WAN-MPC by default, its shipped seed-0 model) with
``piwan_jax.learn.tuning.tune`` on windows of the five training trajectories in the training winds,
then flies full 20 s episodes with the hand-set defaults and with the learned parameters:
the two unseen trajectories at 5 m/s x-wind, and the training trajectories in held-out winds
(``tuning.HELDOUT_WINDS``, none on the training grid). Prints one JSON object with the mean
RMSEs before and after, the learned values, the loss history and the wall time.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax

import piwan_jax as pw
from piwan_jax.learn import tuning
from piwan_jax.model import trajectories


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--controller", default="pi-wan")
    parser.add_argument("--steps", type=int, default=40, help="gradient steps")
    parser.add_argument("--batch", type=int, default=8, help="episodes per step")
    parser.add_argument("--window-seconds", type=float, default=3.0)
    parser.add_argument("--learning-rate", type=float, default=0.05)
    parser.add_argument("--learn", default="weights,gain", help="of weights, gain, window")
    parser.add_argument("--backend", choices=pw.base.defaults.PLANT_BACKENDS, default="jax")
    parser.add_argument("--eval-seconds", type=float, default=None, help="default: 20 s")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--reference",
        choices=pw.base.defaults.REFERENCES,
        default=pw.base.defaults.DEFAULT_REFERENCE,
    )
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    learn = set(args.learn.split(","))
    if not learn <= {"weights", "gain", "window"}:
        parser.error(f"--learn takes weights, gain, window; got {args.learn!r}")
    cfg = tuning.TuneConfig(
        steps=args.steps,
        batch=args.batch,
        window_seconds=args.window_seconds,
        learning_rate=args.learning_rate,
        learn_weights="weights" in learn,
        learn_gain="gain" in learn,
        learn_window="window" in learn,
        seed=args.seed,
        reference=args.reference,
    )
    plant = pw.plant.make(args.backend)
    mpc = pw.control.mpc_controller.default_mpc(plant)
    est = pw.control.controllers.make_estimator(args.controller)
    start = time.perf_counter()
    params, history = tuning.tune(
        args.controller, cfg, plant=plant, mpc=mpc, estimator=est, progress=not args.json
    )
    tune_s = time.perf_counter() - start

    # Both evaluation sets in one batch per controller: one compiled graph for all four.
    unseen = [(n, (5.0, 0.0)) for n in trajectories.UNSEEN]
    heldout = [(n, w) for n in trajectories.TRAINING for w in tuning.HELDOUT_WINDS]
    cells = unseen + heldout

    def rmse(p):
        values = tuning.flown_rmse(
            args.controller, p, cells, plant=plant, mpc=mpc, estimator=est,
            seconds=args.eval_seconds, reference=args.reference,
        )  # fmt: skip
        return values[: len(unseen)], values[len(unseen) :]

    before_u, before_h = rmse(None)
    after_u, after_h = rmse(params)
    out = {
        "controller": args.controller,
        "backend": args.backend,
        "steps": cfg.steps,
        "config": cfg.to_dict(),
        "rmse_unseen_before": float(before_u.mean()),
        "rmse_unseen_after": float(after_u.mean()),
        "rmse_unseen_per_trajectory": {
            n: [float(b), float(a)]
            for n, b, a in zip(trajectories.UNSEEN, before_u, after_u, strict=True)
        },
        "rmse_heldout_wind_before": float(before_h.mean()),
        "rmse_heldout_wind_after": float(after_h.mean()),
        "heldout_winds": [list(w) for w in tuning.HELDOUT_WINDS],
        "learned": tuning.describe(params),
        "loss_first_last_m2": [history[0]["loss_m2"], history[-1]["loss_m2"]] if history else [],
        "history": history,
        "tune_wall_s": round(tune_s, 1),
        "wall_s": round(time.perf_counter() - start, 1),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, jax {jax.__version__}",
    }
    if args.json:
        print(json.dumps(out))
    else:
        print(
            f"{args.controller}: unseen 5 m/s {out['rmse_unseen_before']:.3f} -> "
            f"{out['rmse_unseen_after']:.3f} m; held-out winds "
            f"{out['rmse_heldout_wind_before']:.3f} -> {out['rmse_heldout_wind_after']:.3f} m"
        )
        print("learned", json.dumps(out["learned"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
