"""Controller names and model directories, turned into disturbance estimators.

A named controller (``nom``, ``dob`` or a trained variant) or a model directory written by
``piwan train`` becomes the ``disturbance.Estimator`` that the MPC of the closed loop reads.
Named variants are looked up by one rule, the same for every command and API call:

1. ``models_dir`` (``--models DIR`` on the command line) when given;
2. else ``$PIWAN_CHECKPOINTS`` when set;
3. else the shipped models (the repository's ``checkpoints/``; ``./checkpoints`` when the
   package was installed without them).

The library reads ``$PIWAN_CHECKPOINTS`` but never writes it: a directory is passed, not set.

Within a root, a model is found by the plant's aerodynamics and the sensing profile together
(``model_directory``): ``<root>/<aero>/<profile>/<variant>``, the first that exists of

1. the model of both (``full/mocap/pi-wan``; the ``basic`` and ``ideal`` levels are not
   written: ``mocap/pi-wan``, ``full/pi-wan``, ``pi-wan``);
2. the aerodynamics' ideal-sensing model (``full/pi-wan``);
3. the profile's model of the basic plant (``mocap/pi-wan``);
4. the root's model (``pi-wan``),

with a one-line notice on stderr whenever it is not the first. physics-dob's file follows
the aerodynamics alike (``<root>/full/physics-dob.json``, else the root's; none ships for
``full``: the coefficients identified on its data flew worse on the training cells than the
basic plant's, docs/results.md). The tuned
estimator settings (``dob.json``, ``pi-wan/adaptation.json``, physics-dob's ``profiles``)
are the root's under every aerodynamics: they were tuned once, on the basic plant.
``pi-wan-physics`` is physics-dob's filter with a learned remainder
(``piwan_jax.estimators.remainder``): its ``remainder.json`` is found by the variants' rule
(``full/pi-wan-physics``, else ``pi-wan-physics``) and flies the coefficients it was trained
against.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from piwan_jax.base import defaults
from piwan_jax.estimators import disturbance as disturbance_lib
from piwan_jax.model import checkpoint

NAMES = defaults.CONTROLLERS
LEARNED = defaults.VARIANTS


def shipped_root() -> Path:
    """The shipped models: the repository's ``checkpoints/``, else ``./checkpoints``."""
    shipped = Path(__file__).resolve().parents[2] / "checkpoints"
    return shipped if shipped.is_dir() else Path.cwd() / "checkpoints"


def checkpoint_root(models_dir=None) -> Path:
    """Where named variants are loaded from (see the module's rule)."""
    if models_dir is not None and str(models_dir) != "":
        return Path(models_dir)
    env = os.environ.get(defaults.CHECKPOINTS_ENV)
    if env:
        return Path(env)
    return shipped_root()


def check(controller: str) -> str:
    """``controller`` if it names a controller or an existing directory, else ``ValueError``."""
    if not isinstance(controller, str) or (
        controller not in NAMES and not Path(controller).is_dir()
    ):
        raise ValueError(
            f"unknown controller {controller!r}: choose one of {', '.join(NAMES)} or "
            "give a model directory written by `piwan train`"
        )
    return controller


def is_learned(controller: str) -> bool:
    """True for a trained variant's name or a model directory."""
    return controller not in defaults.UNLEARNED_CONTROLLERS


_NOTICED: set = set()


def model_directory(
    controller: str, models_dir=None, profile: str = "ideal", aero: str = "basic"
) -> Path:
    """The directory of a learned controller's model for a sensing ``profile`` and the
    plant's aerodynamics ``aero``, by the module's rule (a notice on stderr when it falls
    back)."""
    check(controller)
    controller = defaults.DERIVED.get(controller, controller)
    if controller not in (*LEARNED, defaults.PHYSICS_VARIANT):
        return Path(controller)
    root = checkpoint_root(models_dir)
    levels = [
        (a, p) for a in dict.fromkeys((aero, "basic")) for p in dict.fromkeys((profile, "ideal"))
    ]
    found = [root.joinpath(*_levels(a, p), controller) for a, p in levels]
    chosen = next((d for d in found if d.is_dir()), found[-1])
    if chosen != found[0]:
        wanted = " ".join(w for w in (profile, f"{aero}-aero") if w not in ("ideal", "basic-aero"))
        _notice(
            (profile, aero, controller, str(root)),
            f"notice: no {wanted} model of {controller} in {root}; using {chosen}",
        )
    return chosen


def _levels(aero: str, profile: str) -> tuple[str, ...]:
    """The sub-directories of a root for ``aero`` and ``profile`` (none for the defaults)."""
    return tuple(
        level
        for level, default in ((aero, "basic"), (profile, defaults.DEFAULT_SENSING))
        if level != default
    )


def load_model(
    controller: str, models_dir=None, profile: str = "ideal", aero: str = "basic"
) -> checkpoint.TrainedModel:
    """The trained model behind a learned controller name or a model directory."""
    if not is_learned(check(controller)):
        raise ValueError(f"controller {controller!r} has no trained model")
    return checkpoint.load_model(model_directory(controller, models_dir, profile, aero))


def make_estimator(
    controller: str,
    *,
    seed: int = 0,
    gain=defaults.ESTIMATOR_GAIN,
    n_t: int = defaults.ESTIMATOR_N_T,
    every: int = defaults.ESTIMATOR_EVERY,
    model: checkpoint.TrainedModel | None = None,
    models_dir=None,
    profile: str = "ideal",
    tuned: dict | None = None,
    aero: str = "basic",
) -> disturbance_lib.Estimator:
    """The estimator of a controller: ``nom`` and ``oracle`` none (the oracle's knowledge
    is in its prediction model), ``dob`` the observer, a variant name its model (training
    seed ``seed``) from ``checkpoint_root(models_dir)`` (per sensing ``profile`` and plant
    aerodynamics ``aero``, see ``model_directory``), or any model directory; ``model``
    reuses one already loaded.
    ``pi-wan-horizon`` and ``pi-wan-adaptive`` are PI-WAN's model with the residual along
    the horizon (and online adaptation); their tuned parameters come from the model
    directory's ``adaptation.json`` (the DOB's from the shipped ``checkpoints/dob.json``),
    else the defaults; ``tuned`` (``{}``: the defaults) overrides the file."""
    check(controller)
    if controller in ("nom", "oracle"):
        return disturbance_lib.make("none", n_t=n_t, every=every)
    if controller in ("physics-dob", defaults.PHYSICS_VARIANT):
        return physics_estimator(models_dir=models_dir, profile=profile, gain=gain, every=every,
                                 tuned=tuned, aero=aero,
                                 learned=controller == defaults.PHYSICS_VARIANT)  # fmt: skip
    if controller == "dob":
        tuned = _tuned(adaptation_file("dob"), "dob") if tuned is None else tuned
        # its window is chosen with the rest (a grid on the training trajectories)
        est = disturbance_lib.make("dob", gain=gain, n_t=int(tuned.get("n_t", n_t)), every=every)
        return _with_tuned(est, tuned)
    if model is None:
        model = load_model(controller, models_dir, profile, aero)
    if controller not in defaults.DERIVED:
        return disturbance_lib.make(
            "model", model=model, seed=seed, gain=gain, n_t=n_t, every=every
        )
    if tuned is None:
        tuned = _tuned(adaptation_file(controller, models_dir), controller)
    settings = dict(horizon_points=defaults.HORIZON_POINTS, horizon_gain=defaults.HORIZON_GAIN)
    if controller == "pi-wan-adaptive":
        settings.update(adaptation="lowpass", adapt={"bandwidth": defaults.ADAPT_BANDWIDTH})
        n_t = defaults.ADAPTIVE_N_T
    est = disturbance_lib.make(
        "model", model=model, seed=seed, gain=gain, n_t=n_t, every=every, **settings
    )
    return _with_tuned(est, tuned)


def physics_file(models_dir=None, aero: str = "basic") -> Path:
    """``physics-dob``'s file in a checkpoint root: the coefficients ``piwan identify``
    wrote and the filter settings tuned per sensing profile (``piwan_jax.estimators.identify``);
    ``<root>/<aero>/`` holds the file of a plant other than ``basic`` (the root's, with a
    notice, where it has none)."""
    from piwan_jax.estimators import identify

    root = checkpoint_root(models_dir)
    if aero != "basic":
        own = root / aero / identify.FILE
        if own.is_file():
            return own
        _notice(
            ("physics", aero, str(root)),
            f"notice: no {own}; physics-dob flies the coefficients of {root / identify.FILE}",
        )
    return root / identify.FILE


def physics_estimator(
    *, models_dir=None, profile: str = "ideal", gain=defaults.ESTIMATOR_GAIN,
    every: int = defaults.ESTIMATOR_EVERY, tuned: dict | None = None, aero: str = "basic",
    learned: bool = False, bound: str | None = None,
) -> disturbance_lib.Estimator:  # fmt: skip
    """``physics-dob``'s estimator from ``physics_file(models_dir)`` (the shipped one, with a
    notice, when that root has none): the identified coefficients and the settings tuned
    under ``profile`` (else ``ideal``'s, else the untuned defaults, with a notice); ``tuned``
    (``{}``: the defaults) overrides the file's settings.
    ``learned``: ``pi-wan-physics``, the same filter with the learned remainder of
    ``model_directory("pi-wan-physics", ...)`` and the coefficients it was trained against
    (``bound`` overrides the model's stored bound: ``"none"`` measures it unbounded); its
    filter settings are the model file's own ``profiles`` where it has them, else
    physics-dob's."""
    from piwan_jax.estimators import aero_filter, identify
    from piwan_jax.estimators import remainder as remainder_lib

    path = physics_file(models_dir, aero)
    if not path.is_file() and path != shipped_root() / identify.FILE:
        shipped = shipped_root() / identify.FILE
        _notice(("physics", str(path)), f"notice: no {path}; using {shipped}")
        path = shipped
    record = identify.read(path)
    learned_term, own_profiles = None, {}
    if learned:
        where = model_directory(defaults.PHYSICS_VARIANT, models_dir, profile, aero)
        shipped = model_directory(defaults.PHYSICS_VARIANT, shipped_root(), profile, aero)
        if not (where / remainder_lib.FILE).is_file() and (shipped / remainder_lib.FILE).is_file():
            # as physics-dob flies the shipped coefficients where a root has none
            _notice(("remainder", str(where)), f"notice: no {where / remainder_lib.FILE}; "
                    f"pi-wan-physics flies {shipped}")  # fmt: skip
            where = shipped
        learned_term, prior, rem_record = remainder_lib.load(where, bound=bound)
        own_profiles = rem_record.get("profiles", {})
    else:
        found = record.get("identified")
        if not found:
            raise ValueError(
                f"physics-dob needs the drag coefficients in {path}: run `piwan identify "
                "--data DATASET --out DIR` on a dataset of your vehicle and pass --models DIR"
            )
        prior = aero_filter.Coefficients.of(found["rotor_drag"], found["cda"])
    if tuned is None and profile in own_profiles:
        tuned = own_profiles[profile].get("params", {})
    if tuned is None:
        profiles = record.get("profiles", {})
        base = checkpoint_root(models_dir) / identify.FILE
        if not profiles and path != base and base.is_file():
            # another plant's coefficients, the settings tuned once on the basic plant
            profiles, path = identify.read(base).get("profiles", {}), base
        chosen = profile if profile in profiles else "ideal"
        if chosen not in profiles:
            _notice(("physics-tuned", str(path)), f"notice: {path} has no tuned settings; "
                    "physics-dob flies the untuned defaults")  # fmt: skip
        elif chosen != profile:
            _notice(("physics-tuned", profile, str(path)), f"notice: {path} has no {profile} "
                    "settings of physics-dob; using the ideal ones")  # fmt: skip
        tuned = profiles.get(chosen, {}).get("params", {})
    filt = dict(tuned.get("filter", {}))
    est = disturbance_lib.make(
        "physics", gain=gain, n_t=int(tuned.get("n_t", _dob_window())), every=every,
        physics=aero_filter.make(prior, filt, remainder=learned_term),
    )  # fmt: skip
    return _with_tuned(est, {k: v for k, v in tuned.items() if k not in ("filter", "n_t")})


def _dob_window() -> int:
    """The observer's shipped window (``checkpoints/dob.json``): physics-dob's untuned one."""
    return int(_tuned(adaptation_file("dob"), "dob").get("n_t", defaults.ESTIMATOR_N_T))


def _notice(key, text: str) -> None:
    if key not in _NOTICED:
        _NOTICED.add(key)
        print(text, file=sys.stderr)


def adaptation_file(controller: str, models_dir=None) -> Path:
    """Where a derived controller's tuned parameters live: ``adaptation.json`` in its
    model's directory of ``checkpoint_root(models_dir)``, one file for every sensing profile
    (the parameters are learned under ``mocap``; see experiments/tune_adaptation.py); the
    observer's in the shipped ``checkpoints/dob.json``."""
    if controller == "dob":
        return shipped_root() / "dob.json"
    return checkpoint_root(models_dir) / defaults.DERIVED[controller] / defaults.ADAPTATION_FILE


def _tuned(path: Path, controller: str) -> dict:
    """The tuned parameters of ``controller`` in a sidecar JSON file (``{}`` when absent)."""
    if not path.is_file():
        return {}
    import json

    try:
        entry = json.loads(path.read_text()).get("controllers", {}).get(controller, {})
    except (OSError, ValueError) as err:
        raise ValueError(f"cannot read tuned parameters from {path}: {err}") from err
    return entry.get("params", {})


def _with_tuned(est: disturbance_lib.Estimator, tuned: dict) -> disturbance_lib.Estimator:
    """``est`` with the traced parameters a tuning run learned (``tuning.describe``'s keys:
    ``gain``, ``window_weights``, ``horizon_gain``, ``bandwidth``)."""
    if not tuned:
        return est
    import jax.numpy as jnp
    import numpy as np

    out = est
    if "gain" in tuned:
        out = out.replace(gain=jnp.asarray(tuned["gain"], jnp.float32).reshape(3))
    if "window_weights" in tuned:
        w = np.asarray(tuned["window_weights"], dtype=float)
        if w.shape != (est.n_t,) or not np.all(w > 0):
            raise ValueError(f"tuned window_weights must be {est.n_t} positive numbers, got {w}")
        out = out.replace(log_weights=jnp.asarray(np.log(w), jnp.float32))
    if "horizon_gain" in tuned and est.horizon_points:
        out = out.replace(horizon_gain=jnp.asarray(tuned["horizon_gain"], jnp.float32).reshape(3))
    if "bandwidth" in tuned and est.adaptation != "none":
        adapt = est.adapt.replace(
            log_bandwidth=jnp.asarray(np.log(float(tuned["bandwidth"])), jnp.float32)
        )
        out = out.replace(adapt=adapt)
    return out


def identified_prior(path=None):
    """``(coefficients, path)``: the drag law's identified coefficients that
    ``pi-wan-physics``' remainder is trained against, read from ``path`` (a
    ``physics-dob.json``; the shipped one by default), or a ``ValueError`` that says how to
    make one."""
    from piwan_jax.estimators import aero_filter, identify

    prior_file = Path(path) if path else shipped_root() / identify.FILE
    found = identify.read(prior_file).get("identified")
    if not found:
        raise ValueError(
            f"{prior_file} holds no identified coefficients: run `piwan identify --data "
            "DATASET --out DIR` and pass --prior DIR/physics-dob.json"
        )
    return aero_filter.Coefficients.of(found["rotor_drag"], found["cda"]), prior_file
