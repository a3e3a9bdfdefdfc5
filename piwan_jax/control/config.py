"""How a controller is asked for: ``ControllerSettings``, validated once, one spelling of each
setting. ``loop.closed_loop.FlightSettings`` adds how the flights fly (the plant, their
length, the sensing seeds, the progress bars) to the same object."""

from __future__ import annotations

import dataclasses
import warnings
from typing import Any

from piwan_jax.base import defaults


def actuator_setting(value) -> str:
    """``value`` as one of ``defaults.ACTUATOR_MODELS`` (``"off"``, ``"on"``, ``"best"``);
    ``True``/``False`` are read as ``"on"``/``"off"`` for one release with a
    ``DeprecationWarning``; anything else is a ``ValueError``."""
    if isinstance(value, bool):
        spelled = "on" if value else "off"
        warnings.warn(
            f"actuator_model={value} is deprecated: write actuator_model={spelled!r}",
            DeprecationWarning,
            stacklevel=4,
        )
        return spelled
    if not isinstance(value, str) or value not in defaults.ACTUATOR_MODELS:
        raise ValueError(
            f"actuator_model must be one of {', '.join(defaults.ACTUATOR_MODELS)}, got {value!r}"
        )
    return value


def spelled(value) -> str:
    """A flag kept as a bool in a record (``TuneConfig``, a report's run) as its spelling:
    ``True``/``False`` -> ``"on"``/``"off"``; a spelling as it is (``actuator_setting``)."""
    if isinstance(value, bool):
        return "on" if value else "off"
    return actuator_setting(value)


def profile_name(sensing) -> str:
    """The sensing profile's name whose models a learned controller loads: a name itself, a
    ``sim.sensing.Sensing``'s ``profile``, a dict's ``"profile"`` (``ideal`` by default)."""
    if isinstance(sensing, str):
        return sensing
    if isinstance(sensing, dict):
        return str(sensing.get("profile", defaults.DEFAULT_SENSING))
    return str(getattr(sensing, "profile", defaults.DEFAULT_SENSING))


@dataclasses.dataclass(frozen=True)
class ControllerSettings:
    """What a named controller is resolved with (``controllers.resolve``)."""

    models_dir: Any = None  # where named variants load from (``layout.checkpoint_root``)
    reference: str = defaults.DEFAULT_REFERENCE  # "aware" or "paper"
    # the MPC predicts through the actuators (``dynamics.ActuatedDynamics``): "off", "on" or
    # "best" (each controller's better setting on the training cells, weights.json; with the
    # paper's weights "best" is off, as the paper's setup is)
    actuator_model: str = defaults.DEFAULT_ACTUATOR_MODEL
    weights: str = "tuned"  # the MPC's weights: "tuned" (weights.json) or "paper"
    sensing: Any = defaults.DEFAULT_SENSING  # a profile name, sensing.Sensing or dict
    # the rate loop's disturbance estimated online from the gyro and the integrator
    # (``estimators.moment``): "best" (where it flew the training cells better, moment.json),
    # "on" or "off"; flown only with the actuator model, by an estimate held over the
    # horizon (dob, physics-dob, ...; not the oracle)
    moment_estimate: str = "best"

    def __post_init__(self):
        if self.reference not in defaults.REFERENCES:
            raise ValueError(
                f"unknown reference {self.reference!r}: choose one of "
                f"{', '.join(defaults.REFERENCES)}"
            )
        if self.weights not in defaults.WEIGHTS:
            raise ValueError(
                f"weights must be one of {', '.join(defaults.WEIGHTS)}, got {self.weights!r}"
            )
        object.__setattr__(self, "actuator_model", actuator_setting(self.actuator_model))
        if self.moment_estimate not in defaults.ACTUATOR_MODELS:
            raise ValueError(
                f"moment_estimate must be one of {', '.join(defaults.ACTUATOR_MODELS)}, got "
                f"{self.moment_estimate!r}"
            )

    @classmethod
    def merge(cls, settings=None, **keywords):
        """``settings`` when given (then every keyword must be at its default, so nothing a
        caller passed is silently dropped), else the settings the keywords describe."""
        if settings is None:
            return cls(**keywords)
        given = [k for k, v in keywords.items() if v != getattr(cls, k, None)]
        if given:
            raise ValueError(f"give settings= or {', '.join(given)}=, not both")
        return settings

    @property
    def profile_name(self) -> str:
        return profile_name(self.sensing)

    def replace(self, **changes):
        return dataclasses.replace(self, **changes)
