"""The simulated quadrotor (the truth the learned models never see inside).

``make(backend)`` builds it (``"mjx"``, ``"jax"`` or ``"nominal"``); ``init`` / ``step``
compose inside your own ``jit``; ``rollout`` flies an input sequence open loop. See
:mod:`piwan_jax.plant.core` for the physics.
"""

from piwan_jax.plant.core import (
    BACKENDS,
    PRIVILEGED,
    SCALE_RANGE,
    Actuators,
    Plant,
    PlantState,
    Rollout,
    StepOutput,
    Substep,
    Truth,
    check_scale,
    check_state,
    init,
    make,
    mj_model,
    privileged,
    rollout,
    state_of,
    step,
)
from piwan_jax.plant.mjcf import to_xml
from piwan_jax.plant.params import AERO, QuadParams

__all__ = [
    "AERO",
    "BACKENDS",
    "PRIVILEGED",
    "Actuators",
    "SCALE_RANGE",
    "Plant",
    "PlantState",
    "QuadParams",
    "Rollout",
    "StepOutput",
    "Substep",
    "Truth",
    "check_scale",
    "check_state",
    "init",
    "make",
    "mj_model",
    "privileged",
    "rollout",
    "state_of",
    "step",
    "to_xml",
]
