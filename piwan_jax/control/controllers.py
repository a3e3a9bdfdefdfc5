"""A name becomes a controller once: ``resolve`` then ``build``.

``resolve(name, params, settings)`` reads every file the named controller needs, once: its
trained model (``control.layout``'s rule), its tuned estimator settings, physics-dob's
coefficients and remainder, the tuned MPC weights and the actuator-model table
(``control.settings_files``), into a frozen ``ControllerSpec`` that also says which files it
read and which fallbacks it took (``spec.record()``, what every command's JSON carries).
``build(spec, plant)`` makes the ``MPCController`` from the spec alone, reading nothing; a
sweep resolves a controller once and builds it once per training seed.

``mpc_controller(name, plant, ...)`` is the two in one call, and ``make_estimator`` the
estimator alone.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from piwan_jax.base import defaults, notices
from piwan_jax.control import layout, registry, settings_files
from piwan_jax.control import mpc as mpc_lib
from piwan_jax.control import mpc_controller as mpc_controller_lib
from piwan_jax.control.config import ControllerSettings
from piwan_jax.estimators import aero_filter
from piwan_jax.estimators import disturbance as disturbance_lib
from piwan_jax.estimators import moment as moment_lib
from piwan_jax.model import checkpoint


@dataclasses.dataclass(frozen=True)
class PhysicsRead:
    """What physics-dob (or pi-wan-physics) flies, as read from the root."""

    prior: aero_filter.Coefficients  # the identified drag law (the remainder's own prior)
    remainder: Any  # pi-wan-physics: the learned remainder (``remainder.Remainder``); None
    tuned: dict  # the filter settings of the sensing profile and the observer's parameters
    window: int  # the observer's window on the remainder


@dataclasses.dataclass(frozen=True, eq=False)
class ControllerSpec:
    """A named controller, resolved: everything ``build`` needs, and where it came from.

    Frozen and compared by identity (it holds a trained model's arrays)."""

    name: str  # the name asked for, or a model directory
    entry: registry.Entry
    settings: ControllerSettings
    aero: str = defaults.DEFAULT_AERO  # the plant's law its models and tables are looked up by
    rate_loop: str = defaults.DEFAULT_RATE_LOOP
    actuator_model: bool = False  # resolved: "best" read from weights.json
    moment_estimate: bool = False  # resolved ("best": moment.json), the actuator model flown
    # the moment observer's design (moment.json) when the estimate is flown
    moment_observer: moment_lib.MomentObserver | None = None
    # (q_scale (10,), r_scale (4,)) of the tuned weights; None: the paper's weights
    scales: tuple | None = None
    model: Any = None  # a ``checkpoint.TrainedModel`` for a trained network
    tuned: dict = dataclasses.field(default_factory=dict)  # the estimator's tuned settings
    physics: PhysicsRead | None = None
    # (what, path) of the files the estimator reads, in ``sources``' order
    files: tuple[tuple[str, str], ...] = ()
    weights_file: str | None = None  # weights.json when it was read
    fallbacks: tuple[str, ...] = ()  # the notices resolving took

    @property
    def term(self) -> mpc_controller_lib.HeldTerm:
        """What the MPC adds to the nominal model (``mpc_controller.TERMS``)."""
        return mpc_controller_lib.TERMS[self.entry.term]

    @property
    def profile(self) -> str:
        return self.settings.profile_name

    @property
    def seeds(self) -> int:
        """How many training seeds its model holds (1 without a trained network)."""
        return 1 if self.model is None else int(self.model.seeds)

    def estimator(
        self, seed: int = 0, *, gain=defaults.ESTIMATOR_GAIN, n_t: int = defaults.ESTIMATOR_N_T,
        every: int = defaults.ESTIMATOR_EVERY,
    ) -> disturbance_lib.Estimator:  # fmt: skip
        """Its disturbance estimator (training seed ``seed``), built from what was read."""
        req = registry.Request(self, seed=seed, gain=gain, n_t=n_t, every=every)
        return self.entry.estimator(req)

    def sources(self) -> dict:
        """What its estimator reads, as a record names it: ``{"model": dir,
        "model_sha256": ...}`` for a trained network (``base.io.digest``), ``{"settings":
        file, ...}`` for a tuned settings file, the coefficients file and the remainder's
        directory for the physics controllers; ``{}`` for one that reads nothing."""
        from piwan_jax.base import io

        out: dict = {}
        for key, path in self.files:
            if Path(path).exists():
                out[key], out[f"{key}_sha256"] = str(path), io.digest(path)
        return out

    def record(self) -> dict:
        """JSON-ready: the name, its term, what it read (with checksums), the settings asked
        for and resolved, the fallbacks taken."""
        s = self.settings
        out = {
            "controller": self.name,
            "term": self.entry.term,
            "profile": self.profile,
            "aero": self.aero,
            "rate_loop": self.rate_loop,
            "reference": s.reference,
            "actuator_model": self.actuator_model,
            "actuator_model_asked": s.actuator_model,
            "moment_estimate": self.moment_estimate,
            "moment_observer": None
            if self.moment_observer is None
            else dataclasses.asdict(self.moment_observer),
            "weights": s.weights,
            "q_scale": None if self.scales is None else list(self.scales[0]),
            "r_scale": None if self.scales is None else list(self.scales[1]),
            "reads": self.sources(),
            "fallbacks": list(self.fallbacks),
        }
        if self.weights_file is not None:
            out["weights_file"] = self.weights_file
        return out


def _plant_levels(params, aero, rate_loop) -> tuple[str, str]:
    # ``params`` a ``vehicle.QuadParams`` or a plant (its ``params``); keywords override
    params = getattr(params, "params", params)
    if aero is None:
        aero = defaults.DEFAULT_AERO if params is None else params.aero
    if rate_loop is None:
        rate_loop = defaults.DEFAULT_RATE_LOOP if params is None else params.rate_loop
    return aero, rate_loop


def resolve(
    controller: str,
    params=None,
    *,
    settings: ControllerSettings | None = None,
    aero: str | None = None,
    rate_loop: str | None = None,
    model: checkpoint.TrainedModel | None = None,
    tuned: dict | None = None,
    bound: str | None = None,
    **fields,
) -> ControllerSpec:
    """The ``ControllerSpec`` of ``controller`` (a name of ``registry.names()`` or a model
    directory) for the vehicle ``params`` (a ``vehicle.QuadParams`` or a plant: its law and
    rate loop pick the models and tables; ``aero``/``rate_loop`` override them), asked with
    ``settings`` (a ``config.ControllerSettings``, or its fields as keywords). Every file is
    read here, once. ``model`` reuses a trained model already loaded; ``tuned`` (``{}``: the
    defaults) overrides the settings file; ``bound`` overrides pi-wan-physics' stored
    remainder bound (``"none"``: unbounded)."""
    entry = registry.of(controller)
    settings = ControllerSettings.merge(settings, **fields)
    aero, rate_loop = _plant_levels(params, aero, rate_loop)
    taken: list[str] = []
    root = settings.models_dir
    keys = (settings.profile_name, aero, rate_loop)
    files: list[tuple[str, str]] = []
    out = dict(name=controller, entry=entry, settings=settings, aero=aero, rate_loop=rate_loop)
    if entry.network:
        if registry.entry(controller) is None:
            where = Path(controller)
        else:
            where = layout.find(entry.model, root, *keys, taken=taken)
        files.append(("model", str(where)))
        out["model"] = model if model is not None else checkpoint.load_model(where)
    if entry.reads == "physics":
        physics, read_files = _read_physics(entry, settings, keys, tuned, bound, taken)
        out["physics"] = physics
        files += read_files
    elif entry.reads is not None:
        path = (
            settings_files.observer_file(root, taken)
            if entry.reads == "observer"
            else settings_files.adaptation_file(entry.model, root)
        )
        files.append(("settings", str(path)))
        if tuned is None:
            tuned = settings_files.tuned(settings_files.read(path, "tuned parameters"), controller)
    out["tuned"] = dict(tuned or {})
    if settings.actuator_model == "best" or settings.weights == "tuned":
        path = settings_files.weights_file(root)
        record = settings_files.read(path, "tuned MPC weights")
        out["weights_file"] = str(path)
        actuated = (
            # the table was measured at the tuned weights; the paper's setup flies without
            settings.weights == "tuned" and settings_files.best_actuator(record, controller, aero)
            if settings.actuator_model == "best"
            else settings.actuator_model == "on"
        )
        out["actuator_model"] = actuated
        if settings.weights == "tuned":
            out["scales"] = settings_files.family_scales(
                record, entry.term, actuated, path, controller=controller, aero=aero
            )
    else:
        out["actuator_model"] = settings.actuator_model == "on"
    if settings.moment_estimate == "on":
        out.update(_moment(controller, entry, out["actuator_model"], root, files, taken))
    elif settings.moment_estimate == "best" and out["actuator_model"] and entry.term != "oracle":
        path = settings_files.moment_file(root)
        record = settings_files.read(path, "the moment observer's design")
        if settings_files.best_moment(record, controller, aero):
            out.update(_moment(controller, entry, True, root, files, taken, (path, record)))
    return ControllerSpec(**out, files=tuple(files), fallbacks=tuple(dict.fromkeys(taken)))


def _moment(controller, entry, actuated: bool, root, files: list, taken: list, read=None):
    """The moment estimate asked for: flown (with the root's ``moment.json`` design, or
    ``read``: ``(path, record)`` already read) where the actuator model is, else a notice;
    the oracle is refused (it is told the moment)."""
    if entry.term == "oracle":
        raise ValueError("the oracle is told the plant's moment: fly it with moment_estimate='off'")
    if not actuated:  # "best" chose to fly without the actuator model
        notices.notice(
            f"notice: {controller} flies without the actuator model, so without the moment "
            "estimate (it is an offset in the actuator model's rate dynamics)",
            taken,
        )
        return {"moment_estimate": False}
    if read is None:
        path = settings_files.moment_file(root)
        read = path, settings_files.read(path, "the moment observer's design")
    path, record = read
    try:
        observer = moment_lib.MomentObserver(**settings_files.moment_design(record, path))
    except TypeError as err:
        raise ValueError(f"{path}: not a moment observer's design ({err})") from err
    if path.is_file():
        files.append(("moment", str(path)))
    return {"moment_estimate": True, "moment_observer": observer}


def _read_physics(entry, settings, keys, tuned, bound, taken):
    """physics-dob's (``entry.model``: pi-wan-physics') coefficients, remainder and filter
    settings for the sensing profile: the root's, else the shipped ones, with notices."""
    from piwan_jax.estimators import remainder as remainder_lib

    root, (profile, aero, _) = settings.models_dir, keys
    shipped_file = layout.shipped_root() / settings_files.PHYSICS_FILE
    path = settings_files.physics_file(root, aero, taken)
    if not path.is_file() and path != shipped_file:
        notices.notice(f"notice: no {path}; using {shipped_file}", taken)
        path = shipped_file
    files = [("coefficients", str(path))]
    record = settings_files.read(path, "physics-dob's coefficients")
    own_profiles, remainder = {}, None
    if entry.model is not None:
        where = layout.find(entry.model, root, *keys, taken=taken)
        shipped = (
            where
            if layout.checkpoint_root(root) == layout.shipped_root()
            else layout.find(entry.model, layout.shipped_root(), *keys, taken=taken)
        )
        if not (where / remainder_lib.FILE).is_file() and (shipped / remainder_lib.FILE).is_file():
            # as physics-dob flies the shipped coefficients where a root has none
            notices.notice(
                f"notice: no {where / remainder_lib.FILE}; pi-wan-physics flies {shipped}", taken
            )
            where = shipped
        files.append(("model", str(where)))
        remainder, prior, rem_record = remainder_lib.load(where, bound=bound)
        own_profiles = rem_record.get("profiles", {})
    else:
        prior = identified(record, path, "pass --models DIR")
    if tuned is None and profile in own_profiles:
        tuned = own_profiles[profile].get("params", {})
    if tuned is None:
        profiles = record.get("profiles", {})
        base = layout.checkpoint_root(root) / settings_files.PHYSICS_FILE
        if not profiles and path != base and base.is_file():
            # another plant's coefficients, the settings tuned once on the basic plant
            profiles = settings_files.read(base, "physics-dob's settings").get("profiles", {})
            path = base
        chosen = profile if profile in profiles else "ideal"
        if chosen not in profiles:
            notices.notice(
                f"notice: {path} has no tuned settings; physics-dob flies the untuned defaults",
                taken,
            )
        elif chosen != profile:
            notices.notice(
                f"notice: {path} has no {profile} settings of physics-dob; using the ideal ones",
                taken,
            )
        tuned = profiles.get(chosen, {}).get("params", {})
    if "n_t" in tuned:
        window = int(tuned["n_t"])
    else:  # the observer's shipped window: physics-dob's untuned one
        observer = settings_files.read(settings_files.observer_file(None, taken))
        window = int(settings_files.tuned(observer, "dob").get("n_t", defaults.ESTIMATOR_N_T))
    return PhysicsRead(prior=prior, remainder=remainder, tuned=dict(tuned), window=window), files


def identified(record: dict, path, then: str) -> aero_filter.Coefficients:
    """The identified ``aero_filter.Coefficients`` of a ``physics-dob.json`` record, or a
    ``ValueError`` that says how to make them (``then``: what to pass after)."""
    found = record.get("identified")
    if not found:
        raise ValueError(
            f"{path} holds no identified drag coefficients: run `piwan identify --data "
            f"DATASET --out DIR` on a dataset of your vehicle and {then}"
        )
    return aero_filter.Coefficients.from_record(found)


def identified_prior(path=None):
    """``(coefficients, path)``: the drag law's identified coefficients that
    ``pi-wan-physics``' remainder is trained against, read from ``path`` (a
    ``physics-dob.json``; the shipped one by default), or a ``ValueError`` that says how to
    make one."""
    prior_file = Path(path) if path else layout.shipped_root() / settings_files.PHYSICS_FILE
    record = settings_files.read(prior_file, "physics-dob's coefficients")
    return identified(record, prior_file, "pass --prior DIR/physics-dob.json"), prior_file


def build(
    spec: ControllerSpec,
    plant=None,
    *,
    seed: int = 0,
    mpc: mpc_lib.MPC | None = None,
    estimator: disturbance_lib.Estimator | None = None,
    correction=None,
    weights: mpc_lib.Weights | None = None,
) -> mpc_controller_lib.MPCController:
    """The MPC controller ``spec`` describes on ``plant`` (a ``sim.plant.Plant``, whose
    ``params`` alone are read; ``None``: the default vehicle), reading no file.

    Args:
      spec: from ``resolve``.
      seed: the training seed of its model.
      mpc: the optimiser (``mpc_controller.default_mpc(plant)`` at the spec's weights by
        default); its prediction model is replaced by what the estimator or the oracle needs;
        a given one keeps its own weights unless ``weights`` is given.
      estimator: overrides the spec's disturbance estimator.
      correction: ``(3,)`` m/s^2, a constant acceleration added to the prediction model.
      weights: an ``mpc.Weights`` to fly instead of the spec's.
    """
    est = spec.estimator(seed) if estimator is None else estimator
    if mpc is None:
        mpc = mpc_controller_lib.default_mpc(plant)
        if spec.scales is not None:
            mpc = mpc.replace(weights=mpc_lib.Weights.scaled(*map(np.asarray, spec.scales)))
    if weights is not None:
        if not isinstance(weights, mpc_lib.Weights):
            raise ValueError(f"weights must be an mpc.Weights here, got {weights!r}")
        mpc = mpc.replace(weights=weights)
    return mpc_controller_lib.assemble(
        mpc, est, spec.entry.term, plant, reference=spec.settings.reference,
        actuator_model=spec.actuator_model, correction=correction,
        moment=spec.moment_observer if spec.moment_estimate else None,
    )  # fmt: skip


def mpc_controller(
    controller: str | ControllerSpec = "nom",
    plant=None,
    *,
    settings: ControllerSettings | None = None,
    mpc: mpc_lib.MPC | None = None,
    estimator: disturbance_lib.Estimator | None = None,
    correction=None,
    seed: int = 0,
    **fields,
) -> mpc_controller_lib.MPCController:
    """``build(resolve(controller, plant, settings=settings))``: the MPC controller named
    ``controller`` (or a model directory, or a spec already resolved) on ``plant``.
    ``settings`` is a ``config.ControllerSettings`` or its fields as keywords
    (``models_dir``, ``reference``, ``actuator_model``, ``weights``, ``sensing``: the
    profile whose model a learned name loads); ``weights`` may also be an ``mpc.Weights``,
    flown as given."""
    given = fields.pop("weights", None)
    if given is not None and not isinstance(given, mpc_lib.Weights):
        fields["weights"] = given
        given = None
    if isinstance(controller, ControllerSpec):
        if settings is not None or fields:
            raise ValueError("a resolved spec carries its settings: give no settings= too")
        spec = controller
    else:
        spec = resolve(controller, plant, settings=settings, **fields)
    return build(
        spec, plant, seed=seed, mpc=mpc, estimator=estimator, correction=correction,
        weights=given,
    )  # fmt: skip


def make_estimator(
    controller: str,
    *,
    seed: int = 0,
    gain=defaults.ESTIMATOR_GAIN,
    n_t: int = defaults.ESTIMATOR_N_T,
    every: int = defaults.ESTIMATOR_EVERY,
    model: checkpoint.TrainedModel | None = None,
    models_dir=None,
    profile: str = defaults.DEFAULT_SENSING,
    tuned: dict | None = None,
    aero: str = defaults.DEFAULT_AERO,
    rate_loop: str = defaults.DEFAULT_RATE_LOOP,
    bound: str | None = None,
) -> disturbance_lib.Estimator:
    """The estimator of a controller alone (``resolve`` without the MPC's files, then
    ``spec.estimator``): ``nom`` and ``oracle`` none (the oracle's knowledge is in its
    prediction model), ``dob`` the observer, a variant name its model (training seed
    ``seed``) for the sensing ``profile``, plant aerodynamics ``aero`` and rate loop
    ``rate_loop`` (``layout.find``), or any model directory; ``model`` reuses one already
    loaded; ``tuned`` (``{}``: the defaults) overrides the settings file."""
    spec = resolve(
        controller, aero=aero, rate_loop=rate_loop, model=model, tuned=tuned, bound=bound,
        models_dir=models_dir, sensing=profile, weights="paper",
    )  # fmt: skip
    return spec.estimator(seed, gain=gain, n_t=n_t, every=every)


def model_directory(
    controller: str,
    models_dir=None,
    profile: str = defaults.DEFAULT_SENSING,
    aero: str = defaults.DEFAULT_AERO,
    rate_loop: str = defaults.DEFAULT_RATE_LOOP,
) -> Path:
    """The directory of a learned controller's model (``layout.find`` of its entry's model;
    a model directory itself)."""
    entry = registry.of(controller)
    if registry.entry(controller) is None or entry.model is None:
        return Path(controller)
    return layout.find(entry.model, models_dir, profile, aero, rate_loop)
