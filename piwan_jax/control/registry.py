"""The controller names: one ``Entry`` per named controller, the table every command, sweep,
tuning run and the model lookup read.

A name becomes a controller once, at the edge: ``controllers.resolve`` reads what its entry
says it needs (its trained model by ``control.layout``'s rule, its settings file by
``control.settings_files``) into a frozen ``ControllerSpec``, and ``controllers.build`` makes
the controller from that spec alone. An entry says

* ``estimator(request) -> disturbance.Estimator``: how its disturbance estimator is built from
  a ``Request`` (the resolved spec, the training seed, the estimator's gain, window and
  period), reading no file;
* ``term``: what its MPC adds to the nominal model (a name of ``TERM_NAMES``: ``"held"``
  the estimate held over the horizon or per stage, ``"physics"`` the drag law,
  ``"oracle"`` the plant's law told the privileged truth);
* ``model``: the model it flies, found by the lookup rule (``None``: none); ``network``:
  that is a trained network (``checkpoint.load_model``);
* ``reads``: the settings it is resolved with (a name of ``READS``: ``"observer"`` the
  root's ``dob.json``, ``"adaptation"`` its model's ``adaptation.json``, ``"physics"`` the
  coefficients and filter settings of ``physics-dob.json``; ``None``: none).

``pi-wan-physics`` is physics-dob's filter with a learned remainder
(``piwan_jax.estimators.remainder``): its ``remainder.json`` is found by the variants' rule
and flies the coefficients it was trained against.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

from piwan_jax.base import defaults
from piwan_jax.control import builders

TERM_NAMES = ("held", "physics", "oracle")  # ``mpc_controller.TERMS``: what the MPC adds
READS = ("observer", "adaptation", "physics")  # the settings an entry is resolved with


@dataclasses.dataclass(frozen=True)
class Request:
    """What an entry's ``estimator`` builds from: the resolved spec and the estimator's
    knobs (``controllers.make_estimator``'s keywords)."""

    spec: Any  # a ``controllers.ControllerSpec``
    seed: int = 0  # the training seed of a learned model
    gain: Any = defaults.ESTIMATOR_GAIN
    n_t: int = defaults.ESTIMATOR_N_T
    every: int = defaults.ESTIMATOR_EVERY

    @property
    def controller(self) -> str:
        return self.spec.name


@dataclasses.dataclass(frozen=True)
class Entry:
    """One named controller (see the module's notes)."""

    name: str
    estimator: Callable[[Request], Any]
    term: str = "held"
    model: str | None = None
    network: bool = False
    reads: str | None = None

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name or "/" in self.name:
            raise ValueError(f"a controller's name is a non-empty word, got {self.name!r}")
        if self.term not in TERM_NAMES:
            raise ValueError(f"unknown term {self.term!r}: choose one of {', '.join(TERM_NAMES)}")
        if not callable(self.estimator):
            raise ValueError(f"{self.name}: estimator must build an Estimator from a Request")
        if self.reads is not None and self.reads not in READS:
            raise ValueError(f"unknown reads {self.reads!r}: choose one of {', '.join(READS)}")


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


def of(controller: str) -> Entry:
    """The entry ``controller`` flies as: its own, or a model directory's (a trained network
    and PI-WAN's estimator), after ``check``."""
    found = _ENTRIES.get(check(controller))
    return found or Entry("model-directory", builders.learned, network=True)


def _register_shipped() -> None:
    entries = [Entry("nom", builders.none)]
    entries += [Entry(v, builders.learned, model=v, network=True) for v in defaults.VARIANTS]
    entries += [
        Entry(name, builders.adaptive if name == "pi-wan-adaptive" else builders.along_horizon,
              model=model, network=True, reads="adaptation")
        for name, model in defaults.DERIVED.items()
    ]  # fmt: skip
    entries += [
        Entry("dob", builders.observer, reads="observer"),
        Entry("physics-dob", builders.physics, term="physics", reads="physics"),
        Entry(defaults.PHYSICS_VARIANT, builders.physics, term="physics",
              model=defaults.PHYSICS_VARIANT, reads="physics"),
        Entry("oracle", builders.none, term="oracle"),
    ]  # fmt: skip
    for e in entries:
        register(e)


_register_shipped()
