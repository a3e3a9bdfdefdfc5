"""Controller names and model directories, turned into disturbance estimators.

A named controller (``nom``, ``dob`` or a trained variant) or a model directory written by
``piwan train`` becomes the ``disturbance.Estimator`` that the MPC of the closed loop reads.
Named variants are looked up by one rule, the same for every command and API call:

1. ``models_dir`` (``--models DIR`` on the command line) when given;
2. else ``$PIWAN_CHECKPOINTS`` when set;
3. else the shipped models (the repository's ``checkpoints/``; ``./checkpoints`` when the
   package was installed without them).

The library reads ``$PIWAN_CHECKPOINTS`` but never writes it: a directory is passed, not set.

Within a root, a model is found by the plant's aerodynamics, its body-rate loop and the
sensing profile together (``model_directory``): ``<root>/<aero>/<rate loop>/<profile>/
<variant>``, the first that exists of

1. the model of all three (``full/pid/mocap/pi-wan``; the ``basic``, ``p`` and ``ideal``
   levels are not written: ``mocap/pi-wan``, ``full/pi-wan``, ``pid/pi-wan``, ``pi-wan``;
   the PID, the default plant's loop since issue 46, has its level because the P loop's
   models were shipped before it existed);
2. the aerodynamics' ideal-sensing model of the rate loop (``full/pid/pi-wan``);
3. the profile's model of the basic plant with the rate loop (``pid/mocap/pi-wan``), then
   that rate loop's root model (``pid/pi-wan``);
4. the same four for the P rate loop (``full/mocap/pi-wan``, ``full/pi-wan``,
   ``mocap/pi-wan``, ``pi-wan``: every model trained before the PID existed),

with a one-line notice on stderr whenever it is not the first. physics-dob's file follows
the aerodynamics alike (``<root>/full/physics-dob.json``, else the root's; none ships for
``full``: the coefficients identified on its data flew worse on the training cells than the
basic plant's, docs/results.md). The tuned
estimator settings (``dob.json``, ``pi-wan/adaptation.json``, physics-dob's ``profiles``)
are the root's under every aerodynamics and rate loop: they were tuned once, on the basic
plant with the P loop. The MPC weights tuned through the loop (``weights.json``,
``tuned_scales``) are the root's too: one set per controller family (``term_of``) with the
actuator model off and one with it on, tuned on the basic plant with the PID.
``pi-wan-physics`` is physics-dob's filter with a learned remainder
(``piwan_jax.estimators.remainder``): its ``remainder.json`` is found by the variants' rule
(``full/pi-wan-physics``, else ``pi-wan-physics``) and flies the coefficients it was trained
against.
"""

from __future__ import annotations

import dataclasses
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from piwan_jax.base import defaults
from piwan_jax.estimators import disturbance as disturbance_lib
from piwan_jax.model import checkpoint

TERM_NAMES = ("held", "physics", "oracle")  # ``mpc_controller.TERMS``: what the MPC adds


@dataclasses.dataclass(frozen=True)
class Request:
    """What building a controller's estimator reads (``make_estimator``'s keywords)."""

    controller: str
    seed: int = 0  # the training seed of a learned model
    gain: Any = defaults.ESTIMATOR_GAIN
    n_t: int = defaults.ESTIMATOR_N_T
    every: int = defaults.ESTIMATOR_EVERY
    model: Any = None  # a ``checkpoint.TrainedModel`` already loaded
    models_dir: Any = None
    profile: str = "ideal"
    tuned: dict | None = None  # overrides the settings file (``{}``: the defaults)
    aero: str = "basic"
    # the plant's body-rate loop (``vehicle.QuadParams.rate_loop``)
    rate_loop: str = defaults.DEFAULT_RATE_LOOP


@dataclasses.dataclass(frozen=True)
class Entry:
    """One named controller: everything the command, the sweeps, the matrix, tuning,
    reproduce and the model lookup read of it.

    * ``estimator(request) -> disturbance.Estimator``: its disturbance estimator;
    * ``term``: what its MPC adds to the nominal model (a name of ``TERM_NAMES``: ``"held"``
      the estimate held over the horizon or per stage, ``"physics"`` the drag law,
      ``"oracle"`` the plant's law told the privileged truth);
    * ``model``: the directory, under the lookup rule, of the model it flies (``None``:
      none); ``network``: that directory holds a trained network (``load_model``);
    * ``settings``: its tuned settings file, ``settings(models_dir) -> Path`` (``None``:
      none).
    """

    name: str
    estimator: Callable[[Request], Any]
    term: str = "held"
    model: str | None = None
    network: bool = False
    settings: Callable[[Any], Path] | None = None

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name or "/" in self.name:
            raise ValueError(f"a controller's name is a non-empty word, got {self.name!r}")
        if self.term not in TERM_NAMES:
            raise ValueError(f"unknown term {self.term!r}: choose one of {', '.join(TERM_NAMES)}")
        if not callable(self.estimator):
            raise ValueError(f"{self.name}: estimator must build an Estimator from a Request")


_ENTRIES: dict[str, Entry] = {}


def register(entry: Entry) -> Entry:
    """Add a named controller; a ``ValueError`` for a name already taken."""
    if entry.name in _ENTRIES:
        raise ValueError(f"a controller named {entry.name!r} is registered already")
    _ENTRIES[entry.name] = entry
    return entry


def unregister(name: str) -> None:
    """Remove a controller ``register`` added (the shipped ones stay)."""
    if name in defaults.CONTROLLERS:
        raise ValueError(f"{name!r} ships with the package and cannot be removed")
    _ENTRIES.pop(name, None)


def entry(name: str) -> Entry | None:
    """The entry of a controller name, ``None`` for a model directory."""
    return _ENTRIES.get(name)


def names() -> tuple[str, ...]:
    """Every controller name: the shipped ones (``defaults.CONTROLLERS``), then any
    registered since."""
    return tuple(_ENTRIES)


def term_of(controller: str) -> str:
    """What the MPC of ``controller`` adds to the nominal model (``Entry.term``)."""
    found = _ENTRIES.get(controller)
    return "held" if found is None else found.term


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
        controller not in _ENTRIES and not Path(controller).is_dir()
    ):
        raise ValueError(
            f"unknown controller {controller!r}: choose one of {', '.join(names())} or "
            "give a model directory written by `piwan train`"
        )
    return controller


def is_learned(controller: str) -> bool:
    """True for a trained variant's name or a model directory."""
    found = _ENTRIES.get(controller)
    return found is None or found.network


_NOTICED: set = set()


def model_directory(
    controller: str,
    models_dir=None,
    profile: str = "ideal",
    aero: str = "basic",
    rate_loop: str = defaults.DEFAULT_RATE_LOOP,
) -> Path:
    """The directory of a learned controller's model for a sensing ``profile``, the
    plant's aerodynamics ``aero`` and its rate loop ``rate_loop``, by the module's rule (a
    notice on stderr when it falls back)."""
    check(controller)
    found = _ENTRIES.get(controller)
    if found is None or found.model is None:
        return Path(controller)
    controller = found.model
    root = checkpoint_root(models_dir)
    levels = [
        (r, a, p)
        for r in dict.fromkeys((rate_loop, defaults.UNWRITTEN_RATE_LOOP))
        for a in dict.fromkeys((aero, "basic"))
        for p in dict.fromkeys((profile, "ideal"))
    ]
    found = [model_path(root, controller, p, a, r) for r, a, p in levels]
    chosen = next((d for d in found if d.is_dir()), found[-1])
    # no notice where nothing exists at all: the caller's error says what to do
    if chosen != found[0] and chosen.is_dir():
        asked = (profile, f"{aero}-aero", f"{rate_loop}-rate-loop")
        wanted = " ".join(w for w in asked if w not in ("ideal", "basic-aero", "p-rate-loop"))
        _notice(
            (profile, aero, rate_loop, controller, str(root)),
            f"notice: no {wanted} model of {controller} in {root}; using {chosen}",
        )
    return chosen


def model_path(
    root,
    model: str,
    profile: str = "ideal",
    aero: str = "basic",
    rate_loop: str = defaults.DEFAULT_RATE_LOOP,
) -> Path:
    """Where ``model`` of ``profile``, ``aero`` and ``rate_loop`` lives in a root, the first
    level of the lookup rule (``<root>[/<aero>][/pid][/<profile>]/<model>``); where a
    trainer writes it."""
    return Path(root).joinpath(*_levels(aero, profile, rate_loop), model)


def _levels(
    aero: str, profile: str, rate_loop: str = defaults.DEFAULT_RATE_LOOP
) -> tuple[str, ...]:
    """The sub-directories of a root for ``aero``, ``rate_loop`` and ``profile`` (none for
    the defaults)."""
    return tuple(
        level
        for level, default in (
            (aero, "basic"), (rate_loop, defaults.UNWRITTEN_RATE_LOOP),
            (profile, defaults.DEFAULT_SENSING),
        )
        if level != default
    )  # fmt: skip


def plant_keys(params) -> dict:
    """``{"aero": ..., "rate_loop": ...}`` of a vehicle's parameters
    (``vehicle.QuadParams``): the plant's levels of the lookup rule, as keywords."""
    return {"aero": params.aero, "rate_loop": params.rate_loop}


def load_model(
    controller: str,
    models_dir=None,
    profile: str = "ideal",
    aero: str = "basic",
    rate_loop: str = defaults.DEFAULT_RATE_LOOP,
) -> checkpoint.TrainedModel:
    """The trained model behind a learned controller name or a model directory."""
    if not is_learned(check(controller)):
        raise ValueError(f"controller {controller!r} has no trained model")
    return checkpoint.load_model(model_directory(controller, models_dir, profile, aero, rate_loop))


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
    rate_loop: str = defaults.DEFAULT_RATE_LOOP,
) -> disturbance_lib.Estimator:
    """The estimator of a controller: ``nom`` and ``oracle`` none (the oracle's knowledge
    is in its prediction model), ``dob`` the observer, a variant name its model (training
    seed ``seed``) from ``checkpoint_root(models_dir)`` (per sensing ``profile``, plant
    aerodynamics ``aero`` and rate loop ``rate_loop``, see ``model_directory``), or any
    model directory; ``model``
    reuses one already loaded.
    ``pi-wan-horizon`` and ``pi-wan-adaptive`` are PI-WAN's model with the residual along
    the horizon (and online adaptation); their tuned parameters come from the model
    directory's ``adaptation.json`` (the DOB's from the shipped ``checkpoints/dob.json``),
    else the defaults; ``tuned`` (``{}``: the defaults) overrides the file."""
    check(controller)
    request = Request(controller, seed=seed, gain=gain, n_t=n_t, every=every, model=model,
                      models_dir=models_dir, profile=profile, tuned=tuned, aero=aero,
                      rate_loop=rate_loop)  # fmt: skip
    found = _ENTRIES.get(controller)
    return (found.estimator if found is not None else _learned)(request)


# --- the shipped controllers' estimators ------------------------------------------------------


def _none(req: Request) -> disturbance_lib.Estimator:
    # nom and the oracle: the oracle's knowledge is in its prediction model
    return disturbance_lib.make("none", n_t=req.n_t, every=req.every)


def _observer(req: Request) -> disturbance_lib.Estimator:
    tuned = (
        _tuned(adaptation_file("dob", req.models_dir), "dob") if req.tuned is None else req.tuned
    )
    # its window is chosen with the rest (a grid on the training trajectories)
    n_t = int(tuned.get("n_t", req.n_t))
    est = disturbance_lib.make("dob", gain=req.gain, n_t=n_t, every=req.every)
    return _with_tuned(est, tuned)


def _model(req: Request) -> checkpoint.TrainedModel:
    """The request's trained model: the one it brings, else the lookup rule's."""
    if req.model is not None:
        return req.model
    return load_model(req.controller, req.models_dir, req.profile, req.aero, req.rate_loop)


def _learned(req: Request) -> disturbance_lib.Estimator:
    # a trained variant or a model directory
    return disturbance_lib.make(
        "model", model=_model(req), seed=req.seed, gain=req.gain, n_t=req.n_t, every=req.every
    )


def _along_horizon(req: Request, adaptive: bool) -> disturbance_lib.Estimator:
    # PI-WAN's model with its residual along the horizon (and online adaptation)
    model = _model(req)
    tuned = req.tuned
    if tuned is None:
        tuned = _tuned(adaptation_file(req.controller, req.models_dir), req.controller)
    settings = dict(horizon_points=defaults.HORIZON_POINTS, horizon_gain=defaults.HORIZON_GAIN)
    n_t = req.n_t
    if adaptive:
        settings.update(adaptation="lowpass", adapt={"bandwidth": defaults.ADAPT_BANDWIDTH})
        n_t = defaults.ADAPTIVE_N_T
    est = disturbance_lib.make(
        "model", model=model, seed=req.seed, gain=req.gain, n_t=n_t, every=req.every, **settings
    )
    return _with_tuned(est, tuned)


def _physics(req: Request, learned: bool) -> disturbance_lib.Estimator:
    return physics_estimator(
        models_dir=req.models_dir, profile=req.profile, gain=req.gain, every=req.every,
        tuned=req.tuned, aero=req.aero, learned=learned, rate_loop=req.rate_loop,
    )  # fmt: skip


def _register_shipped() -> None:
    def adaptation(name):
        return lambda models_dir: adaptation_file(name, models_dir)

    entries = [Entry("nom", _none)]
    entries += [Entry(v, _learned, model=v, network=True) for v in defaults.VARIANTS]
    entries += [
        Entry(name, lambda req, a=name == "pi-wan-adaptive": _along_horizon(req, a),
              model=model, network=True, settings=adaptation(name))
        for name, model in defaults.DERIVED.items()
    ]  # fmt: skip
    entries += [
        Entry("dob", _observer, settings=lambda models_dir: adaptation_file("dob", models_dir)),
        Entry("physics-dob", lambda req: _physics(req, False), term="physics",
              settings=lambda models_dir: physics_file(models_dir)),
        Entry(defaults.PHYSICS_VARIANT, lambda req: _physics(req, True), term="physics",
              model=defaults.PHYSICS_VARIANT, settings=lambda models_dir: physics_file(models_dir)),
        Entry("oracle", _none, term="oracle"),
    ]  # fmt: skip
    for e in entries:
        register(e)


_register_shipped()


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


def physics_paths(
    *, models_dir=None, profile: str = "ideal", aero: str = "basic", learned: bool = False,
    rate_loop: str = defaults.DEFAULT_RATE_LOOP,
) -> tuple[Path, Path | None]:  # fmt: skip
    """``(coefficients file, remainder directory or None)`` that physics-dob (``learned``:
    pi-wan-physics) flies from ``checkpoint_root(models_dir)``: the root's own, else the
    shipped ones, with a notice that names the shipped path it takes instead."""
    from piwan_jax.estimators import identify
    from piwan_jax.estimators import remainder as remainder_lib

    path = physics_file(models_dir, aero)
    if not path.is_file() and path != shipped_root() / identify.FILE:
        shipped = shipped_root() / identify.FILE
        _notice(("physics", str(path)), f"notice: no {path}; using {shipped}")
        path = shipped
    if not learned:
        return path, None
    keys = (profile, aero, rate_loop)
    where = model_directory(defaults.PHYSICS_VARIANT, models_dir, *keys)
    shipped = model_directory(defaults.PHYSICS_VARIANT, shipped_root(), *keys)
    if not (where / remainder_lib.FILE).is_file() and (shipped / remainder_lib.FILE).is_file():
        # as physics-dob flies the shipped coefficients where a root has none
        _notice(("remainder", str(where)), f"notice: no {where / remainder_lib.FILE}; "
                f"pi-wan-physics flies {shipped}")  # fmt: skip
        where = shipped
    return path, where


def sources(
    controller: str,
    models_dir=None,
    profile: str = "ideal",
    aero: str = "basic",
    rate_loop: str = defaults.DEFAULT_RATE_LOOP,
) -> dict:
    """What ``controller``'s estimator reads, as a record names it: ``{"model": dir,
    "model_sha256": ...}`` for a trained network (``base.io.digest`` of its directory),
    ``{"settings": file, "settings_sha256": ...}`` for a tuned settings file, the
    coefficients file and the remainder's directory for the physics controllers; ``{}`` for
    one that reads nothing (``nom``, ``oracle``). Paths are resolved by the same rules, and
    with the same notices, as building the estimator."""
    from piwan_jax.base import io

    check(controller)
    found = _ENTRIES.get(controller)
    out: dict = {}

    def add(key, path):
        if path is not None and Path(path).exists():
            out[key], out[f"{key}_sha256"] = str(path), io.digest(path)

    if found is None or found.network:
        add("model", model_directory(controller, models_dir, profile, aero, rate_loop))
    if found is not None and found.term == "physics":
        learned = controller == defaults.PHYSICS_VARIANT
        path, where = physics_paths(
            models_dir=models_dir, profile=profile, aero=aero, learned=learned,
            rate_loop=rate_loop,
        )  # fmt: skip
        add("coefficients", path)
        add("model", where)
    elif found is not None and found.settings is not None:
        add("settings", found.settings(models_dir))
    return out


def physics_estimator(
    *, models_dir=None, profile: str = "ideal", gain=defaults.ESTIMATOR_GAIN,
    every: int = defaults.ESTIMATOR_EVERY, tuned: dict | None = None, aero: str = "basic",
    learned: bool = False, bound: str | None = None, rate_loop: str = defaults.DEFAULT_RATE_LOOP,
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

    path, where = physics_paths(
        models_dir=models_dir, profile=profile, aero=aero, learned=learned, rate_loop=rate_loop
    )
    record = identify.read(path)
    learned_term, own_profiles = None, {}
    if learned:
        learned_term, prior, rem_record = remainder_lib.load(where, bound=bound)
        own_profiles = rem_record.get("profiles", {})
    else:
        prior = _identified(record, path, "pass --models DIR")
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
    observer's ``dob.json`` in the root, else the shipped ``checkpoints/dob.json`` (with a
    notice naming it: a root of another vehicle flies the observer tuned for the simulated
    one)."""
    if controller == "dob":
        name = defaults.OBSERVER_FILE
        own, shipped = checkpoint_root(models_dir) / name, shipped_root() / name
        if own.is_file() or own == shipped:
            return own
        _notice(
            ("dob", str(own)), f"notice: no {own}; the observer flies the settings of {shipped}"
        )
        return shipped
    found = _ENTRIES.get(controller)
    model = found.model if found is not None and found.model else controller
    return checkpoint_root(models_dir) / model / defaults.ADAPTATION_FILE


def weights_file(models_dir=None) -> Path:
    """The MPC weights tuned through the loop, one set per controller family (``term_of``:
    ``held``, ``physics``, ``oracle``) with the actuator model off and on, and each
    controller's better setting of the actuator model on the training cells
    (``experiments/tune_weights.py`` writes it): ``weights.json`` in the checkpoint root."""
    return checkpoint_root(models_dir) / defaults.WEIGHTS_FILE


def _weights_record(models_dir=None) -> dict:
    return _settings_file(weights_file(models_dir), "tuned MPC weights")


def _settings_file(path: Path, what: str) -> dict:
    """A settings file's JSON (``{}`` when absent), or a ``ValueError`` naming ``what``."""
    if not path.is_file():
        return {}
    import json

    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ValueError(f"cannot read {what} from {path}: {err}") from err


def tuned_scales(controller: str, actuator_model: bool = False, models_dir=None):
    """``(q_scale (10,), r_scale (4,))`` on the paper's weights that ``controller``'s family
    was tuned to with the actuator model ``actuator_model``, or ``None`` where the root's
    ``weights.json`` has none (the paper's weights fly)."""
    family = _weights_record(models_dir).get("families", {}).get(term_of(controller), {})
    entry = family.get("on" if actuator_model else "off", {}).get("params")
    if not entry:
        return None
    q, r = entry.get("q_scale"), entry.get("r_scale")
    if q is None or r is None or len(q) != 10 or len(r) != 4 or min(q + r) <= 0:
        raise ValueError(
            f"{weights_file(models_dir)}: the {term_of(controller)} family's weights need "
            f"10 positive q_scale and 4 positive r_scale values, got {q!r}, {r!r}"
        )
    return tuple(q), tuple(r)


def best_actuator_model(controller: str, models_dir=None, aero: str = "basic") -> bool:
    """Whether ``controller`` flew the training cells of the plant's law ``aero`` better with
    the actuator model than without (each with its tuned weights; ``weights.json``'s
    ``actuator_model`` table, one per law; the basic plant's where ``aero`` has none);
    ``False`` where the table has no entry for it."""
    tables = _weights_record(models_dir).get("actuator_model", {})
    table = tables.get(aero) or tables.get("basic", {})
    return table.get(controller, {}).get("best") == "on"


def check_actuator_model(actuator_model):
    """``actuator_model`` if it is ``True``, ``False`` or a name of
    ``defaults.ACTUATOR_MODELS``, else a ``ValueError`` naming them."""
    if isinstance(actuator_model, str) and actuator_model not in defaults.ACTUATOR_MODELS:
        raise ValueError(
            f"actuator_model must be True, False or one of "
            f"{', '.join(defaults.ACTUATOR_MODELS)}, got {actuator_model!r}"
        )
    return actuator_model


def resolve_actuator_model(
    controller: str, actuator_model, models_dir=None, aero: str = "basic"
) -> bool:
    """``actuator_model`` (``True``/``False``, or ``"on"``/``"off"``/``"best"``:
    ``defaults.ACTUATOR_MODELS``) as the bool ``controller`` flies on a plant of ``aero``."""
    if isinstance(check_actuator_model(actuator_model), str):
        if actuator_model == "best":
            return best_actuator_model(controller, models_dir, aero)
        return actuator_model == "on"
    return bool(actuator_model)


def _tuned(path: Path, controller: str) -> dict:
    """The tuned parameters of ``controller`` in a sidecar JSON file (``{}`` when absent)."""
    record = _settings_file(path, "tuned parameters")
    return record.get("controllers", {}).get(controller, {}).get("params", {})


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
    from piwan_jax.estimators import identify

    prior_file = Path(path) if path else shipped_root() / identify.FILE
    return _identified(
        identify.read(prior_file), prior_file, "pass --prior DIR/physics-dob.json"
    ), prior_file


def _identified(record: dict, path, then: str):
    """The identified ``aero_filter.Coefficients`` of a ``physics-dob.json`` record, or a
    ``ValueError`` that says how to make them (``then``: what to pass after)."""
    from piwan_jax.estimators import aero_filter

    found = record.get("identified")
    if not found:
        raise ValueError(
            f"{path} holds no identified drag coefficients: run `piwan identify --data "
            f"DATASET --out DIR` on a dataset of your vehicle and {then}"
        )
    return aero_filter.Coefficients.from_record(found)
