"""piwan_jax: PI-WAN (physics-informed wind-adaptive network) for quadrotors, in JAX.

Import as ``import piwan_jax as pw``. Subpackages by concept, lowest first; each imports
only those before it (``tests/test_layout.py`` holds it):

* ``pw.base``: constants, pytrees, algebra, atomic files, hosts, devices, stored graphs;
* ``pw.model``: the nominal model, the vehicle, the aerodynamic laws, the MPC's prediction
  models, trajectories, wind, the networks and their checkpoints;
* ``pw.estimators``: the disturbance estimators (observer, PI-WAN, physics-dob, remainder);
* ``pw.control``: the loop's interface types, the MPC, the controllers, the registry;
* ``pw.sim``: the plant (MJX, the JAX twin, the nominal model), sensing, state estimation;
* ``pw.loop``: scenarios, the batched episode, ``run`` / ``fly`` / ``track``;
* ``piwan_jax.learn`` (optax), ``piwan_jax.logs`` and ``piwan_jax.evaluation`` are imported
  where used; ``piwan_jax.cli`` is the ``piwan`` command, and nothing imports it.

The public contract's short names: ``pw.nominal``, ``pw.trajectories``, ``pw.wind``,
``pw.plant`` and ``pw.closed_loop``.
"""

from piwan_jax import base, control, estimators, loop, model, sim
from piwan_jax.base import defaults as _defaults
from piwan_jax.loop import closed_loop
from piwan_jax.model import nominal, trajectories, wind
from piwan_jax.sim import plant

__version__ = _defaults.VERSION

__all__ = [
    "base",
    "closed_loop",
    "control",
    "estimators",
    "loop",
    "model",
    "nominal",
    "plant",
    "sim",
    "trajectories",
    "wind",
    "__version__",
]
