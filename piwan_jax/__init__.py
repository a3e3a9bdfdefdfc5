"""piwan_jax: PI-WAN (physics-informed wind-adaptive network) for quadrotors, in JAX.

Import as ``import piwan_jax as pw``; the stages are submodules: ``pw.nominal``,
``pw.trajectories``, ``pw.wind``, ``pw.plant``, ``pw.closed_loop``.
"""

from piwan_jax import closed_loop, nominal, plant, trajectories, wind

__version__ = "0.1.0"

__all__ = ["closed_loop", "nominal", "plant", "trajectories", "wind", "__version__"]
