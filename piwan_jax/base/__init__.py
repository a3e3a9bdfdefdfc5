"""The base every other subpackage stands on; it imports none of them.

* ``defaults``: the constants used in more than one place (jax-free: the command reads it
  for its choices before the numerical stack loads);
* ``pytrees``: pytree helpers (batch mapping, concrete values, arrays of a dtype);
* ``linalg``: the small dense products the MPC's Riccati pass is built of;
* ``io``: atomic files, the compilation cache, XLA:CPU's runtime settings;
* ``hosts``: runs over several processes (``jax.distributed``);
* ``sharding``: batches laid over devices;
* ``graphs``: compiled graphs stored on disk (``jax.export``).
"""

from piwan_jax.base import defaults, graphs, hosts, io, linalg, pytrees, sharding

__all__ = ["defaults", "graphs", "hosts", "io", "linalg", "pytrees", "sharding"]
