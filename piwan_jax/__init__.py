"""piwan_jax: PI-WAN (physics-informed wind-adaptive network) for quadrotors, in JAX.

Import as ``import piwan_jax as pw``; the stages are submodules: ``pw.defaults``,
``pw.nominal``, ``pw.trajectories``, ``pw.wind``, ``pw.plant``, ``pw.mpc``, ``pw.models``,
``pw.disturbance`` (the disturbance estimators), ``pw.checkpoint``,
``pw.disturbance_registry`` (controller names -> disturbance estimators), ``pw.loop_types``,
``pw.flatness``, ``pw.mpc_controller``, ``pw.episode``, ``pw.closed_loop``, ``pw.sensing``,
``pw.hosts`` (runs over several processes).
``pw.estimator`` and ``pw.controllers`` are the old names of two of them (deprecated).
The others are imported where used: ``piwan_jax.dataset`` and ``.collect`` (data),
``.train`` (optax), ``.tuning`` (optax), ``.flight_log``, ``.evaluate``, ``.reproduce``, ``.plots``
(matplotlib). orbax is imported only when a checkpoint is read or written.
"""

from piwan_jax import (
    checkpoint,
    closed_loop,
    controllers,  # deprecated name of disturbance_registry
    defaults,
    disturbance,
    disturbance_registry,
    episode,
    estimator,  # deprecated name of disturbance
    flatness,
    hosts,
    loop_types,
    models,
    mpc,
    mpc_controller,
    nominal,
    plant,
    sensing,
    trajectories,
    wind,
)

__version__ = defaults.VERSION

__all__ = [
    "checkpoint",
    "closed_loop",
    "controllers",
    "defaults",
    "disturbance",
    "disturbance_registry",
    "episode",
    "estimator",
    "flatness",
    "hosts",
    "loop_types",
    "models",
    "mpc",
    "mpc_controller",
    "nominal",
    "plant",
    "sensing",
    "trajectories",
    "wind",
    "__version__",
]
