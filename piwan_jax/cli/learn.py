"""``piwan train`` and ``piwan identify``: learned variants and physics-dob's coefficients."""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

from piwan_jax.base import defaults
from piwan_jax.cli.common import _command_line, _emit, _ints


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
    train.add_argument(
        "--out", default=None,
        help="model directory (default: where the lookup rule finds a model of the data's "
        f"plant and sensing in {defaults.USER_MODELS}, "
        f"{defaults.USER_MODELS}[/full][/pid][/mocap]/VARIANT; fly it with --models "
        f"{defaults.USER_MODELS})",
    )  # fmt: skip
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
        help="pi-wan-physics: the remainder reads the rotor-speed ratio and the input's body "
        "rates besides the airspeed (the commanded rates in simulated data; in a log, what "
        "its rate columns hold: experiments/neural_fly_csv.py writes the measured rates)",
    )  # fmt: skip
    train.add_argument(
        "--no-rates", dest="rates", action="store_false", default=None,
        help="pi-wan-physics: learn the acceleration only, not the body-rate offset",
    )  # fmt: skip
    train.add_argument(
        "--choose-design", action="store_true",
        help="pi-wan-physics: choose what the remainder reads (the airspeed alone, or with "
        "the rotor-speed ratio and the rates) leaving one training flight out at a time, "
        "by the prediction 0.4 s ahead; the choice and its table go into the model's file",
    )  # fmt: skip
    train.add_argument("--json", action="store_true")
    train.set_defaults(func=_cmd_train)


def _cmd_train_remainder(args) -> int:

    from piwan_jax.control import controllers
    from piwan_jax.estimators import remainder
    from piwan_jax.learn import dataset as data
    from piwan_jax.learn import train_remainder

    unused = [f"--{k}" for k in ("channels", "window") if getattr(args, k) is not None]
    if unused:
        raise ValueError(
            f"{', '.join(unused)} do not apply to pi-wan-physics (an MLP of the state)"
        )
    prior, _ = controllers.identified_prior(args.prior)
    overrides = {"seed": int(args.seeds[0])}
    for name in ("epochs", "steps_per_epoch", "batch_size", "lam", "bound", "inputs", "rates"):
        value = getattr(args, name)
        if value is not None:
            overrides[name] = value
    cfg = train_remainder.RemainderConfig(**overrides)
    dataset = data.load(args.data)
    _default_out(args, dataset)
    start = time.perf_counter()
    design = None
    if args.choose_design:
        if args.inputs is not None:
            raise ValueError("--choose-design chooses --inputs itself: give one or the other")
        chosen, design = train_remainder.choose_design(dataset, prior, cfg)
        cfg = dataclasses.replace(cfg, **train_remainder.DESIGNS[chosen])
    model, report = train_remainder.fit(dataset, prior, cfg)
    meta = {
        **data.provenance(dataset, args.data, _command_line()),
        "prior_file": str(args.prior or "checkpoints/physics-dob.json (the shipped one)"),
        "report": report,
        "train_wall_s": round(time.perf_counter() - start, 1),
    }
    if design is not None:
        meta["design"] = design
    path = remainder.save(args.out, model, prior, meta)
    out = {
        "variant": defaults.PHYSICS_VARIANT,
        "model": str(path),
        "val_rmse_law": report["val_rmse_law"],
        "val_rmse_with_remainder": report["val_rmse_with_remainder"],
        "wall_s": meta["train_wall_s"],
    }
    if design is not None:
        out["design"] = {k: design[k] for k in ("chosen", "criterion")}
        out["design"]["pooled"] = {k: v["pooled"] for k, v in design["designs"].items()}
    return _emit(args, out, f"wrote {path}: {out}")


def _default_out(args, dataset) -> str:
    """``--out`` when given, else the first level of the registry's lookup rule for the
    plant and sensing the data were flown under (``layout.model_path``) in the user's root
    ``defaults.USER_MODELS``, never the shipped ``checkpoints/``: a model trained on the
    PID's data lands where a PID flight with ``--models runs/models`` looks for it."""
    if args.out is None:
        import json

        from piwan_jax.control import layout

        sensing = json.loads(dataset.meta or "{}").get("sensing")
        profile = sensing.get("profile", "ideal") if isinstance(sensing, dict) else "ideal"
        args.out = str(
            layout.model_path(
                defaults.USER_MODELS, args.variant, profile, dataset.aero, dataset.rate_loop
            )
        )
    return args.out


def _cmd_train(args) -> int:

    from piwan_jax.learn import dataset as data
    from piwan_jax.learn import train

    if args.variant == defaults.PHYSICS_VARIANT:
        return _cmd_train_remainder(args)
    only = ("prior", "bound", "inputs", "rates")
    unused = [f"--{k}" for k in only if getattr(args, k) is not None]
    unused += ["--choose-design"] if args.choose_design else []
    if unused:
        raise ValueError(f"{', '.join(unused)} apply to pi-wan-physics only")
    overrides = {}
    for name in ("epochs", "steps_per_epoch", "batch_size", "lam", "channels", "window"):
        value = getattr(args, name)
        if value is not None:
            overrides[name] = value
    cfg = train.TrainConfig(variant=args.variant, **overrides)
    dataset = data.load(args.data)
    _default_out(args, dataset)
    workdir = args.workdir or f"{args.out}.work"
    start = time.perf_counter()
    state, history, norm = train.fit(
        cfg, dataset, seeds=args.seeds, workdir=workdir, progress=not args.json
    )
    meta = {
        "seeds": len(args.seeds),
        "seed_values": list(args.seeds),
        **data.provenance(dataset, args.data, _command_line()),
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
        "areas, one unknown constant wind per episode) on a dataset's acceleration residuals, "
        "with the structure's further terms (--terms: the thrust map's gain error about "
        "hover, inflow, translational lift) each kept only where a held-out fit on half the "
        "flights says the data excite it; writes the coefficients, the test, the command and "
        "the dataset's checksum into "
        "DIR/physics-dob.json (tuned filter settings already there are kept). Fly them with "
        "`--controller physics-dob --models DIR`.",
    )
    ident.add_argument("--data", default="data/train.npz", help="dataset (.npz)")
    ident.add_argument(
        "--out", default=defaults.USER_MODELS,
        help=f"models root to write DIR/physics-dob.json into (default {defaults.USER_MODELS}; "
        "fly it with --models DIR)",
    )  # fmt: skip
    ident.add_argument("--iterations", type=int, default=30, help="Gauss-Newton steps")
    ident.add_argument(
        "--terms", type=_terms, default=None,
        help="the further terms to test, comma-separated, or 'none' for the two drags alone "
        "(default: thrust_gain,inflow,lift)",
    )  # fmt: skip
    ident.add_argument("--json", action="store_true")
    ident.set_defaults(func=_cmd_identify)


def _terms(text: str) -> tuple[str, ...]:
    """``--terms``: names of ``aero_filter.TERMS``, comma-separated, or ``none``."""
    from piwan_jax.estimators import aero_filter

    names = tuple(t.strip() for t in text.split(",") if t.strip())
    if names == ("none",):
        return ()
    unknown = [t for t in names if t not in aero_filter.TERMS]
    if unknown or not names:
        raise argparse.ArgumentTypeError(
            f"unknown terms {unknown or text!r}: give some of {','.join(aero_filter.TERMS)}, "
            "or none"
        )
    return names


def _cmd_identify(args) -> int:

    from piwan_jax.estimators import identify
    from piwan_jax.learn import dataset as data

    dataset = data.load(args.data)
    start = time.perf_counter()
    terms = {} if args.terms is None else {"terms": args.terms}
    found = identify.identify(dataset, iterations=args.iterations, **terms)
    entry = identify.report(found, dataset)
    entry.update(identify.provenance(data.provenance(dataset, args.data, _command_line())))
    entry["wall_s"] = round(time.perf_counter() - start, 1)
    path = identify.write(Path(args.out) / identify.FILE, identified=entry)
    out = {"file": str(path), **entry}
    return _emit(args, out, f"wrote {path}: {out}")
