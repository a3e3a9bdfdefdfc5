"""piwan_jax: PI-WAN (physics-informed wind-adaptive network) for quadrotors, in JAX.

Import as ``import piwan_jax as pw``; the stages are submodules: ``pw.nominal``,
``pw.trajectories``, ``pw.wind``, ``pw.plant``, ``pw.mpc``, ``pw.models``, ``pw.estimator``,
``pw.closed_loop``, ``pw.checkpoint``; ``piwan_jax.data``, ``.flight_log``, ``.train`` and
``.evaluate`` are imported on demand (they pull in orbax and optax).
"""

from piwan_jax import (
    checkpoint,
    closed_loop,
    estimator,
    models,
    mpc,
    nominal,
    plant,
    trajectories,
    wind,
)

__version__ = "0.1.0"

__all__ = [
    "checkpoint",
    "closed_loop",
    "estimator",
    "models",
    "mpc",
    "nominal",
    "plant",
    "trajectories",
    "wind",
    "__version__",
]
