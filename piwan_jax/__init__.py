"""piwan_jax: PI-WAN (physics-informed wind-adaptive network) for quadrotors, in JAX.

Import as ``import piwan_jax as pw``; the stages are submodules: ``pw.defaults``,
``pw.nominal``, ``pw.trajectories``, ``pw.wind``, ``pw.plant``, ``pw.mpc``, ``pw.models``,
``pw.estimator``, ``pw.checkpoint``, ``pw.controllers``, ``pw.closed_loop``. The others are
imported where used: ``piwan_jax.dataset`` and ``.collect`` (data), ``.train`` (optax),
``.tuning`` (optax), ``.flight_log``, ``.evaluate``, ``.reproduce``, ``.plots``
(matplotlib). orbax is imported only when a checkpoint is read or written.
"""

from piwan_jax import (
    checkpoint,
    closed_loop,
    controllers,
    defaults,
    estimator,
    models,
    mpc,
    nominal,
    plant,
    trajectories,
    wind,
)

__version__ = defaults.VERSION

__all__ = [
    "checkpoint",
    "closed_loop",
    "controllers",
    "defaults",
    "estimator",
    "models",
    "mpc",
    "nominal",
    "plant",
    "trajectories",
    "wind",
    "__version__",
]
